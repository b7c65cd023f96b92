"""`make_rollout`: an env and a decider as one `run` on the device or the host driver."""

from __future__ import annotations

import functools
from typing import Callable

import jax.numpy as jnp

from tapjax import _checks
from tapjax.rollout.device import device_rollout
from tapjax.rollout.host import host_rollout
from tapjax.rollout.schedule import RolloutConfig, default_loop


def make_rollout(env, decide: Callable, config: RolloutConfig = RolloutConfig()) -> Callable:
    """`run(params, keys (B,), task_arg (B,), key, knobs=None, split=None, stop_at=None) -> (last
    State, Record)`; split (B,) int picks each environment's instruction paraphrases (0 train, 1
    eval; None: the env's); stop_at (B,) int freezes each environment once it has taken that many
    control steps, so `last` holds the states a policy visits (None: no limit). The decisions do not
    depend on stop_at: the same keys give the same trajectory up to each environment's stop.

    config.loop "device": one jitted program (`tapjax.rollout.device`); "host": a Python loop over
    jitted pieces, the env's reset and step shared by every rollout of an env config in the process
    and the decider compiled on its own (`tapjax.rollout.host`). Both drive the one loop
    (`tapjax.rollout.loop.run_cycles`) and give the same rollout (tests/test_rollout.py); "auto"
    picks `default_loop()`.
    """
    loop = default_loop() if config.loop == "auto" else config.loop
    inner = (device_rollout if loop == "device" else host_rollout)(env, decide, config)

    @functools.wraps(inner)
    def run(params, keys, task_arg, key, knobs=None, split=None, stop_at=None):
        _check_run_keys(keys, task_arg, key)
        # Name the batch that did not fit, not only XLA's byte count.
        with _checks.sizes_on_out_of_memory("rollout", f"a batch of {keys.shape[0]} environments"):
            return inner(params, keys, task_arg, key, knobs, split, stop_at)

    return run


def _check_run_keys(keys, task_arg, key) -> None:
    """A rollout's reset keys, one per environment (B,), and its one decision key (works on tracers)."""
    if jnp.ndim(task_arg) != 1:
        raise ValueError(f"task_arg: expected one task index (or chain id) per environment, shape (B,), "
                         f"got shape {jnp.shape(task_arg)}")
    _checks.check_key("keys", keys, shape=(jnp.shape(task_arg)[0],))
    _checks.check_key("key", key)
