"""Progress labels measured in simulation: what executing a chunk does to the expert's remaining work.

    t_rem, demo = remaining_steps(env, states, cap)             # (B,), (B, H, A): from each state
    after = steps_after_chunks(env, states, chunks, cap)        # (B, C): after executing each chunk
    labels = progress_labels(t_rem, after, t_task)              # (B, C) on the paper's progress scale

The paper labels a chunk by its place in a demonstration (+k/T forward, -k/T reversed). In the
simulator a candidate's effect can be measured instead: `T_rem(s)` is the number of control steps the
scripted expert needs from state s to finish the current (sub)task (the first step on which it
succeeds; `cap` when it does not within `cap` steps: a broken state gets the cap). A chunk executed
open loop from s for its H steps leads to s'; its label is

    (T_rem(s) - T_rem(s')) / T,     T = T_rem(start state of the subtask)

with T_rem(s') = 0 when the task succeeds during the chunk. A chunk as good as the expert's scores
about H / T (the paper's +k/T with k = H), a chunk that costs the expert extra steps less, and one
that breaks the task (a block knocked off the table) far below zero.

The expert is the suite's waypoint follower run without its motion noise, so the labels are a
deterministic function of (state, chunk). It continues its phase machine from the state: the phases
the chunk's motion reached stay reached. Every rollout starts with a fresh step budget (`cap`), so an
episode's own timeout does not cut the measurement. Everything is pure and batched: B states times C
chunks are one vmapped rollout of H + cap steps (on a GPU one MJX batch; on a CPU C MuJoCo).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from tapjax.envs import wrappers
from tapjax.selection import binarize


def noise_free(env, max_steps: int | None = None):
    """A copy of the environment whose expert takes no motion noise (the labels' reference expert),
    with episodes of `max_steps` (default: the env's; at least every measurement's `cap`); the same
    object when nothing changes."""
    steps = env.config.max_steps if max_steps is None else max_steps
    if env.config.expert_noise == 0.0 and env.config.max_steps == steps:
        return env
    return type(env)(dataclasses.replace(env.config, expert_noise=0.0, max_steps=steps), **_chain_args(env))


def _chain_args(env) -> dict:
    return {"num_chains": env.num_chains, "seed": env.seed} if hasattr(env, "num_chains") else {}


def _check_cap(env, cap: int) -> None:
    if not isinstance(cap, int) or cap < 1:
        raise ValueError(f"cap: expected an int >= 1 (steps), got {cap!r}")
    if cap > env.max_steps:
        raise ValueError(f"cap: {cap} steps exceed the environment's episode limit ({env.max_steps}), which would end "
                         f"the measurement first; use progress_labels.noise_free(env, max_steps=cap)")


def _fresh_budget(states):
    """The states with their step counters at 0 (each measurement gets `cap` steps of its own)."""
    return states.replace(info=dict(states.info, steps=jnp.zeros_like(states.info["steps"])))


def _run(env, states, actions_for, steps: int, key):
    """Steps B environments `steps` times with `actions_for(t, states, key) -> (B, A)`; returns
    (first_success (B,) int: the 1-based step of the first success, 0 if none; the per-step
    actions (steps, B, A)). An environment stops (frozen) at its first success or when done."""
    step = wrappers.batch_step(env)
    b = states.done.shape[0]

    def body(carry, t):
        s, first = carry
        a = actions_for(t, s, jax.random.fold_in(key, t))
        stopped = s.done | (first > 0)
        s2 = wrappers.freeze(stopped, s, step(s, a))
        first = jnp.where(~stopped & s2.success, t + 1, first)
        return (s2, first), a

    (_, first), actions = jax.lax.scan(body, (states, jnp.zeros((b,), jnp.int32)), jnp.arange(steps))
    return first, actions


def remaining_steps(env, states, cap: int, horizon: int = 10):
    """T_rem of each state: the steps the noise-free expert takes to succeed from it (`cap` if it
    does not within `cap` steps; 0 for a state already done with success).

    Args:
      env: a tabletop environment (`noise_free(env)` is used).
      states: a batch of B environment states (not done, or done with success).
      cap: the step budget, at most env.max_steps (the episode limit).
      horizon: H, the length of the expert chunk returned.
    Returns:
      (t_rem (B,) int32 in [0, cap], the expert's first H actions from each state (B, H, A)).
    """
    env = noise_free(env)
    _check_cap(env, cap)
    expert = jax.vmap(env.expert)
    b = states.done.shape[0]
    first, actions = _run(env, _fresh_budget(states), lambda t, s, k: expert(s, jax.random.split(k, b)),
                          max(cap, horizon), jax.random.key(0))
    t_rem = jnp.where(first > 0, first, cap)
    t_rem = jnp.where(states.done & states.success, 0, jnp.minimum(t_rem, cap))
    return t_rem.astype(jnp.int32), jnp.swapaxes(actions[:horizon], 0, 1)


def steps_after_chunks(env, states, chunks, cap: int, gripper_dims=(-1,)):
    """T_rem after executing each chunk open loop from each state: 0 when the task succeeds during
    the chunk, else the noise-free expert's steps from where the chunk left the scene (`cap` if it
    does not succeed within `cap` steps).

    Args:
      env: a tabletop environment (`noise_free(env)` is used).
      states: B states.
      chunks: (B, C, H, A) candidate chunks; the gripper dims are executed as their sign.
      cap: the expert's step budget after the chunk.
      gripper_dims: the -1/+1 gripper dims (executed by sign, as the rollouts do).
    Returns:
      (B, C) int32 in [0, cap].
    """
    env = noise_free(env)
    _check_cap(env, cap)
    expert = jax.vmap(env.expert)
    b, c, h, _ = chunks.shape
    tiled = jax.tree.map(lambda x: jnp.repeat(x, c, axis=0), _fresh_budget(states))  # state i's copies together
    flat = binarize(chunks.reshape((b * c, h) + chunks.shape[3:]), tuple(gripper_dims))

    def actions_for(t, s, key):
        planned = flat[:, jnp.minimum(t, h - 1)]
        return jnp.where(t < h, planned, expert(s, jax.random.split(key, b * c)))

    first, _ = _run(env, tiled, actions_for, h + cap, jax.random.key(0))
    after = jnp.where(first == 0, cap, jnp.where(first <= h, 0, jnp.minimum(first - h, cap)))
    return after.reshape(b, c).astype(jnp.int32)


def progress_labels(t_rem, t_after, t_task):
    """(T_rem(s) - T_rem(s')) / T. t_rem (B,), t_after (B, C), t_task (B,) -> (B, C) float32."""
    t_task = jnp.maximum(jnp.asarray(t_task, jnp.float32), 1.0)
    return ((jnp.asarray(t_rem, jnp.float32)[:, None] - jnp.asarray(t_after, jnp.float32)) / t_task[:, None])
