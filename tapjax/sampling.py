"""Candidate samplers: the Action-VAE mixture posterior, RoboMonkey's Gaussian, and the policy itself.

All are pure functions of (key, inputs) and work unbatched; `jax.vmap` them over environments.
"""

from __future__ import annotations

from typing import Any, Protocol

import jax
import jax.numpy as jnp

from tapjax import _checks


class PolicyFn(Protocol):
    """A stochastic policy: (params, obs (B, O), tokens (B, L), key) -> one chunk per env (B, H, A)."""

    def __call__(self, params: Any, obs: jax.Array, tokens: jax.Array, key: jax.Array) -> jax.Array: ...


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


def gaussian_sample(key: jax.Array, actions: jax.Array, num_samples: int, std_floor: float = 1e-3) -> jax.Array:
    """RoboMonkey's sampler: a per-dimension Gaussian fitted to N chunks, then M draws.

    The standard deviation is the population std of each (step, dim) entry over the N chunks, floored
    at `std_floor` so that N identical chunks (or N = 1) still give a proper distribution.

    Args:
      key: PRNG key.
      actions: (N, H, A) policy chunks.
      num_samples: M.
      std_floor: minimum std per entry, > 0.
    Returns:
      (M, H, A) chunks.
    """
    _checks.check_array("actions", actions, ndim=3)
    _checks.check_int("num_samples", num_samples, minimum=0)
    if actions.shape[0] < 1:
        raise ValueError(f"actions: expected at least one chunk (N >= 1), got shape {tuple(actions.shape)}")
    if not std_floor > 0:
        raise ValueError(f"std_floor: expected > 0, got {std_floor!r}")
    mean = jnp.mean(actions, axis=0)
    std = jnp.maximum(jnp.std(actions, axis=0), std_floor)
    eps = jax.random.normal(key, (num_samples,) + actions.shape[1:], actions.dtype)
    return mean + std * eps


def sample_policy(policy: PolicyFn, params: Any, obs: jax.Array, tokens: jax.Array, key: jax.Array,
                  num_samples: int) -> jax.Array:
    """`num_samples` independent policy draws for each env, with split keys, in one vmapped call.

    Args:
      policy: the policy function (see `PolicyFn`).
      params: its parameters (any pytree).
      obs: (B, O); tokens: (B, L).
      key: PRNG key, split into one key per draw.
      num_samples: N.
    Returns:
      (B, N, H, A) chunks.
    """
    _checks.check_int("num_samples", num_samples, minimum=1)
    keys = jax.random.split(key, num_samples)
    return jax.vmap(policy, in_axes=(None, None, None, 0), out_axes=1)(params, obs, tokens, keys)
