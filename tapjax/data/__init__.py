"""Demonstration data: the `Episode` record and the LeRobot v3.0 writer and reader."""

from tapjax.data.episode import Episode
from tapjax.data.lerobot import read_lerobot, write_lerobot

__all__ = ["Episode", "read_lerobot", "write_lerobot"]
