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


LOGVAR_LIMIT = 30.0  # log-variances are clamped to [-30, 30] (the Action-VAE itself clamps to +-10)


def mixture_posterior_sample(key: jax.Array, mu: jax.Array, logvar: jax.Array, num_samples: int,
                             scale: float = 1.0) -> jax.Array:
    """Draws latents from the equal-weight mixture of diagonal Gaussians q_mix = 1/N sum_i N(mu_i, exp(logvar_i)).

    Each sample picks a component uniformly with replacement, then draws z ~ N(mu_i, diag exp(logvar_i));
    `scale` multiplies every component's standard deviation (1: the paper's mixture; 0: the means).
    Inside jit too: a component with a non-finite mean or log-variance is never picked (a sample
    that drew it picks again among the finite ones), and log-variances are clamped to
    [-LOGVAR_LIMIT, LOGVAR_LIMIT]; with no finite component every latent is NaN (its decoded
    candidate is then invalid in `tapjax.select`).

    Args:
      key: one PRNG key.
      mu: (N, D) component means.
      logvar: (N, D) component log-variances.
      num_samples: M, the number of latents.
      scale: a finite number >= 0, the components' spread.
    Returns:
      z: (M, D).
    """
    _checks.check_key("key", key)
    if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale >= 0):
        raise ValueError(f"scale: expected a finite number >= 0, got {scale!r}")
    _checks.check_array("mu", mu, ndim=2)
    _checks.check_array("logvar", logvar, shape=mu.shape)
    _checks.check_int("num_samples", num_samples, minimum=0)
    if mu.shape[0] < 1:
        raise ValueError(f"mu: expected at least one component (N >= 1), got shape {tuple(mu.shape)}")
    # The latents, their noise and the component draw's (M, N) Gumbel noise.
    _checks.check_memory("mixture_posterior_sample",
                         (3.0 * mu.shape[1] + 2.0 * mu.shape[0]) * num_samples * mu.dtype.itemsize,
                         f"M = {num_samples} latents of D = {mu.shape[1]} from N = {mu.shape[0]} components")
    k_idx, k_eps = jax.random.split(key)
    ok = jnp.all(jnp.isfinite(mu), axis=1) & jnp.all(jnp.isfinite(logvar), axis=1)  # (N,)
    idx = jax.random.randint(k_idx, (num_samples,), 0, mu.shape[0])
    again = jax.random.categorical(jax.random.fold_in(k_idx, 1), jnp.where(ok, 0.0, -jnp.inf), shape=(num_samples,))
    idx = jnp.where(ok[idx], idx, again)
    eps = jax.random.normal(k_eps, (num_samples, mu.shape[1]), mu.dtype)
    z = mu[idx] + scale * jnp.exp(0.5 * jnp.clip(logvar[idx], -LOGVAR_LIMIT, LOGVAR_LIMIT)) * eps
    return jnp.where(jnp.any(ok), z, jnp.nan)


def gaussian_sample(key: jax.Array, actions: jax.Array, num_samples: int, std_floor: float = 1e-3,
                    gripper_dims: Sequence[int] = ()) -> jax.Array:
    """RoboMonkey's sampler: a per-dimension Gaussian fitted to N chunks, then M draws.

    The standard deviation is the population std of each (step, dim) entry over the N chunks, floored
    at `std_floor` so that N identical chunks (or N = 1) still give a proper distribution. The
    `gripper_dims` are not sampled: as in RoboMonkey, each step's gripper is the majority vote of the
    N chunks' commands (-1 / +1 by sign, 0 and ties -> +1), the same in all M draws. Inside jit
    too, a chunk with a non-finite entry is left out of the fit and the vote; with none left, the
    samples are NaN (invalid candidates in `tapjax.select`).

    Args:
      key: PRNG key.
      actions: (N, H, A) policy chunks.
      num_samples: M.
      std_floor: minimum std per entry, finite and > 0.
      gripper_dims: last-axis dims decided by majority vote.
    Returns:
      (M, H, A) chunks.
    """
    _checks.check_key("key", key)
    _checks.check_array("actions", actions, ndim=3)
    _checks.check_int("num_samples", num_samples, minimum=0)
    if actions.shape[0] < 1:
        raise ValueError(f"actions: expected at least one chunk (N >= 1), got shape {tuple(actions.shape)}")
    if not (isinstance(std_floor, (int, float)) and math.isfinite(std_floor) and std_floor > 0):
        raise ValueError(f"std_floor: expected a finite number > 0, got {std_floor!r}")
    dims = _checks.check_dims("gripper_dims", gripper_dims, actions.shape[-1])
    _checks.check_memory("gaussian_sample", 2.0 * num_samples * actions[0].size * actions.dtype.itemsize,
                         f"M = {num_samples} chunks of {tuple(actions.shape[1:])}")
    # Only chunks with every entry finite enter the fit (inside jit too); with none, NaN samples.
    ok = jnp.all(jnp.isfinite(actions), axis=(1, 2))  # (N,)
    w = ok.astype(actions.dtype)[:, None, None]
    n_ok = jnp.sum(ok)
    safe = jnp.where(w > 0, actions, 0.0)
    mean = jnp.sum(safe, axis=0) / jnp.maximum(n_ok, 1)
    std = jnp.maximum(jnp.sqrt(jnp.sum(w * (safe - mean) ** 2, axis=0) / jnp.maximum(n_ok, 1)), std_floor)
    eps = jax.random.normal(key, (num_samples,) + actions.shape[1:], actions.dtype)
    out = jnp.where(n_ok > 0, mean + std * eps, jnp.nan)
    if dims:
        idx = jnp.asarray(dims)
        votes = jnp.sum(jnp.where(ok[:, None, None], jnp.where(actions[..., idx] >= 0, 1, -1), 0), axis=0)  # (H, G)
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
    _checks.check_key("key", key)
    _checks.check_int("num_draws", num_draws, minimum=1)
    keys = jax.random.split(key, num_draws)
    return jax.vmap(policy, in_axes=(None, None, None, 0), out_axes=1)(params, obs, instruction, keys)
