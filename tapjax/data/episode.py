"""`Episode`: one demonstration, the record every reader yields and every trainer consumes."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Episode(NamedTuple):
    actions: np.ndarray  # (T, A) float32
    states: np.ndarray  # (T, S) float32
    instruction: str
    success: bool = True
    task_index: int = 0
