"""Verifier training data from expert trajectories, and the OOD chunk variants used to probe it.

Progress along a trajectory of T actions is p_i = i / T. From a start index i:
  positive: the next k actions a[i : i + k], resampled to `horizon` steps, label +k/T;
  negative: the previous k actions a[i - k : i] reversed (a[i-1], ..., a[i-k]), resampled, label -k/T.
For "delta" actions the reversed chunk also negates the motion dims (undoing the motion); the
gripper dims are reversed in order but never negated. For "absolute" actions only the order flips.

Resampling k steps to `horizon`: "delta" chunks are integrated to positions, interpolated linearly
at `horizon` + 1 evenly spaced times and differenced again (the total motion is kept; rotation
deltas are treated the same way, the small-angle form of the authors' slerp); "absolute" chunks are
interpolated linearly; gripper dims take the nearest step. With k == horizon nothing is resampled.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp

from tapjax import _checks


class ProgressSamples(NamedTuple):
    start: jax.Array  # (S,) int32, the start index i
    positive: jax.Array  # (S, horizon, A)
    negative: jax.Array  # (S, horizon, A)
    positive_target: jax.Array  # (S,) +k / T
    negative_target: jax.Array  # (S,) -k / T


class OODChunks(NamedTuple):
    """Chunk types of the paper's App. F, each (S, horizon, A)."""

    forward: jax.Array
    backward: jax.Array
    half_speed: jax.Array
    random: jax.Array
    corrupted: jax.Array


def _motion_mask(action_dim: int, gripper_dims: tuple[int, ...]) -> jax.Array:
    return jnp.ones((action_dim,), bool).at[jnp.asarray(gripper_dims, jnp.int32)].set(False) if gripper_dims \
        else jnp.ones((action_dim,), bool)


def _resample(window: jax.Array, k: jax.Array, horizon: int, action_type: str, motion: jax.Array) -> jax.Array:
    """window: (W, A) whose first k rows are the chunk; k: () int -> (horizon, A)."""
    w = window.shape[0]
    kf = k.astype(jnp.float32)
    # Gripper: nearest step at the centre of each output step.
    near = jnp.clip(jnp.floor((jnp.arange(horizon) + 0.5) * kf / horizon).astype(jnp.int32), 0, k - 1)
    gripper = window[near]
    if action_type == "delta":
        pos = jnp.concatenate([jnp.zeros_like(window[:1]), jnp.cumsum(window, axis=0)])  # (W + 1, A)
        u = jnp.arange(horizon + 1) * kf / horizon
        f = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, w - 1)
        at_u = pos[f] + (u - f)[:, None] * window[f]
        motion_out = at_u[1:] - at_u[:-1]
    else:
        s = jnp.arange(horizon) * (kf - 1) / max(horizon - 1, 1)
        f = jnp.clip(jnp.floor(s).astype(jnp.int32), 0, w - 1)
        nxt = jnp.clip(f + 1, 0, k - 1)
        motion_out = window[f] + (s - f)[:, None] * (window[nxt] - window[f])
    out = jnp.where(motion[None, :], motion_out, gripper)
    return jnp.where(k == horizon, window[:horizon], out)


def _check_common(actions, horizon, action_type, gripper_dims):
    _checks.check_array("actions", actions, ndim=2, finite=True)
    _checks.check_int("horizon", horizon, minimum=1)
    if action_type not in ("delta", "absolute"):
        raise ValueError(f"action_type: expected 'delta' or 'absolute', got {action_type!r}")
    return _checks.check_dims("gripper_dims", gripper_dims, actions.shape[1])


