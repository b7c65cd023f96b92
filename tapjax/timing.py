"""Wall-clock timing of jitted functions: compile outside the timed region, block until ready,
warm up, then the median (with min / max) of repeated calls."""

from __future__ import annotations

import time
from typing import Callable

import jax
import numpy as np


def time_fn(fn: Callable, *args, repeats: int = 20, warmup: int = 2, min_time_s: float = 0.0) -> dict:
    """{"median_ms", "min_ms", "max_ms", "repeats", "compile_ms"} of `fn(*args)` (jitted by the caller).

    The first call (compilation) is timed separately; `warmup` more calls are discarded.
    """
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_ms = (time.perf_counter() - t0) * 1e3
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    start = time.perf_counter()
    while len(times) < repeats or (time.perf_counter() - start) < min_time_s:
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append((time.perf_counter() - t) * 1e3)
    a = np.asarray(times)
    return {"median_ms": float(np.median(a)), "min_ms": float(a.min()), "max_ms": float(a.max()),
            "repeats": int(len(a)), "compile_ms": float(compile_ms)}
