"""Step count: the top- vs the lowest-scored of K policy chunks, steps to complete each subtask."""

from __future__ import annotations

import numpy as np

from eval import stats
from eval.experiments.config import GREEDY
from eval.experiments.runner import Runner
from eval.experiments.tuning import Tuning
from tapjax import rollout
from tapjax.envs import chains


def run(runner: Runner, tuning: Tuning) -> dict:
    """Fig. 5: k policy chunks per decision, the highest- or the lowest-scored one executed (both
    arms in one batch), per verifier; steps per completed subtask and the chains' lengths. The
    top-level keys are the first verifier's; `by_verifier` holds every one."""
    c = runner.cfg
    p = c.policies[0]
    n = c.ablation_chains
    idx = np.arange(n)
    arm_knobs = rollout.cat_knobs([rollout.knobs_for(n, 0.0, c.step_count_k, sign=1.0, rule=GREEDY),
                                   rollout.knobs_for(n, 0.0, c.step_count_k, sign=-1.0, rule=GREEDY)])
    by = {}
    for v in c.verifiers:
        rec = runner.tap(p, np.tile(idx, 2), arm_knobs, c.seed, strategy="policy", labels=v)
        cell = {}
        for j, arm in enumerate(("high", "low")):
            sl = slice(j * n, (j + 1) * n)
            comp, steps = rec.completed[sl], rec.steps_at[sl]
            done = np.arange(chains.CHAIN_LENGTH)[None, :] < comp[:, None]
            cell[arm] = {"mean_steps": float(steps[done].mean()) if done.any() else float("nan"),
                         "success": float((comp >= 1).mean()), **stats.chain_stats(comp)}
        cell["high_vs_low"] = stats.paired_gain(rec.completed[n:], rec.completed[:n])
        by[v] = cell
    return dict(by[c.verifiers[0]], policy=p, k=c.step_count_k, candidates_compiled=c.num_policy + c.num_samples,
                by_verifier=by)
