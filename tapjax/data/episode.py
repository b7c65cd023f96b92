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
    # (T,) bool or None: DART noise was added to the executed motion at this step. A chunk that
    # spans such a step is not what the expert does open loop from its first state (its later
    # actions correct a push that a policy's open-loop execution never gets), so chunk trainers
    # skip it (`tapjax.data.chunks.chunk_arrays`'s "open_loop"). None: nothing was perturbed.
    perturbed: np.ndarray | None = None
