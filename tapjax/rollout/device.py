"""The device driver of the execution loop: reset and every cycle of the episode as one jitted
program (`run_cycles` traced into a `lax.while_loop` over cycles, a `lax.scan` over each cycle's
steps and a `lax.cond` per decision step). No host round trip per step: the default off a CPU."""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from tapjax.envs import chains, wrappers
from tapjax.rollout.loop import (
    Driver,
    Record,
    act,
    decision,
    empty_trace,
    knobs_at,
    no_stop,
    place,
    run_cycles,
)
from tapjax.rollout.schedule import RolloutConfig, check_fits


def _update_at(buffer, i, value):
    return jax.tree.map(lambda buf, x: jax.lax.dynamic_update_index_in_dim(buf, x, i, 0), buffer, value)


def _scan_steps(body, carry, num_steps):
    return jax.lax.scan(lambda c, t: (body(c, t), None), carry, jnp.arange(num_steps))[0]


def device_rollout(env, decide: Callable, config: RolloutConfig) -> Callable:
    """`run(params, keys, task_arg, key, knobs=None, split=None, stop_at=None) -> (State, Record)`,
    jitted whole (see `tapjax.rollout.make_rollout`)."""
    step = wrappers.batch_step(env)
    q = len(config.decide_at)

    def from_state(params, s0, key, knobs, stop_at):
        b = s0.done.shape[0]
        chunk0, aux0 = jax.eval_shape(lambda: decide(params, s0.obs["state"], s0.obs["instruction"], key,
                                                     knobs_at(knobs, 0)))
        check_fits(config, chunk0.shape[1])
        keys = jax.random.split(key, config.num_decisions)

        def decide_at(s, i):
            return decision(decide, params, s.obs["state"], s.obs["instruction"], keys[i], knobs_at(knobs, i))

        driver = Driver(
            while_cycles=jax.lax.while_loop, scan_steps=_scan_steps,
            when=lambda pred, fn, operand: jax.lax.cond(pred, fn, lambda a: a, operand),
            new_cycle=lambda: (jnp.zeros((q,) + chunk0.shape, chunk0.dtype), jnp.zeros((q,), bool),
                               jnp.ones((b,), bool)),
            decide=decide_at, place=place,
            act=lambda *a: act(step, config, *a),
            keep_decision=_update_at, keep_row=_update_at, first_cycle=jnp.int32(0))
        aux_shapes = dict(aux0, live=jax.ShapeDtypeStruct((b,), jnp.bool_))
        # Decisions never taken keep zeros in `aux`.
        decisions = jax.tree.map(lambda x: jnp.zeros((config.num_decisions,) + x.shape, x.dtype), aux_shapes)
        steps_at = jnp.zeros((b, chains.CHAIN_LENGTH), jnp.int32)
        trace = empty_trace(config, s0) if config.trace else None
        s, steps_at, bad, decisions, trace = run_cycles(driver, config, s0, steps_at, jnp.zeros((b,), jnp.int32),
                                                        decisions, trace, stop_at)
        return s, Record(s.metrics["completed"], steps_at, (s.success > 0) & s.done, bad, decisions, trace)

    @jax.jit
    def run(params, keys, task_arg, key, knobs=None, split=None, stop_at=None):
        s0 = jax.vmap(env.reset, in_axes=(0, 0, None if split is None else 0))(keys, task_arg, split)
        return from_state(params, s0, key, knobs, no_stop(keys) if stop_at is None else stop_at)

    return run
