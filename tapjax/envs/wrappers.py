"""Batched stepping with finished environments frozen (brax's wrappers are the model).

    step = wrappers.batch_step(env)
    states = step(states, actions)    # states (B, ...), actions (B, A): env.step vmapped; done ones unchanged

Rollouts, collection and rendering all step through this, so a finished episode's state, success
and metrics stay exactly as they were when it ended.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp


def freeze(done: jax.Array, old, new):
    """`old` where done (B,) else `new`, leaf by leaf (leaves with leading axis B)."""
    return jax.tree.map(lambda o, n: jnp.where(done.reshape((-1,) + (1,) * (n.ndim - 1)), o, n), old, new)


def batch_step(env) -> Callable:
    """`step(states, actions) -> states`: `env.step` over a batch, environments already done frozen."""

    def step(states, actions):
        return freeze(states.done, states, jax.vmap(env.step)(states, actions))

    return step
