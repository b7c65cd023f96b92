"""Past one host: one process per host through `jax.distributed`, the existing meshes over every
process's devices.

    # on each of two hosts (process 0's address is the coordinator's):
    JAX_COORDINATOR_ADDRESS=host0:12355 JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=<0|1> \
        python -m train.policy default-flow --data runs/default/demos --out runs/default/policy-flow
    # on a cluster JAX detects itself (SLURM, Open MPI, ...):
    TAPJAX_DISTRIBUTED=auto srun python -m train.policy default-flow ...

Every command line calls `initialize_from_env` first (`tapjax.cli.main`); a script of your own calls
it (or `jax.distributed.initialize`) before its first JAX call. After it, `jax.devices()` lists every
process's devices, so the trainers' "data" mesh and the rollouts' "env" mesh span all of them; every
process runs the same program on the same inputs (the same data files, seeds and configs), and
XLA moves what crosses processes. Results come to every process (`to_host`); files are written by
process 0 (`is_primary`): checkpoints (Orbax coordinates its own multi-process save), metrics, plots.
With none of the variables set nothing happens and one process sees its own devices, as before.
"""

from __future__ import annotations

import os

import jax
import numpy as np

ENV = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


def _int(name: str, value: str, low: int) -> int:
    try:
        v = int(value)
    except ValueError:
        raise ValueError(f"{name}: expected an integer, got {value!r}") from None
    if v < low:
        raise ValueError(f"{name}: expected an integer >= {low}, got {v}")
    return v


def initialize_from_env(environ: dict | None = None) -> bool:
    """Joins a multi-process run when the environment names one; returns whether it did.

    JAX_COORDINATOR_ADDRESS (host:port of process 0), JAX_NUM_PROCESSES and JAX_PROCESS_ID together,
    or TAPJAX_DISTRIBUTED=auto (JAX's cluster detection). Some but not all of the three, a process id
    outside [0, JAX_NUM_PROCESSES) or an address without a port is an error naming the variable.
    A second call in a process that has joined already does nothing."""
    env = os.environ if environ is None else environ
    auto = env.get("TAPJAX_DISTRIBUTED", "")
    if auto not in ("", "auto"):
        raise ValueError(f"TAPJAX_DISTRIBUTED: expected 'auto' or unset, got {auto!r}")
    given = [k for k in ENV if env.get(k)]
    if not auto and not given:
        return False
    if is_initialized():
        return True
    if auto:
        jax.distributed.initialize()
        return True
    if len(given) != len(ENV):
        missing = [k for k in ENV if k not in given]
        raise ValueError(f"{', '.join(missing)}: not set; a multi-process run needs all of {list(ENV)} "
                         f"(or TAPJAX_DISTRIBUTED=auto on a cluster JAX detects)")
    address = env["JAX_COORDINATOR_ADDRESS"]
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"JAX_COORDINATOR_ADDRESS: expected host:port, got {address!r}")
    n = _int("JAX_NUM_PROCESSES", env["JAX_NUM_PROCESSES"], 1)
    pid = _int("JAX_PROCESS_ID", env["JAX_PROCESS_ID"], 0)
    if pid >= n:
        raise ValueError(f"JAX_PROCESS_ID: {pid} is not below JAX_NUM_PROCESSES={n}")
    jax.distributed.initialize(coordinator_address=address, num_processes=n, process_id=pid)
    return True


def shutdown() -> None:
    """Leaves the multi-process run (every process at its end; nothing in one process): without it a
    process that ends first waits at JAX's exit barrier for the others, up to its timeout."""
    if is_initialized():
        jax.distributed.shutdown()


def is_initialized() -> bool:
    return jax.distributed.is_initialized()


def is_primary() -> bool:
    """Whether this process writes the run's files: process 0 (always true in one process)."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Waits until every process reaches the barrier `name` (nothing in one process): after process 0
    writes or removes what the others read next."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def put(tree, sharding):
    """`jax.device_put(tree, sharding)`, also where `sharding` spans other processes' devices: there
    each process passes the same values, and a local `jax.Array` (which JAX places only on
    addressable devices) goes through NumPy first; a PRNG key array through its key data."""
    if jax.process_count() == 1 or sharding.is_fully_addressable:
        return jax.device_put(tree, sharding)

    def one(x):
        if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            return jax.random.wrap_key_data(one(jax.random.key_data(x)), impl=jax.random.key_impl(x))
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return jax.device_put(x, sharding)
        return jax.device_put(np.asarray(x), sharding)

    return jax.tree.map(one, tree)


def to_host(tree):
    """Every array of `tree` as a NumPy array on this process, whole: a local or fully replicated
    array directly, one split over several processes' devices gathered from all of them (every
    process must call it, in the same order)."""
    def one(x):
        if not isinstance(x, jax.Array) or x.is_fully_addressable or x.is_fully_replicated:
            return np.asarray(x)
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))

    return jax.tree.map(one, tree)
