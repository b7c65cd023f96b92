"""Candidate samplers: the Action-VAE mixture posterior, RoboMonkey's Gaussian, and the policy itself.

All are pure functions of (key, inputs) and work unbatched; `jax.vmap` them over environments.
"""

from __future__ import annotations

import math
from typing import Any, Protocol, Sequence

import jax
import jax.numpy as jnp

from tapjax import _checks


class PolicyFn(Protocol):
    """A stochastic policy: (params, obs (B, O), instruction (B, E), key) -> one chunk per env (B, H, A)."""

    def __call__(self, params: Any, obs: jax.Array, instruction: jax.Array, key: jax.Array) -> jax.Array: ...


def mixture_posterior_sample(key: jax.Array, mu: jax.Array, logvar: jax.Array, num_samples: int) -> jax.Array:
    """Draws latents from the equal-weight mixture of diagonal Gaussians q_mix = 1/N sum_i N(mu_i, exp(logvar_i)).

    Each sample picks a component uniformly with replacement, then draws z ~ N(mu_i, diag exp(logvar_i)).

    Args:
      key: PRNG key.
      mu: (N, D) component means.
      logvar: (N, D) component log-variances.
      num_samples: M, the number of latents.
    Returns:
      z: (M, D).
    """
    _checks.check_array("mu", mu, ndim=2)
    _checks.check_array("logvar", logvar, shape=mu.shape)
    _checks.check_int("num_samples", num_samples, minimum=0)
    if mu.shape[0] < 1:
        raise ValueError(f"mu: expected at least one component (N >= 1), got shape {tuple(mu.shape)}")
    k_idx, k_eps = jax.random.split(key)
    idx = jax.random.randint(k_idx, (num_samples,), 0, mu.shape[0])
    eps = jax.random.normal(k_eps, (num_samples, mu.shape[1]), mu.dtype)
    return mu[idx] + jnp.exp(0.5 * logvar[idx]) * eps


def gaussian_sample(key: jax.Array, actions: jax.Array, num_samples: int, std_floor: float = 1e-3,
                    gripper_dims: Sequence[int] = ()) -> jax.Array:
    """RoboMonkey's sampler: a per-dimension Gaussian fitted to N chunks, then M draws.

    The standard deviation is the population std of each (step, dim) entry over the N chunks, floored
    at `std_floor` so that N identical chunks (or N = 1) still give a proper distribution. The
    `gripper_dims` are not sampled: as in RoboMonkey, each step's gripper is the majority vote of the
    N chunks' commands (-1 / +1 by sign, 0 and ties -> +1), the same in all M draws.

    Args:
      key: PRNG key.
      actions: (N, H, A) policy chunks.
      num_samples: M.
      std_floor: minimum std per entry, finite and > 0.
      gripper_dims: last-axis dims decided by majority vote.
    Returns:
      (M, H, A) chunks.
    """
    _checks.check_array("actions", actions, ndim=3)
    _checks.check_int("num_samples", num_samples, minimum=0)
    if actions.shape[0] < 1:
        raise ValueError(f"actions: expected at least one chunk (N >= 1), got shape {tuple(actions.shape)}")
    if not (isinstance(std_floor, (int, float)) and math.isfinite(std_floor) and std_floor > 0):
        raise ValueError(f"std_floor: expected a finite number > 0, got {std_floor!r}")
    dims = _checks.check_dims("gripper_dims", gripper_dims, actions.shape[-1])
    mean = jnp.mean(actions, axis=0)
    std = jnp.maximum(jnp.std(actions, axis=0), std_floor)
    eps = jax.random.normal(key, (num_samples,) + actions.shape[1:], actions.dtype)
    out = mean + std * eps
    if dims:
        idx = jnp.asarray(dims)
        votes = jnp.sum(jnp.where(actions[..., idx] >= 0, 1, -1), axis=0)  # (H, G)
        vote = jnp.where(votes >= 0, 1.0, -1.0).astype(out.dtype)
        out = out.at[..., idx].set(jnp.broadcast_to(vote, out.shape[:-1] + (len(dims),)))
    return out


def sample_policy(policy: PolicyFn, params: Any, obs: jax.Array, instruction: jax.Array, key: jax.Array,
                  num_draws: int) -> jax.Array:
    """`num_draws` independent policy draws for each env (N of sample_and_select; M more with the
    "policy" strategy), with split keys, in one vmapped call.

    Args:
      policy: the policy function (see `PolicyFn`).
      params: its parameters (any pytree).
      obs: (B, O); instruction: (B, E).
      key: PRNG key, split into one key per draw.
      num_draws: how many chunks per environment.
    Returns:
      (B, N, H, A) chunks.
    """
    _checks.check_int("num_draws", num_draws, minimum=1)
    keys = jax.random.split(key, num_draws)
    return jax.vmap(policy, in_axes=(None, None, None, 0), out_axes=1)(params, obs, instruction, keys)
