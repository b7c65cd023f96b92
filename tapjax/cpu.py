"""One XLA device per CPU core.

JAX's CPU backend runs much of one device's work on one thread (large matmuls use every
core: measured in results/REPORT.md), so on a CPU host a batch split
over one device per core (`tapjax.rollout` and the server split batches over every local device)
can use every core (`python -m tapjax.serve` does this by default). JAX reads the device count
once, when its backend starts, and importing MJX starts it: call `use_cpu_cores()` before anything
touches JAX, or set JAX's own `JAX_NUM_CPU_DEVICES` in the environment. A GPU host's devices stay
its GPUs.
"""

from __future__ import annotations

import os

import jax


def use_cpu_cores(n: int = 0) -> int:
    """Makes JAX's CPU backend n devices (0: one per core) and returns n; a RuntimeError from JAX
    if its backend has already started."""
    if n < 0:
        raise ValueError(f"cpu devices: expected >= 0 (0: one per core), got {n}")
    n = n or os.cpu_count() or 1
    jax.config.update("jax_num_cpu_devices", n)
    return n
