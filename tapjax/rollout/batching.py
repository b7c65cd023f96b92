"""Many episodes through one compiled rollout: fixed-size batches, split over the devices.

The environment batch (and the knobs) are split over all visible devices (`jax.sharding`, a 1-D
mesh "env"); with one device nothing changes.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from tapjax import _checks, distributed
from tapjax.rollout.loop import Record


def env_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    return Mesh(np.asarray(devices if devices is not None else jax.devices()), ("env",))


def shard(tree, mesh: Mesh):
    """Puts every (B, ...) array of `tree` split over the mesh's "env" axis (B divisible by its size)."""
    return distributed.put(tree, NamedSharding(mesh, PartitionSpec("env")))


def replicate(tree, mesh: Mesh):
    spec = NamedSharding(mesh, PartitionSpec())
    return jax.tree.map(lambda x: distributed.put(x, spec) if isinstance(x, jax.Array) else x, tree)


def batch_size(batch: int, mesh: Mesh | None = None) -> int:
    """The batch `run_batched` runs for a requested `batch`: rounded up to a multiple of the mesh's
    devices (at least one environment per device)."""
    per = len((mesh or env_mesh()).devices.flat)
    return max(per, (batch + per - 1) // per * per)


def run_batched(run: Callable, params, task_arg: np.ndarray, seeds: np.ndarray, knobs: Any,
                batch: int, mesh: Mesh | None = None, progress: Callable | None = None,
                reset_ids: np.ndarray | None = None, splits: np.ndarray | None = None,
                stop_at: np.ndarray | None = None, last: list | None = None) -> Record:
    """Runs `len(task_arg)` episodes in batches of exactly `batch` environments (the last padded
    with repeats that are dropped; sharded over `mesh`), results on host.

    Episode i uses reset key fold_in(key(seeds[i]), reset_ids[i]) (default: its index; episodes
    with equal ids start from the same state) and the batch's decision key
    fold_in(key(seeds[i0]), i0) of its first episode i0, so results do not depend on how many
    episodes are run together only through the batch composition (fixed for a fixed `batch`).
    `knobs`: None, or a pytree of (len(task_arg), ...) arrays (e.g. `tapjax.Knobs`); `splits`: None
    or (len(task_arg),) instruction splits (0 train, 1 eval); `stop_at`: None or (len(task_arg),)
    control steps after which each episode stops (`make_rollout`). With a list `last`, each batch's
    final `State` (on device, padding included) is appended to it.
    """
    mesh = mesh or env_mesh()
    n = len(task_arg)
    if n == 0:
        raise ValueError("task_arg: no episodes to run")
    batch = batch_size(batch, mesh)  # fixed: every call has one shape (one compile)
    params = replicate(params, mesh)
    out = []
    for i0 in range(0, n, batch):
        idx = np.arange(i0, i0 + batch) % n  # pad the last batch with repeats (dropped below)
        ids = idx if reset_ids is None else np.asarray(reset_ids)[idx]
        keys = jax.vmap(lambda s, i: jax.random.fold_in(jax.random.key(s), i))(jnp.asarray(seeds[idx]),
                                                                               jnp.asarray(ids))
        batch_knobs = None if knobs is None else jax.tree.map(lambda v: jnp.asarray(np.asarray(v)[idx]), knobs)
        batch_splits = None if splits is None else jnp.asarray(np.asarray(splits)[idx], jnp.int32)
        batch_stop = None if stop_at is None else jnp.asarray(np.asarray(stop_at)[idx], jnp.int32)
        args = shard((keys, jnp.asarray(np.asarray(task_arg)[idx], jnp.int32), batch_knobs, batch_splits,
                      batch_stop), mesh)
        # make_rollout's runs name their batch; another callable's out-of-memory is named here.
        with _checks.sizes_on_out_of_memory("rollout", f"a batch of {batch} environments (run_batched's batch)"):
            final, rec = run(params, *args[:2], jax.random.fold_in(jax.random.key(int(seeds[i0])), i0), *args[2:])
        if last is not None:
            last.append(final)
        take = min(batch, n - i0)
        rec = distributed.to_host(rec)  # split over several processes' devices: gathered on every one
        out.append(Record(*(x[:take] for x in rec[:4]), jax.tree.map(lambda x: x[:, :take], rec.aux),
                          None if rec.trace is None else jax.tree.map(lambda x: x[:, :take], rec.trace)))
        if progress:
            progress(take)
    return _concatenate(out)


def _concatenate(records: list[Record]) -> Record:
    def per_env(xs):
        return np.concatenate(xs, 0)

    def per_step(*xs):
        return np.concatenate(xs, 1)

    return Record(per_env([r.completed for r in records]), per_env([r.steps_at for r in records]),
                  per_env([r.success for r in records]), per_env([r.nonfinite for r in records]),
                  jax.tree.map(per_step, *[r.aux for r in records]),
                  None if records[0].trace is None else jax.tree.map(per_step, *[r.trace for r in records]))
