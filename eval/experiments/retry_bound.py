"""The retry bound: trajectory-level pass@(n+1) with an oracle."""

from __future__ import annotations

import numpy as np

from eval import stats
from eval.experiments.runner import Runner, arm_completions, base_knobs
from eval.experiments.tuning import Tuning, base_completed
from tapjax.envs import chains


def run(runner: Runner, tuning: Tuning) -> dict:
    """Trajectory-level pass@(n+1) with an oracle: of n + 1 independent attempts at a chain (each
    from the chain's clean initial scene), the best one counts."""
    c = runner.cfg
    p = c.policies[0]
    n = c.ablation_chains
    idx = np.arange(n)
    k = c.num_policy + c.num_samples
    attempts = [base_completed(runner, tuning, p, n)]
    rec = runner.tap(p, np.tile(idx, c.retries), base_knobs(n * c.retries, k), c.seed + 1000,
                 reset_ids=np.tile(idx, c.retries) + 10_000 * np.repeat(np.arange(1, c.retries + 1), n))
    attempts += arm_completions(rec, [n] * c.retries)
    a = np.stack(attempts)  # (retries + 1, n)
    best = np.maximum.accumulate(a, axis=0)
    first_fail = a[0] < chains.CHAIN_LENGTH
    return {"policy": p, "retries": list(range(c.retries + 1)), "avg_len": best.mean(1).tolist(),
            "avg_len_ci": [list(stats.bootstrap_ci(b)) for b in best],
            "success_at": [[float((b >= i).mean()) for i in range(1, chains.CHAIN_LENGTH + 1)] for b in best],
            "chains_improved_by_one_retry": float((best[min(1, c.retries)] > a[0])[first_fail].mean())
            if first_fail.any() else 0.0}
