"""A pure training step for any `loss(params, batch, key) -> (scalar, aux)`: Optax update + parameter EMA."""

from __future__ import annotations

from typing import Any, Callable

import jax
import optax
from flax import struct


@struct.dataclass
class TrainState:
    step: jax.Array  # () int32
    params: Any
    opt_state: Any
    ema: Any  # EMA of params, or None


def ema_update(ema, params, decay: float):
    """ema <- decay * ema + (1 - decay) * params, leaf by leaf."""
    return optax.incremental_update(params, ema, 1.0 - decay)


def init_train_state(params, optimizer: optax.GradientTransformation, *, ema: bool = True) -> TrainState:
    return TrainState(
        step=jax.numpy.zeros((), jax.numpy.int32),
        params=params,
        opt_state=optimizer.init(params),
        ema=jax.tree.map(jax.numpy.copy, params) if ema else None,  # own buffers: the state can be donated
    )


def make_update(loss_fn: Callable, optimizer: optax.GradientTransformation,
                ema_decay: float | None = None) -> Callable:
    """Returns `update(state, batch, key) -> (state, (loss, aux))`, pure and jittable.

    `ema_decay` (e.g. 0.999) updates `state.ema` after every step; None leaves it untouched.
    """

    def update(state: TrainState, batch, key):
        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch, key)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        ema = state.ema
        if ema_decay is not None and ema is not None:
            ema = ema_update(ema, params, ema_decay)
        return state.replace(step=state.step + 1, params=params, opt_state=opt_state, ema=ema), (loss, aux)

    return update
