"""Demonstration data: the `Episode` record, `read_episodes` over LeRobot / HDF5 / CALVIN, and the
LeRobot v3.0 writer and reader."""

from tapjax.data.episode import Episode
from tapjax.data.lerobot import read_lerobot, write_lerobot
from tapjax.data.readers import KeyMap, read_episodes

__all__ = ["Episode", "KeyMap", "read_episodes", "read_lerobot", "write_lerobot"]
