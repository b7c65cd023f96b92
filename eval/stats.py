"""Confidence intervals and the small statistics the experiments report."""

from __future__ import annotations

from typing import Callable

import numpy as np

from tapjax.envs.chains import CHAIN_LENGTH


def bootstrap_ci(values, stat: Callable = np.mean, num_resamples: int = 2000, level: float = 0.95,
                 seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of `stat` over the first axis of `values` (one row per episode).

    values: (n, ...) array, n >= 1. Returns (lo, hi) at `level` (two-sided).
    """
    v = np.asarray(values, np.float64)
    if v.ndim < 1 or len(v) < 1:
        raise ValueError(f"values: expected at least one value, got shape {v.shape}")
    if not 0 < level < 1:
        raise ValueError(f"level: expected a fraction in (0, 1), got {level!r}")
    if not np.all(np.isfinite(v)):
        raise ValueError("values: contains NaN or inf")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(v), size=(num_resamples, len(v)))
    stats = np.array([stat(v[i]) for i in idx]) if stat is not np.mean else v[idx].mean(axis=1)
    a = (1 - level) / 2
    return float(np.quantile(stats, a)), float(np.quantile(stats, 1 - a))


def chain_stats(completed, seed: int = 0) -> dict:
    """avg_len with its 95% CI, success at subtask 1..5 and the episode count of chain results (n,)."""
    c = np.asarray(completed)
    return {"avg_len": float(c.mean()), "avg_len_ci": list(bootstrap_ci(c, seed=seed)),
            "success_at": [float((c >= i).mean()) for i in range(1, CHAIN_LENGTH + 1)], "episodes": int(len(c))}


def rank_corr(x, y) -> float:
    """Spearman rank correlation (average ranks for ties); NaN when either side is constant."""
    def ranks(a):
        a = np.asarray(a, np.float64)
        order = np.argsort(a, kind="mergesort")
        r = np.empty(len(a))
        r[order] = np.arange(len(a))
        for v in np.unique(a):
            m = a == v
            r[m] = r[m].mean()
        return r
    rx, ry = ranks(x), ranks(y)
    if rx.std() == 0 or ry.std() == 0:
        return float("nan")
    return float(np.corrcoef(rx, ry)[0, 1])


def paired_gain(base, treated, seed: int = 0) -> dict:
    """The mean gain of `treated` over `base` on the same episodes (paired: row i of both is one
    chain with one reset key) with its paired-bootstrap 95% CI: episodes are resampled together."""
    b, t = np.asarray(base, np.float64), np.asarray(treated, np.float64)
    if b.shape != t.shape or b.ndim != 1:
        raise ValueError(f"paired_gain: expected two (n,) arrays of the same episodes, got {b.shape} and {t.shape}")
    d = t - b
    return {"gain": float(d.mean()), "gain_ci": list(bootstrap_ci(d, seed=seed)), "episodes": int(len(d)),
            "improved": float((d > 0).mean()), "worsened": float((d < 0).mean())}
