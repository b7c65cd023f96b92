"""`sample_and_select`: one TapSampling decision for B environments, in one XLA computation.

    policy chunks (B, N, H, A) ──► VAE encoder ──► (B, N) posteriors ──► mixture ──► (B, M) latents ──► decoder
          │                                                                                            │
          └──────────────────────────── candidates (B, K = N + M, H, A) ◄─────────────────────────────┘
    obs, instruction ──► verifier backbone (once per env) ──► head over all K candidates ──► scores (B, K)
                                                                               select ──► action (B, H, A)

`_pipeline` reads as the paper's three parts: 1. sampling (N policy chunks, then M more from the
configured sampler), 2. verification (the shared-backbone verifier scores all K), 3. selection
(threshold, score-weighted mean, or the best). There is no Python loop over B or K: the samplers
are vmapped over environments, the VAE and the verifier head are batched over candidates.

Static settings (shapes, the compiled samplers and rules) live in a `SamplerConfig`; per-environment
settings that experiments vary inside one batch are traced `Knobs` (threshold, how many candidates
count, which compiled sampler, the sign of the scores, which compiled selection rule), so ablation
arms (the ensembles, the top-scored candidate, TapSampling) share one compiled call.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from tapjax import _checks, vae as vae_lib, verifier as verifier_lib
from tapjax.backbones import check_instruction
from tapjax.config import STRATEGIES, SamplerConfig
from tapjax.model import Model
from tapjax.sampling import PolicyFn, gaussian_sample, mixture_posterior_sample, sample_policy
from tapjax.selection import select


@struct.dataclass
class TapModels:
    """The trained pieces of TapSampling. `vae` may be None unless a strategy is "posterior"."""

    verifier: Model
    vae: Model | None = None


class Knobs(NamedTuple):
    """Per-environment settings, traced (one compiled call serves any values). Each (B,)."""

    threshold: jax.Array  # float: candidates scoring above it are kept
    active: jax.Array  # int in [1, K]: only the first `active` candidates count (the rest are invalid)
    sampler: jax.Array  # int: index into config.strategies of the sampler that draws the M extra chunks
    sign: jax.Array  # float: +1 selects high scores (the paper); -1 selects the lowest (the step-count study)
    rule: jax.Array  # int: index into config.rules of the selection rule (e.g. "threshold" or "mean")


def default_knobs(config: SamplerConfig, batch: int, **overrides) -> Knobs:
    """Knobs for B environments: config.threshold, all K candidates, the first strategy and rule,
    sign +1; keyword overrides (scalars or (B,) arrays) replace fields, e.g.
    `default_knobs(c, 8, threshold=0.0)`; `sampler` and `rule` also take a compiled one's name."""
    bad = sorted(set(overrides) - set(Knobs._fields))
    if bad:
        raise ValueError(f"knobs: unknown field(s) {bad}; known: {list(Knobs._fields)}")
    base = {"threshold": config.threshold, "active": config.num_candidates, "sampler": 0, "sign": 1.0, "rule": 0,
            **overrides}
    for field, compiled, cfg_field in (("sampler", config.strategies, "strategy"), ("rule", config.rules, "rule")):
        if isinstance(base[field], str):
            if base[field] not in compiled:
                raise ValueError(f"knobs.{field}: {base[field]!r} is not compiled in; config.{cfg_field} = {compiled}")
            base[field] = compiled.index(base[field])
    dtypes = {"threshold": np.float32, "active": np.int32, "sampler": np.int32, "sign": np.float32, "rule": np.int32}
    return Knobs(**{k: np.broadcast_to(np.asarray(v, dtypes[k]), (batch,)).copy() for k, v in base.items()})


class SampleSelectOutput(NamedTuple):
    action: jax.Array  # (B, H, A)
    candidates: jax.Array  # (B, K, H, A): the N policy chunks, then the M sampled ones
    scores: jax.Array  # (B, K) the verifier's scores (NaN where a candidate is not active)
    kept: jax.Array  # (B, K) bool
    valid: jax.Array  # (B,) bool


class _Draw(NamedTuple):
    """What a sampler sees: the N policy chunks and what drew them."""

    models: TapModels
    policy: PolicyFn | None
    policy_params: Any
    obs: jax.Array  # (B, O)
    instruction: jax.Array  # (B, E)
    chunks: jax.Array  # (B, N, H, A)
    config: SamplerConfig


def _posterior(d: _Draw, key, m):
    """The paper's sampler: each chunk's Action-VAE posterior, their equal mixture (each component's
    std times config.posterior_scale), M decoded draws."""
    vae = d.models.vae.module()
    mu, logvar = vae.encode(d.chunks)  # (B, N, D) each
    z = jax.vmap(mixture_posterior_sample, in_axes=(0, 0, 0, None, None))(
        jax.random.split(key, mu.shape[0]), mu, logvar, m, d.config.posterior_scale)
    return vae.decode(z)


