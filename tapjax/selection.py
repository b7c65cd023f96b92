"""Selection: one action chunk from K scored candidates.

NaN rules (they hold inside jit too): a candidate with any non-finite entry, or a non-finite score,
is invalid; it is never kept, never chosen and never enters an average. If no candidate is valid
the first candidate is returned with `valid = False`. A non-finite threshold (traced; a concrete
one is refused) keeps nothing: the "threshold" rule then returns the best valid candidate with
`valid = False`.

Rules:
  "threshold" (the paper): kept = valid & (score > threshold). With any kept, the action is the
      score-weighted average of the kept candidates (weights = scores, all > threshold >= 0); with
      none kept, the valid candidate of highest score.
  "greedy": the valid candidate of highest score (kept = that one).
  "softmax" (V-GPS style): a candidate drawn with probability softmax(score / temperature) over the
      valid ones (needs `key`; kept = the drawn one).
  "mean" (the ensemble baselines): the uniform mean of every valid candidate, scores unused except
      for validity (kept = the valid ones). With the active candidates limited to the N policy
      draws (`tapjax.Knobs.active`) it is the policy ensemble; over all K, the posterior ensemble.
Listed `gripper_dims` are binarised to -1/+1 (sign, 0 -> +1) after averaging.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp

from tapjax import _checks
from tapjax.config import RULES, SamplerConfig


class Selection(NamedTuple):
    action: jax.Array  # (..., H, A)
    kept: jax.Array  # (..., K) bool
    valid: jax.Array  # (...) bool: at least one candidate was valid


def binarize(actions: jax.Array, gripper_dims: Sequence[int]) -> jax.Array:
    """Sets the listed last-axis dims to +1 where >= 0 and -1 elsewhere. actions: (..., A)."""
    if not gripper_dims:
        return actions
    dims = jnp.asarray(gripper_dims)
    g = actions[..., dims]
    return actions.at[..., dims].set(jnp.where(g >= 0, 1.0, -1.0).astype(actions.dtype))


def _select_one(candidates, scores, threshold, rule, temperature, key):
    valid = jnp.all(jnp.isfinite(candidates), axis=(-2, -1)) & jnp.isfinite(scores)  # (K,)
    any_valid = jnp.any(valid)
    masked = jnp.where(valid, scores, -jnp.inf)
    best = jnp.where(any_valid, jnp.argmax(masked), 0)
    safe = jnp.where(valid[:, None, None], candidates, 0.0)
    one_hot = (jnp.arange(scores.shape[0]) == best) & valid
    if rule == "threshold":
        # A non-finite (traced) threshold keeps nothing and flags the selection invalid.
        thr_ok = jnp.isfinite(threshold)
        any_valid = any_valid & thr_ok
        kept = valid & (scores > threshold) & thr_ok
        # Weights are the scores; a (traced) negative threshold could keep negative scores, so they are
        # clamped at 0 and the action stays a convex combination of the kept candidates.
        w = jnp.where(kept, jnp.maximum(scores, 0.0), 0.0)
        wsum = jnp.sum(w)
        uniform = kept / jnp.maximum(jnp.sum(kept), 1)
        w = jnp.where(wsum > 0, w / jnp.where(wsum > 0, wsum, 1.0), uniform)  # uniform if weights sum to 0
        avg = jnp.einsum("k,kha->ha", w, safe)
        action = jnp.where(jnp.any(kept), avg, candidates[best])
    elif rule == "greedy":
        kept, action = one_hot, candidates[best]
    elif rule == "mean":
        kept = valid
        action = jnp.einsum("k,kha->ha", valid / jnp.maximum(jnp.sum(valid), 1), safe)
        action = jnp.where(any_valid, action, candidates[0])
    elif rule == "softmax":
        logits = jnp.where(valid, jnp.where(valid, scores, 0.0) / temperature, -jnp.inf)
        drawn = jax.random.categorical(key, jnp.where(any_valid, logits, 0.0))
        choice = jnp.where(any_valid, drawn, 0)
        kept = (jnp.arange(scores.shape[0]) == choice) & valid
        action = candidates[choice]
    else:
        raise ValueError(f"rule: expected one of {RULES}, got {rule!r}")
    return action, kept, any_valid


def select(
    candidates: jax.Array,
    scores: jax.Array,
    threshold: float = SamplerConfig.threshold,
    *,
    gripper_dims: Sequence[int] = (),
    rule: str = "threshold",
    temperature: float = 0.05,
    key: jax.Array | None = None,
) -> Selection:
    """Selects one chunk from scored candidates; leading batch axes are vmapped.

    Args:
      candidates: (..., K, H, A).
      scores: (..., K).
      threshold: >= 0 and finite, a scalar or one per batch entry (shape (...)); candidates scoring
        strictly above it are kept ("threshold" rule). Traced thresholds are not checked: a negative
        one keeps negative scores, which then weigh 0 (the action stays a convex combination).
      gripper_dims: last-axis dims binarised after selection (e.g. (-1,) for a -1/+1 gripper).
      rule: "threshold", "greedy", "softmax" or "mean".
      temperature: softmax temperature, > 0.
      key: PRNG key, required by "softmax" (split over the batch axes).
    Returns:
      Selection(action (..., H, A), kept (..., K), valid (...)).
    """
    _checks.check_array("candidates", candidates, ndim=None)
    if candidates.ndim < 3:
        raise ValueError(f"candidates: expected shape (..., K, H, A), got {tuple(candidates.shape)}")
    _checks.check_array("scores", scores, shape=tuple(candidates.shape[:-2]))
    if candidates.shape[-3] < 1:
        raise ValueError(f"candidates: expected K >= 1 candidates, got shape {tuple(candidates.shape)}")
    _checks.check_threshold("threshold", threshold, shape=tuple(candidates.shape[:-3]))
    if key is not None:
        _checks.check_key("key", key)
    dims = _checks.check_dims("gripper_dims", gripper_dims, candidates.shape[-1])
    if rule not in RULES:
        raise ValueError(f"rule: expected one of {RULES}, got {rule!r}")
    if rule == "softmax":
        if key is None:
            raise ValueError("key: the 'softmax' rule draws a candidate and needs a PRNG key")
        if not temperature > 0:
            raise ValueError(f"temperature: expected > 0, got {temperature!r}")
    lead = candidates.shape[:-3]
    n = 1
    for s in lead:
        n *= s
    flat_c = candidates.reshape((n,) + candidates.shape[-3:])
    flat_s = scores.reshape((n,) + scores.shape[-1:])
    keys = jax.random.split(key, n) if key is not None else jnp.zeros((n,), jnp.uint32)
    thr = jnp.broadcast_to(jnp.asarray(threshold, scores.dtype), lead).reshape(n)
    fn = lambda c, s, t, k: _select_one(c, s, t, rule, temperature, k)  # noqa: E731
    action, kept, valid = jax.vmap(fn)(flat_c, flat_s, thr, keys)
    action = jnp.where(valid[:, None, None], binarize(action, dims), action)  # all-invalid: untouched
    return Selection(
        action.reshape(lead + action.shape[1:]), kept.reshape(lead + kept.shape[1:]), valid.reshape(lead)
    )
