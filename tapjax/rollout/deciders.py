"""Deciders: `decide(params, obs (B, O), instruction (B, E), key, knobs) -> (chunk (B, H, A), aux)`,
what picks a chunk for every environment at every decision.

`knobs` is a pytree of (B, ...) arrays that the decider reads per environment (`tapjax.Knobs` for
TapSampling; a dict also gets "decision", the index of the current decision), so arms of an
experiment that differ only there share one compiled rollout and one batch.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from tapjax import policies
from tapjax.config import SamplerConfig
from tapjax.inference import Knobs, make_sample_and_select

NEVER = 1e9  # a threshold no score passes: selection falls back to the best valid candidate


@functools.lru_cache(maxsize=None)
def policy_decider(config) -> Callable:
    """The base policy alone: one sampled chunk per environment. params = the policy Model.
    One function per config (cached), so rollouts of one config share the compiled decision."""
    fn = policies.policy_fn(config)

    def decide(model, obs, instruction, key, knobs=None):
        return fn(model, obs, instruction, key), {}

    return decide


def tap_decider(sampler: SamplerConfig, policy_config, record_candidates: bool = False) -> Callable:
    """TapSampling through `tapjax.make_sample_and_select`: params = (policy Model, TapModels),
    knobs = `tapjax.Knobs` (per-environment threshold, active candidates, sampler, sign). aux per
    decision: the mean score of what was kept (the chosen one's when none), how many were kept,
    the best and the first (policy) candidate's score, and the candidates' spread.

    The selected chunk's gripper stays continuous (`SamplerConfig.sign_gripper` False): the rollout
    averages the cycle's overlapping chunks and then takes the sign, as the authors' `rollout_hi3`
    does with its selected chunks and as it does with the base policy's own (`policy_decider`).

    `record_candidates` adds each decision's scores (B, K) and kept (B, K) to aux (for videos).
    One function per (sampler, policy config(s), record_candidates) (cached, as `policy_decider`).

    With a tuple of policy configs, params = (tuple of policy Models, TapModels) and knobs is a dict
    with the `Knobs` fields and "policy" (B,) int: each environment's base policy (arms of several
    policies share one compiled rollout; every policy is evaluated, each environment keeps its own).
    """
    return _tap_decider(dataclasses.replace(sampler, sign_gripper=False), policy_config, record_candidates)


@functools.lru_cache(maxsize=None)
def _tap_decider(sampler: SamplerConfig, policy_config, record_candidates: bool) -> Callable:
    several = isinstance(policy_config, tuple)
    if several:
        fns = [policies.policy_fn(c) for c in policy_config]

        def fn(params, obs, instruction, key):
            models, which = params
            out = fns[0](models[0], obs, instruction, key)
            for i, (f, m) in enumerate(zip(fns[1:], models[1:]), start=1):
                out = jnp.where((which == i)[:, None, None], f(m, obs, instruction, key), out)
            return out
    else:
        fn = policies.policy_fn(policy_config)
    sample_and_select = make_sample_and_select(sampler, fn)

    def decide(params, obs, instruction, key, knobs):
        policy_models, models = params
        policy_params = (policy_models, knobs["policy"]) if several else policy_models
        out = sample_and_select(models, obs, instruction, key, policy_params=policy_params, knobs=as_knobs(knobs))
        aux = decision_aux(out, as_knobs(knobs))
        if record_candidates:
            aux.update(scores=jnp.where(jnp.isfinite(out.scores), out.scores, -1e9), kept=out.kept)  # -1e9: inactive
        return out.action, aux

    decide.sample_and_select = sample_and_select
    decide.num_candidates = sampler.num_candidates
    return decide


def as_knobs(knobs) -> Knobs:
    """`tapjax.Knobs` from a decider's knobs (a dict holding the Knobs fields and more, or Knobs)."""
    return Knobs(*(knobs[f] for f in Knobs._fields)) if isinstance(knobs, dict) else knobs


def decision_aux(out, knobs: Knobs) -> dict:
    scores, kept = out.scores, out.kept
    live = jnp.isfinite(scores)
    num_kept = jnp.sum(kept, 1)
    signed = jnp.where(live, knobs.sign[:, None] * scores, -jnp.inf)
    chosen = jnp.take_along_axis(scores, jnp.argmax(signed, 1)[:, None], 1)[:, 0]  # the fallback when none kept
    kept_mean = jnp.sum(jnp.where(kept, scores, 0.0), 1) / jnp.maximum(num_kept, 1)
    return {"selected_score": jnp.where(num_kept > 0, kept_mean, chosen),
            "num_kept": num_kept.astype(jnp.float32), "best_score": jnp.max(jnp.where(live, scores, -jnp.inf), 1),
            "first_score": scores[:, 0],
            "spread": jnp.mean(jnp.std(out.candidates, axis=1, where=live[..., None, None]), axis=(1, 2))}


def knobs_for(n_env: int, threshold: float, active: int, sampler: int = 0, sign: float = 1.0,
              rule: int = 0) -> Knobs:
    """`tapjax.Knobs` for n environments, all alike (numpy; concatenate arms with `cat_knobs`).
    `sampler` and `rule` index the decider's `SamplerConfig.strategies` and `.rules`."""
    def full(v, dtype):
        return np.full((n_env,), v, dtype)

    return Knobs(full(threshold, np.float32), full(active, np.int32), full(sampler, np.int32),
                 full(sign, np.float32), full(rule, np.int32))


def cat_knobs(parts: Sequence[Any]):
    return jax.tree.map(lambda *xs: np.concatenate(xs), *parts)
