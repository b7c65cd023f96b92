"""The one execution loop: cycles of the protocol's steps, decisions at its decision steps, one
batched env step per step, and the per-environment bookkeeping.

`run_cycles` is written once; a `Driver` says how its control flow runs. The device driver
(`tapjax.rollout.device`) traces it into one program (a `lax.while_loop` over cycles, a `lax.scan`
over steps, a `lax.cond` per decision step); the host driver (`tapjax.rollout.host`) runs it in
Python over jitted pieces (the env's reset and step, the decider) that every rollout of the
process shares. Both run the same steps in the same order, so both give the same record.

Environments that are done stay frozen (`tapjax.envs.wrappers`); the loop ends when all are done.
In a chain, a subtask that succeeds mid-cycle ends that environment's cycle: it waits, frozen and
not counting steps, until the next cycle, whose fresh decisions read the new instruction (the
authors' `rollout_hi3` returns on success and the next subtask's call starts a new cycle, so no
chunk planned for one subtask is executed in the next).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tapjax.envs import wrappers
from tapjax.rollout.schedule import RolloutConfig, decision_slot, planned_action


class Record(NamedTuple):
    """What a rollout reports per environment (B leading) and per decision (D, B leading)."""

    completed: jax.Array  # (B,) subtasks done (single task: 0 / 1)
    steps_at: jax.Array  # (B, 5) control steps spent in each subtask (0 where never reached)
    success: jax.Array  # (B,) the episode ended in success (chain: all five done; a chain still waiting
    # for its next cycle when the cycles ran out has not)
    nonfinite: jax.Array  # (B,) control steps where the physics, an action or a decider's aux was NaN / inf
    aux: Any  # the decider's aux, stacked over decisions: leaves (D, B, ...); aux["live"] (D, B) marks the
    # decisions taken while the environment was not done (decisions never reached keep zeros / False)
    trace: Any = None  # with RolloutConfig.trace: {"qpos", "led", "light", "done", "subtask"}, leaves (T, B, ...)


def finite(tree) -> jax.Array:
    """(B,) bool: every floating leaf (B, ...) of `tree` finite in that environment."""
    leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x.reshape(x.shape[0], -1)), axis=1) for x in leaves]), axis=0)


def knobs_at(knobs, i):
    """The knobs a decider sees: with a dict, "decision" holds the index of the current decision."""
    return dict(knobs, decision=jnp.asarray(i, jnp.int32)) if isinstance(knobs, dict) else knobs


def decision(decide, params, state, instruction, key, knobs):
    """The decider's chunk (B, H, A) and aux, aux with "_ok" (chunk and aux finite)."""
    chunk, aux = decide(params, state, instruction, key, knobs)
    return chunk, dict(aux, _ok=finite(chunk) & (finite(aux) if jax.tree.leaves(aux) else True))


def place(chunks, made, chunk, j):
    """Chunk into slot j of the cycle's (q, B, H, A) chunks; made (q,) marks it."""
    chunks = jax.lax.dynamic_update_index_in_dim(chunks, chunk.astype(chunks.dtype), j, 0)
    return chunks, made | (jnp.arange(made.shape[0]) == j)


def subtask(s) -> jax.Array:
    """(B,) int: each environment's current subtask (0 for single-task environments)."""
    return s.info.get("subtask", jnp.zeros(s.done.shape, jnp.int32))


def stopped(steps_at, stop_at) -> jax.Array:
    """(B,) bool: the environments that have taken their `stop_at` control steps."""
    return jnp.sum(steps_at, axis=1) >= stop_at


def no_stop(keys) -> jax.Array:
    """stop_at for "no limit": (B,) int32 max."""
    return jnp.full(keys.shape[:1], np.iinfo(np.int32).max, jnp.int32)


def act(step, config: RolloutConfig, s, chunks, made, t, steps_at, bad, last_ok, sub0, stop_at):
    """Step t of a cycle: the planned action, one batched env step, the bookkeeping. sub0 (B,): the
    subtask each environment was on when the cycle began; one that has moved on since waits for
    the next cycle (frozen, no step counted); one that has taken its stop_at (B,) steps stays
    frozen. Returns (state, steps_at, bad, trace row or None)."""
    action = planned_action(chunks, made, t, config.decide_at, config.gripper_dims)
    sub = subtask(s)
    hold = (sub != sub0) | stopped(steps_at, stop_at)
    live = ~s.done & ~hold
    steps_at = steps_at + (live[:, None] & (jnp.arange(steps_at.shape[1]) == sub[:, None]))
    s2 = wrappers.freeze(hold, s, step(s, action))
    ok = finite(action) & last_ok & ~s2.info["nonfinite"]
    return s2, steps_at, bad + (live & ~ok), trace_row(s2) if config.trace else None