def _gaussian(d: _Draw, key, m):
    """RoboMonkey's sampler: a diagonal Gaussian fitted to the N chunks; the gripper by majority vote."""
    return jax.vmap(gaussian_sample, in_axes=(0, 0, None, None, None))(
        jax.random.split(key, d.chunks.shape[0]), d.chunks, m, d.config.gaussian_std_floor, d.config.gripper_dims)


def _policy(d: _Draw, key, m):
    """M more draws from the policy itself."""
    return sample_policy(d.policy, d.policy_params, d.obs, d.instruction, key, m)


SAMPLERS: dict[str, Callable] = {"posterior": _posterior, "gaussian": _gaussian, "policy": _policy}
assert tuple(SAMPLERS) == STRATEGIES


def sample_more(config: SamplerConfig, strategy: str, models: TapModels | None, chunks: jax.Array, key: jax.Array, *,
                policy: PolicyFn | None = None, policy_params: Any = None, obs: jax.Array | None = None,
                instruction: jax.Array | None = None) -> jax.Array:
    """The M = config.num_samples candidates (B, M, H, A) that `SAMPLERS[strategy]` draws from the
    N policy chunks (B, N, H, A), as `sample_and_select` draws them (the Gaussian's std floor and
    gripper vote from `config`). "posterior" reads models.vae; "policy" the policy and its inputs."""
    if config.num_samples == 0:
        return chunks[:, :0]
    draw = _Draw(models, policy, policy_params, obs, instruction, chunks, config)
    return SAMPLERS[strategy](draw, key, config.num_samples)


def _sample_more(d: _Draw, key, which) -> jax.Array:
    """(B, M, H, A) from the compiled samplers, each environment taking the one `which` (B,) names."""
    m = d.config.num_samples
    if m == 0:
        return d.chunks[:, :0]
    draws = [SAMPLERS[s](d, key, m).astype(d.chunks.dtype) for s in d.config.strategies]
    out = draws[0]
    for i, x in enumerate(draws[1:], start=1):
        out = jnp.where((which == i)[:, None, None, None], x, out)
    return out


def _features(verifier: Model, obs, instruction):
    return verifier.module().features(obs, instruction)


def backbone_features(verifier: Model, obs: jax.Array, instruction: jax.Array, stream: int = 0):
    """The verifier's backbone pass, features (B, T, d_b) and mask (B, T), inside a traced function:
    on the compute stream (stream 0), or as one call on GPU stream `stream` that the compute
    stream's work runs beside until its results are needed (`SamplerConfig.backbone_stream`).

    The stream is XLA's annotation of that one call (frontend attributes `_xla_stream_annotation`,
    `inlineable` and `scheduler_hint`, attached by `jax.experimental.xla_metadata` to the call's op
    alone). Not `jax.experimental.compute_on`: it marks every op inside too, and the jnp helpers' own
    calls, marked, become async calls nested in the first, which XLA (jax 0.11) refuses to compile."""
    if stream == 0:
        return _features(verifier, obs, instruction)
    from jax.experimental.xla_metadata import set_xla_metadata

    # One call op with one result, the backbone inside: of a call with two results XLA made each
    # result's get-tuple-element an async call of its own on the stream, waited for at once (b36b42e;
    # this one-result form has not yet run on a GPU).
    features = _features_only(verifier, obs, instruction)
    # scheduler_hint: asks XLA's latency-hiding scheduler to wait for the call as late as its results
    # are needed (under the default scheduler, with or without it, XLA waited before the policy's draws)
    features = set_xla_metadata(features, _xla_stream_annotation=str(stream), inlineable="false",
                                scheduler_hint="force_delay_async")
    return features, verifier.module().backbone.token_mask(obs, instruction)  # the mask: cheap, this stream


@jax.jit
def _features_only(verifier: Model, obs, instruction):
    """The backbone's features alone, as one jitted call (its own op in the program that calls it)."""
    return _features(verifier, obs, instruction)[0]


