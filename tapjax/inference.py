"""`sample_and_select`: one TapSampling decision for B environments, in one XLA computation.

    policy chunks (B, N, H, A) ──► VAE encoder ──► (B, N) posteriors ──► mixture ──► (B, M) latents ──► decoder
          │                                                                                            │
          └──────────────────────────── candidates (B, K = N + M, H, A) ◄─────────────────────────────┘
    obs, tokens ──► verifier backbone (once per env) ──► head over all K candidates ──► scores (B, K)
                                                                               select ──► action (B, H, A)

There is no Python loop over B or K: the samplers are vmapped over environments, the VAE and the
verifier head are batched over candidates. Static settings live in a `SamplerConfig`.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from tapjax import _checks, vae as vae_lib, verifier as verifier_lib
from tapjax.config import SamplerConfig
from tapjax.model import Model
from tapjax.sampling import PolicyFn, gaussian_sample, mixture_posterior_sample, sample_policy
from tapjax.selection import select


@struct.dataclass
class TapModels:
    """The trained pieces of TapSampling. `vae` may be None unless strategy == "posterior"."""

    verifier: Model
    vae: Model | None = None


class SampleSelectOutput(NamedTuple):
    action: jax.Array  # (B, H, A)
    candidates: jax.Array  # (B, K, H, A): the N policy chunks, then the M sampled ones
    scores: jax.Array  # (B, K)
    kept: jax.Array  # (B, K) bool
    valid: jax.Array  # (B,) bool


def _pipeline(models: TapModels, obs, tokens, key, policy_chunks, policy_params, *, config: SamplerConfig,
              policy: PolicyFn | None) -> SampleSelectOutput:
    b = obs.shape[0]
    k_policy, k_sample, k_select = jax.random.split(key, 3)
    if policy_chunks is None:
        chunks = sample_policy(policy, policy_params, obs, tokens, k_policy, config.num_policy)
    else:
        chunks = policy_chunks
    m = config.num_samples
    if m == 0:
        extra = chunks[:, :0]
    elif config.strategy == "posterior":
        vae = models.vae.module()
        mu, logvar = vae.encode(chunks)  # (B, N, D) each
        z = jax.vmap(mixture_posterior_sample, in_axes=(0, 0, 0, None))(jax.random.split(k_sample, b), mu, logvar, m)
        extra = vae.decode(z)  # (B, M, H, A)
    elif config.strategy == "gaussian":
        extra = jax.vmap(gaussian_sample, in_axes=(0, 0, None, None))(
            jax.random.split(k_sample, b), chunks, m, config.gaussian_std_floor
        )
    else:  # "policy"
        extra = sample_policy(policy, policy_params, obs, tokens, k_sample, m)
    candidates = jnp.concatenate([chunks, extra.astype(chunks.dtype)], axis=1)
    scores = models.verifier.module()(obs, tokens, candidates, config.scoring)
    sel = select(
        candidates, scores, config.threshold, gripper_dims=config.gripper_dims, rule=config.rule,
        temperature=config.temperature, key=k_select if config.rule == "softmax" else None,
    )
    return SampleSelectOutput(sel.action, candidates, scores, sel.kept, sel.valid)


_jitted = jax.jit(_pipeline, static_argnames=("config", "policy"))


def _validate(models, obs, tokens, key, config, policy_chunks, policy, check_values):
    if not isinstance(config, SamplerConfig):
        raise ValueError(f"config: expected a SamplerConfig, got {type(config).__name__}")
    if not isinstance(models, TapModels):
        raise ValueError(f"models: expected a TapModels, got {type(models).__name__}")
    verifier_lib.check("models.verifier", models.verifier)
    vc = models.verifier.config
    if config.strategy == "posterior" and config.num_samples > 0:
        if models.vae is None:
            raise ValueError("models.vae: the 'posterior' strategy needs an Action-VAE, got None")
        vae_lib.check("models.vae", models.vae)
        ac = models.vae.config
        if (ac.horizon, ac.action_dim) != (vc.horizon, vc.action_dim):
            raise ValueError(
                f"models: the VAE reads chunks of (H, A) = {(ac.horizon, ac.action_dim)} but the verifier "
                f"scores {(vc.horizon, vc.action_dim)}"
            )
    if check_values:
        verifier_lib.check_inputs(vc, obs, tokens)
    else:
        _checks.check_array("obs", obs, shape=(None, vc.obs_dim))
        _checks.check_array("tokens", tokens, shape=(obs.shape[0], None), kind="int")
    b = obs.shape[0]
    if not (hasattr(key, "dtype") and (jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
                                        or (key.dtype == jnp.uint32 and key.shape == (2,)))):
        raise ValueError(f"key: expected a PRNG key (jax.random.key or PRNGKey), got {getattr(key, 'dtype', key)!r}")
    needs_policy = policy_chunks is None or (config.strategy == "policy" and config.num_samples > 0)
    if needs_policy and policy is None:
        why = "policy_chunks is None" if policy_chunks is None else "the 'policy' strategy draws M more chunks"
        raise ValueError(f"policy: a policy callable is needed ({why})")
    if policy is not None and not callable(policy):
        raise ValueError(f"policy: expected a callable (params, obs, tokens, key) -> (B, H, A), got {policy!r}")
    if policy_chunks is not None:
        _checks.check_array("policy_chunks", policy_chunks, shape=(b, None, vc.horizon, vc.action_dim))
        if policy_chunks.shape[1] != config.num_policy:
            raise ValueError(
                f"policy_chunks: expected N = config.num_policy = {config.num_policy} chunks per env, "
                f"got {policy_chunks.shape[1]} (shape {tuple(policy_chunks.shape)})"
            )
    _checks.check_dims("config.gripper_dims", config.gripper_dims, vc.action_dim)


def sample_and_select(
    models: TapModels,
    obs: jax.Array,
    tokens: jax.Array,
    key: jax.Array,
    config: SamplerConfig = SamplerConfig(),
    *,
    policy_chunks: jax.Array | None = None,
    policy: PolicyFn | None = None,
    policy_params: Any = None,
    check_values: bool = True,
) -> SampleSelectOutput:
    """Samples, scores and selects one action chunk for each of B environments, in one compiled call.

    Args:
      models: TapModels(verifier, vae).
      obs: (B, O) observations; tokens: (B, L) instruction token ids.
      key: PRNG key.
      config: static settings (N, M, strategy, threshold, rule, scoring mode, gripper dims).
      policy_chunks: (B, N, H, A) chunks already drawn from the policy, or None to draw them with
        `policy(policy_params, obs, tokens, key)` (one chunk per env per key, N split keys).
      policy: the policy function; needed when policy_chunks is None or strategy == "policy".
      policy_params: the policy's parameters (any pytree).
      check_values: also check obs for NaN and token ids for range (a host sync); shapes, dtypes
        and configs are always checked.
    Returns:
      SampleSelectOutput(action (B, H, A), candidates (B, K, H, A), scores (B, K), kept (B, K), valid (B,)).
      Invalid candidates (non-finite entries or score) follow the NaN rules of `tapjax.select`.
    """
    _validate(models, obs, tokens, key, config, policy_chunks, policy, check_values)
    return _jitted(models, obs, tokens, key, policy_chunks, policy_params, config=config, policy=policy)


def make_sample_and_select(config: SamplerConfig = SamplerConfig(), policy: PolicyFn | None = None):
    """A jitted `fn(models, obs, tokens, key, policy_chunks=None, policy_params=None)` for this config.

    No boundary checks on the call (use `sample_and_select` once to validate shapes); the closure
    can be vmapped, scanned or jitted further inside a rollout.
    """
    if not isinstance(config, SamplerConfig):
        raise ValueError(f"config: expected a SamplerConfig, got {type(config).__name__}")
    if policy is not None and not callable(policy):
        raise ValueError(f"policy: expected a callable, got {policy!r}")
    fn = functools.partial(_pipeline, config=config, policy=policy)

    @jax.jit
    def sample_and_select_fn(models, obs, tokens, key, policy_chunks=None, policy_params=None):
        return fn(models, obs, tokens, key, policy_chunks, policy_params)

    return sample_and_select_fn