def progress_samples(
    actions: jax.Array,
    key: jax.Array,
    *,
    num_pairs: int | None = None,
    horizon: int = 10,
    k_range: tuple[int, int] = (3, 12),
    action_type: str = "delta",
    gripper_dims: Sequence[int] = (-1,),
    length: int | jax.Array | None = None,
) -> ProgressSamples:
    """Positive and negative verifier samples from one trajectory.

    Args:
      actions: (T, A) the expert's actions (rows past `length` are padding).
      key: PRNG key for k and the start indices.
      num_pairs: S, the (positive, negative) pairs drawn; default T.
      horizon: the chunk length the verifier reads.
      k_range: (k_min, k_max), k drawn uniformly in [k_min, min(k_max, length // 2)].
      action_type: "delta" or "absolute".
      gripper_dims: dims never negated and resampled by nearest step.
      length: the trajectory's true length (<= T), for padded batches under vmap; default T. A
        traced length is clamped into [2 * k_min, T].
    Returns:
      ProgressSamples(start (S,), positive (S, horizon, A), negative (S, horizon, A),
      positive_target (S,), negative_target (S,)); start i lies in [k, length - k].
    """
    dims = _check_common(actions, horizon, action_type, gripper_dims)
    _checks.check_key("key", key)
    t, a = actions.shape
    if (not isinstance(k_range, (tuple, list)) or len(k_range) != 2
            or any(isinstance(v, bool) or not isinstance(v, int) for v in k_range)
            or not 1 <= k_range[0] <= k_range[1]):
        raise ValueError(f"k_range: expected (k_min, k_max) ints with 1 <= k_min <= k_max, got {k_range!r}")
    k_lo, k_hi = k_range
    if length is None:
        length = t
        if t < 2 * k_lo:
            raise ValueError(
                f"actions: the trajectory has {t} steps; a positive and a negative chunk of k_min={k_lo} "
                f"need at least {2 * k_lo}"
            )
    elif _checks.is_concrete(length) and not 2 * k_lo <= int(length) <= t:
        raise ValueError(f"length: expected an int in [{2 * k_lo}, {t}] (2 * k_min .. T), got {int(length)}")
    s = t if num_pairs is None else num_pairs
    _checks.check_int("num_pairs", s, minimum=1)

    # A traced length outside [2 k_min, T] is clamped into it (start indices stay inside the episode).
    length = jnp.clip(jnp.asarray(length, jnp.int32), 2 * k_lo, t)
    k_key, i_key = jax.random.split(key)
    k_max = jnp.minimum(k_hi, length // 2)
    k = jax.random.randint(k_key, (s,), k_lo, k_max + 1)
    start = jax.random.randint(i_key, (s,), k, length - k + 1)

    w = max(k_hi, horizon)
    j = jnp.arange(w)
    pos_win = actions[jnp.clip(start[:, None] + j, 0, t - 1)]  # (S, W, A): a[i + j]
    neg_win = actions[jnp.clip(start[:, None] - 1 - j, 0, t - 1)]  # (S, W, A): a[i - 1 - j]
    motion = _motion_mask(a, dims)
    if action_type == "delta":
        neg_win = jnp.where(motion, -neg_win, neg_win)
    resample = jax.vmap(lambda win, kk: _resample(win, kk, horizon, action_type, motion))
    target = k.astype(jnp.float32) / length.astype(jnp.float32)
    return ProgressSamples(start.astype(jnp.int32), resample(pos_win, k), resample(neg_win, k), target, -target)


def ood_variants(
    samples: ProgressSamples,
    key: jax.Array,
    pool: jax.Array,
    *,
    action_type: str = "delta",
    gripper_dims: Sequence[int] = (-1,),
) -> OODChunks:
    """The five chunk types of the OOD study, built on `progress_samples` output.

    forward = the positive chunks; backward = the negative chunks; half_speed = the positive chunks
    covering half the motion in the same time ("delta": motion deltas halved; "absolute": the first
    half of the chunk stretched over the horizon), gripper unchanged; random = `horizon`-step windows
    of `pool` at random starts (pass actions from other episodes for "from elsewhere"); corrupted =
    the positive chunks with the gripper sign flipped.

    Args:
      samples: from `progress_samples`.
      key: PRNG key for the random windows.
      pool: (P, A) actions to cut random chunks from, P >= horizon.
    """
    s, horizon, a = samples.positive.shape
    dims = _check_common(pool, horizon, action_type, gripper_dims)
    if pool.shape[1] != a:
        raise ValueError(f"pool: expected {a} action dims like the samples, got shape {tuple(pool.shape)}")
    if pool.shape[0] < horizon:
        raise ValueError(f"pool: expected at least horizon={horizon} actions, got {pool.shape[0]}")
    motion = _motion_mask(a, dims)
    fwd = samples.positive
    if action_type == "delta":
        half = jnp.where(motion, 0.5 * fwd, fwd)
    else:
        # Linear interpolation at s_j = j (H - 1) / (2 (H - 1)) = j / 2: the first half of the chunk.
        pos = jnp.arange(horizon) * 0.5
        lo = jnp.floor(pos).astype(jnp.int32)
        hi = jnp.clip(lo + 1, 0, horizon - 1)
        interp = fwd[:, lo] + (pos - lo)[None, :, None] * (fwd[:, hi] - fwd[:, lo])
        half = jnp.where(motion, interp, fwd)
    starts = jax.random.randint(key, (s,), 0, pool.shape[0] - horizon + 1)
    rand = pool[starts[:, None] + jnp.arange(horizon)]
    corrupted = jnp.where(motion, fwd, -fwd)
    return OODChunks(fwd, samples.negative, half, rand, corrupted)