def _pipeline(models: TapModels, obs, instruction, key, policy_chunks, policy_params, knobs: Knobs, *,
              config: SamplerConfig, policy: PolicyFn | None) -> SampleSelectOutput:
    k_policy, k_sample, k_select = jax.random.split(key, 3)
    # 2a. The verifier's backbone reads (obs, instruction) only: issued first, so that on its own
    # stream (config.backbone_stream) it runs beside the sampling below.
    shared = config.scoring == "shared"
    if shared:
        features, mask = backbone_features(models.verifier, obs, instruction, config.backbone_stream)
    # 1. Sampling: N chunks from the policy, M more from the sampler of each environment.
    if policy_chunks is None:
        chunks = sample_policy(policy, policy_params, obs, instruction, k_policy, config.num_policy)
        vc = models.verifier.config
        if chunks.shape[2:] != (vc.horizon, vc.action_dim) or chunks.shape[0] != obs.shape[0]:
            raise ValueError(f"policy: returned chunks of shape {(chunks.shape[0],) + tuple(chunks.shape[2:])}; "
                             f"expected (B, H, A) = {(obs.shape[0], vc.horizon, vc.action_dim)} (the verifier's H, A)")
    else:
        chunks = policy_chunks
    draw = _Draw(models, policy, policy_params, obs, instruction, chunks, config)
    candidates = jnp.concatenate([chunks, _sample_more(draw, k_sample, knobs.sampler)], axis=1)  # (B, K, H, A)
    # 2b. Verification: the backbone read (obs, instruction) once; the head scores all K candidates.
    if shared:
        scores = models.verifier.module().score_features(features, mask, candidates)  # (B, K)
    else:
        scores = models.verifier.module()(obs, instruction, candidates, config.scoring)
    # 3. Selection, on the active candidates, by signed score.
    active = jnp.arange(config.num_candidates)[None, :] < knobs.active[:, None]
    scores = jnp.where(active, scores, jnp.nan)
    signed = config.gripper_dims if config.sign_gripper else ()
    sels = [select(candidates, knobs.sign[:, None] * scores, knobs.threshold, gripper_dims=signed, rule=rule,
                   temperature=config.temperature, key=k_select if rule == "softmax" else None)
            for rule in config.rules]
    sel = sels[0]
    for i, other in enumerate(sels[1:], start=1):  # each environment keeps the rule its knob names
        pick = knobs.rule == i
        sel = type(sel)(*(jnp.where(pick.reshape((-1,) + (1,) * (a.ndim - 1)), b, a) for a, b in zip(sel, other)))
    return SampleSelectOutput(sel.action, candidates, scores, sel.kept, sel.valid)


_jitted = jax.jit(_pipeline, static_argnames=("config", "policy"))


def check_knobs(knobs: Knobs, config: SamplerConfig, batch: int) -> None:
    if not isinstance(knobs, Knobs):
        raise ValueError(f"knobs: expected a tapjax.Knobs (see default_knobs), got {type(knobs).__name__}")
    for name, kind in (("threshold", "float"), ("active", "int"), ("sampler", "int"), ("sign", "float"),
                       ("rule", "int")):
        _checks.check_array(f"knobs.{name}", getattr(knobs, name), shape=(batch,), kind=kind, finite=kind == "float")
    if _checks.is_concrete(knobs.threshold):
        _checks.check_threshold("knobs.threshold", knobs.threshold, shape=(batch,))
    for name, lo, hi in (("active", 1, config.num_candidates), ("sampler", 0, len(config.strategies) - 1),
                         ("rule", 0, len(config.rules) - 1)):
        v = getattr(knobs, name)
        if _checks.is_concrete(v) and batch and (int(np.min(v)) < lo or int(np.max(v)) > hi):
            raise ValueError(f"knobs.{name}: expected values in [{lo}, {hi}], got range "
                             f"[{int(np.min(v))}, {int(np.max(v))}]")
    if _checks.is_concrete(knobs.sign) and batch and not np.all(np.abs(np.asarray(knobs.sign)) == 1):
        raise ValueError(f"knobs.sign: expected +1 or -1 per environment, got {np.unique(np.asarray(knobs.sign))}")


