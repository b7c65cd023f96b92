"""The number of candidates (App. G): average length against n = N policy draws + (n - N) posterior samples."""

from __future__ import annotations

import numpy as np

from eval import stats
from eval.experiments.config import THRESHOLD
from eval.experiments.runner import Runner, arm_completions
from eval.experiments.tuning import Tuning, base_completed
from tapjax import rollout


def run(runner: Runner, tuning: Tuning) -> dict:
    """App. G: average length against the number of candidates n = N policy draws + (n - N)
    posterior samples, per verifier, at its tuned threshold; gains paired against n = N (M = 0,
    TapSampling on the policy's own draws) where that n is in the sweep."""
    c = runner.cfg
    p = c.policies[0]
    n = c.ablation_chains
    idx = np.arange(n)
    k_main = c.num_policy + c.num_samples
    groups = [[s for s in c.sample_counts if s <= k_main], [s for s in c.sample_counts if s > k_main]]
    out = {"policy": p, "num_policy": c.num_policy, "by_verifier": {}}
    for v in c.verifiers:
        thr = tuning.threshold(p, v)
        got = {}
        for g in groups:
            if not g:
                continue
            kmax = k_main if max(g) <= k_main else max(g)
            arm_knobs = rollout.cat_knobs([rollout.knobs_for(n, thr, s, rule=THRESHOLD) for s in g])
            rec = runner.tap(p, np.tile(idx, len(g)), arm_knobs, c.seed, num_samples=kmax - c.num_policy, labels=v)
            got.update(zip(g, arm_completions(rec, [n] * len(g))))
        cell = {"threshold": thr, "n": [int(x) for x in got], "avg_len": [], "avg_len_ci": [], "gain_vs_m0": []}
        for x, comp in got.items():
            st = stats.chain_stats(comp)
            cell["avg_len"].append(st["avg_len"])
            cell["avg_len_ci"].append(st["avg_len_ci"])
            cell["gain_vs_m0"].append(stats.paired_gain(got[c.num_policy], comp) if c.num_policy in got else None)
        out["by_verifier"][v] = cell
    first = out["by_verifier"][c.verifiers[0]]
    out.update(threshold=first["threshold"], n=first["n"], avg_len=first["avg_len"], avg_len_ci=first["avg_len_ci"])
    out["base_avg_len"] = float(base_completed(runner, tuning, p, n).mean())
    return out