def trace_row(s) -> dict:
    return {"qpos": s.data.qpos, "led": s.info["led"], "light": s.info["light"], "done": s.done,
            "subtask": subtask(s)}


def empty_trace(config: RolloutConfig, s0):
    """The trace buffer: every step's row, steps never run filled with the first state, done."""
    t_max = config.num_cycles * config.cycle
    trace = jax.tree.map(lambda x: jnp.broadcast_to(x, (t_max,) + x.shape), trace_row(s0))
    trace["done"] = jnp.ones_like(trace["done"])
    return trace


class Driver(NamedTuple):
    """How `run_cycles` runs: its control flow and its pieces, traced (device) or in Python (host)."""

    while_cycles: Callable  # (cond, body, carry) -> carry: body while cond(carry)
    scan_steps: Callable  # (body, carry, num_steps) -> carry: body(carry, t) for t = 0 .. num_steps - 1
    when: Callable  # (pred, fn, operand) -> fn(operand) if pred else operand
    new_cycle: Callable  # () -> (chunks (q, B, H, A) zeros, made (q,) False, last_ok placeholder)
    decide: Callable  # (s, i) -> (chunk (B, H, A), aux with "_ok"): decision i of the episode
    place: Callable  # (chunks, made, chunk, j) -> (chunks, made)
    act: Callable  # (s, chunks, made, t, steps_at, bad, last_ok, sub0, stop_at) -> (s, steps_at, bad, row)
    keep_decision: Callable  # (buffer, i, aux) -> buffer: decision i's aux recorded
    keep_row: Callable  # (buffer, i, row) -> buffer: step i's trace row recorded
    first_cycle: Any = 0  # the cycle counter's start (0, or a traced int32 0)


def run_cycles(driver: Driver, config: RolloutConfig, s, steps_at, bad, decisions, trace, stop_at):
    """The episode from state s: cycles until every environment is done or stopped, or the cycles
    run out. Returns (state, steps_at, bad, decisions, trace) with each decision's aux (its "live":
    the environment was not done) and each step's trace row (with config.trace) kept by the driver."""
    q, cycle = len(config.decide_at), config.cycle

    def cycle_body(carry):
        n, s, steps_at, bad, decisions, trace = carry
        sub0 = subtask(s)
        chunks, made, last_ok = driver.new_cycle()

        def one_step(carry, t):
            s, chunks, made, last_ok, steps_at, bad, decisions, trace = carry
            decides, j = decision_slot(config, t)

            def decide_now(operand):
                s, chunks, made, last_ok, decisions = operand
                i = n * q + j
                chunk, aux = driver.decide(s, i)
                chunks, made = driver.place(chunks, made, chunk, j)
                last_ok = aux.pop("_ok")
                decisions = driver.keep_decision(decisions, i, dict(aux, live=~s.done))
                return s, chunks, made, last_ok, decisions

            s, chunks, made, last_ok, decisions = driver.when(decides, decide_now,
                                                              (s, chunks, made, last_ok, decisions))
            s, steps_at, bad, row = driver.act(s, chunks, made, t, steps_at, bad, last_ok, sub0, stop_at)
            if config.trace:
                trace = driver.keep_row(trace, n * cycle + t, row)
            return s, chunks, made, last_ok, steps_at, bad, decisions, trace

        carry = driver.scan_steps(one_step, (s, chunks, made, last_ok, steps_at, bad, decisions, trace), cycle)
        s, _, _, _, steps_at, bad, decisions, trace = carry
        return n + 1, s, steps_at, bad, decisions, trace

    def more(carry):
        n, s, steps_at = carry[:3]
        return (n < config.num_cycles) & ~jnp.all(s.done | stopped(steps_at, stop_at))

    # A while loop, not a fixed count: it stops once every environment is done (a batch of failed
    # chains costs one subtask, not five).
    _, s, steps_at, bad, decisions, trace = driver.while_cycles(
        more, cycle_body, (driver.first_cycle, s, steps_at, bad, decisions, trace))
    return s, steps_at, bad, decisions, trace