def _validate(models, obs, instruction, key, config, policy_chunks, policy, knobs, check_values):
    if not isinstance(config, SamplerConfig):
        raise ValueError(f"config: expected a SamplerConfig, got {type(config).__name__}")
    if not isinstance(models, TapModels):
        raise ValueError(f"models: expected a TapModels, got {type(models).__name__}")
    verifier_lib.check("models.verifier", models.verifier)
    vc = models.verifier.config
    if "posterior" in config.strategies and config.num_samples > 0:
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
        verifier_lib.check_inputs(vc, obs, instruction)
    else:
        _checks.check_array("obs", obs, shape=(None, vc.obs_dim))
        check_instruction(vc.backbone, instruction, obs.shape[0], values=False)
    b = obs.shape[0]
    if b < 1:
        raise ValueError(f"obs: expected at least one environment (B >= 1), got shape {tuple(obs.shape)}")
    _checks.check_key("key", key)
    needs_policy = policy_chunks is None or ("policy" in config.strategies and config.num_samples > 0)
    if needs_policy and policy is None:
        why = "policy_chunks is None" if policy_chunks is None else "the 'policy' strategy draws M more chunks"
        raise ValueError(f"policy: a policy callable is needed ({why})")
    if policy is not None and not callable(policy):
        raise ValueError(f"policy: expected a callable (params, obs, instruction, key) -> (B, H, A), got {policy!r}")
    if policy_chunks is not None:
        _checks.check_array("policy_chunks", policy_chunks, shape=(b, None, vc.horizon, vc.action_dim))
        if policy_chunks.shape[1] != config.num_policy:
            raise ValueError(
                f"policy_chunks: expected N = config.num_policy = {config.num_policy} chunks per env, "
                f"got {policy_chunks.shape[1]} (shape {tuple(policy_chunks.shape)})"
            )
    _checks.check_dims("config.gripper_dims", config.gripper_dims, vc.action_dim)
    if knobs is not None:
        check_knobs(knobs, config, b)
    # Scoring the K candidates dominates (the head's activations; the backbone's too per candidate).
    _checks.check_memory("sample_and_select",
                         verifier_lib.activation_bytes(vc, b, config.num_candidates, config.scoring),
                         f"B = {b} environments x K = {config.num_candidates} candidates")


def sample_and_select(
    models: TapModels,
    obs: jax.Array,
    instruction: jax.Array,
    key: jax.Array,
    config: SamplerConfig = SamplerConfig(),
    *,
    policy_chunks: jax.Array | None = None,
    policy: PolicyFn | None = None,
    policy_params: Any = None,
    knobs: Knobs | None = None,
    check_values: bool = True,
) -> SampleSelectOutput:
    """Samples, scores and selects one action chunk for each of B environments, in one compiled call.

    Args:
      models: TapModels(verifier, vae).
      obs: (B, O) observations; instruction: (B, E) instruction embeddings (`tapjax.language.embed`).
      key: PRNG key.
      config: static settings (N, M, strategies, default threshold, rule, scoring mode, gripper dims).
      policy_chunks: (B, N, H, A) chunks already drawn from the policy, or None to draw them with
        `policy(policy_params, obs, instruction, key)` (one chunk per env per key, N split keys).
      policy: the policy function; needed when policy_chunks is None or strategy == "policy".
      policy_params: the policy's parameters (any pytree).
      knobs: per-environment `Knobs` (default: `default_knobs(config, B)`).
      check_values: also check obs and instruction for NaN and the knobs' ranges (a host sync);
        shapes, dtypes and configs are always checked.
    Returns:
      SampleSelectOutput(action (B, H, A), candidates (B, K, H, A), scores (B, K), kept (B, K), valid (B,)).
      Invalid candidates (non-finite entries or score) follow the NaN rules of `tapjax.select`.
    """
    _validate(models, obs, instruction, key, config, policy_chunks, policy, knobs, check_values)
    if knobs is None:
        knobs = default_knobs(config, obs.shape[0])
    # An allocation the estimate did not foresee: name the sizes.
    with _checks.sizes_on_out_of_memory("sample_and_select", f"B = {obs.shape[0]} environments x K = "
                                        f"{config.num_candidates} candidates"):
        return _jitted(models, obs, instruction, key, policy_chunks, policy_params, knobs, config=config, policy=policy)


def make_sample_and_select(config: SamplerConfig = SamplerConfig(), policy: PolicyFn | None = None):
    """A jitted `fn(models, obs, instruction, key, policy_chunks=None, policy_params=None, knobs=None)`.

    Shapes, ranks, dtypes, the key and the configs are checked when it is traced (free at run time);
    values (NaN, knob ranges) are not: inside jit the NaN rules of `tapjax.select` hold instead.
    The closure can be vmapped, scanned or jitted further inside a rollout. knobs=None: `default_knobs`.
    """
    if not isinstance(config, SamplerConfig):
        raise ValueError(f"config: expected a SamplerConfig, got {type(config).__name__}")
    if policy is not None and not callable(policy):
        raise ValueError(f"policy: expected a callable, got {policy!r}")
    fn = functools.partial(_pipeline, config=config, policy=policy)

    @jax.jit
    def sample_and_select_fn(models, obs, instruction, key, policy_chunks=None, policy_params=None, knobs=None):
        _validate(models, obs, instruction, key, config, policy_chunks, policy, knobs, check_values=False)
        if knobs is None:
            knobs = jax.tree.map(jnp.asarray, default_knobs(config, obs.shape[0]))
        return fn(models, obs, instruction, key, policy_chunks, policy_params, knobs)

    return sample_and_select_fn
