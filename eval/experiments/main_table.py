"""The attribution table: the base policy, its ensembles, the top-scored candidate and TapSampling
(on the N policy draws alone, at the paper's threshold, at the tuned one), paired on the same chains."""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np

from eval import stats
from eval.experiments.config import GREEDY, MEAN, SPLITS, THRESHOLD
from eval.experiments.runner import Runner, arm_completions
from eval.experiments.tuning import Tuning, tune_thresholds
from tapjax import rollout
from tapjax.config import SamplerConfig

PAPER = SamplerConfig.threshold  # the paper's threshold, an arm of its own


@dataclasses.dataclass(frozen=True)
class MainTable:
    """The main table's JSON and what the later experiments read of it."""

    table: dict
    tuning: Tuning


# The attribution table's arms: (name, what it is, rule, active candidates: "1", "N" or "K",
# threshold: None, "paper" or "tuned", whether it reads the verifier).
ARMS = (
    ("base", "the policy's first draw", MEAN, "1", None, False),
    ("policy_ensemble", "uniform mean of the N policy draws", MEAN, "N", None, False),
    ("posterior_ensemble", "uniform mean of all K candidates", MEAN, "K", None, False),
    ("top_scored", "the single top-scored of the K", GREEDY, "K", None, True),
    ("tap_m0", "TapSampling on the N policy draws alone (M = 0), tuned threshold", THRESHOLD, "N", "tuned", True),
    (f"tap_{PAPER}", f"TapSampling (N + M), the paper's threshold {PAPER}", THRESHOLD, "K", "paper", True),
    ("tap_tuned", "TapSampling (N + M), threshold tuned on held-out chains", THRESHOLD, "K", "tuned", True),
)


def arm_name(arm: str, verifier: str) -> str:
    return arm if not dict((a[0], a[5]) for a in ARMS)[arm] else f"{arm}[{verifier}]"


def run(runner: Runner, tuning: Tuning) -> MainTable:
    """The attribution table: every policy x seen / held-out instructions x the arms of `ARMS` (the
    verifier's arms once per compared verifier), `chains` chains per arm on the same chains with the
    same reset keys, each verifier's arms of one instruction split in one batch of one compiled
    rollout (they differ only in `tapjax.Knobs`). Gains are paired: every arm over base, every
    verifier arm over the policy ensemble, and TapSampling (N + M) over TapSampling on the N policy
    draws alone. With cfg.second_protocol, the same for seen instructions under that protocol. The
    table is written after every split (`Runner.partial`); cfg.tuning_from reuses a tuning and keeps
    that file's other rows. Returns the table and the `Tuning` the later experiments read."""
    c = runner.cfg
    n, big_n, k = c.chains, c.num_policy, c.num_policy + c.num_samples
    evalc = np.arange(n)
    prior = json.loads(pathlib.Path(c.tuning_from).read_text()) if c.tuning_from else None
    if prior is not None:
        missing = [(p, v) for p in c.policies for v in c.verifiers
                   if v not in prior.get("tuning", {}).get(p, {}).get("by_verifier", {})]
        if missing:
            raise ValueError(f"tuning_from: {c.tuning_from} has no tuning for (policy, verifier) {missing}")
        tuned = {p: prior["tuning"][p] for p in c.policies}
    else:
        tuned = tune_thresholds(runner)
    active = {"1": 1, "N": big_n, "K": k}
    rows = dict(prior.get("rows", {})) if prior is not None and prior.get("chains") == n else {}
    base = {}  # policy -> the base arm's chains (seen instructions, headline protocol)
    out = {"rows": rows, "tuning": tuned, "num_policy": c.num_policy, "num_samples": c.num_samples,
           "protocol": c.protocol, "second_protocol": c.second_protocol, "chains": n, "verifiers": list(c.verifiers),
           "arm_descriptions": {a[0]: a[1] for a in ARMS}, "timings_s": runner.timings}
    arm_list = list(dict.fromkeys(["base", "policy_ensemble", "posterior_ensemble",
                                   *(arm_name(a[0], v) for v in c.verifiers for a in ARMS if a[5])]))
    protocols = [c.protocol] + ([c.second_protocol] if c.second_protocol else [])
    for proto in protocols:
        for s in (c.main_splits if proto == c.protocol else ("train",)):
            got: dict = {}
            for vi, v in enumerate(c.verifiers):
                arms = [a for a in ARMS if a[5] or vi == 0]  # verifier-free arms once, in the first batch
                cells = [(p, a) for p in c.policies for a in arms]

                def thr(p, a):
                    return {None: 0.0, "paper": PAPER, "tuned": tuned[p]["by_verifier"][v]["threshold"]}[a[4]]

                arm_knobs = rollout.cat_knobs([rollout.knobs_for(n, thr(p, a), active[a[3]], rule=a[2]) for p,
                                               a in cells])
                which = np.concatenate([np.full(n, c.policies.index(p)) for p, _ in cells])
                rec = runner.tap_all(np.tile(evalc, len(cells)), arm_knobs, which, c.seed, protocol=proto,
                                     splits=np.full(n * len(cells), SPLITS.index(s)), labels=v)
                for (p, a), comp in zip(cells, arm_completions(rec, [n] * len(cells))):
                    got[(p, arm_name(a[0], v))] = comp
            inst = "seen" if s == "train" else "held-out"
            for p in c.policies:
                g = {a: got[(p, a)] for a in arm_list}
                rows[f"{p}/{proto}/{inst}"] = {
                    "policy": p, "protocol": proto, "instructions": inst,
                    "arms": {a: stats.chain_stats(x) for a, x in g.items()},
                    "threshold_tuned": {v: tuned[p]["by_verifier"][v]["threshold"] for v in c.verifiers},
                    "gain_vs_base": {a: stats.paired_gain(g["base"], x) for a, x in g.items() if a != "base"},
                    "gain_vs_policy_ensemble": {a: stats.paired_gain(g["policy_ensemble"], x)
                                                for a, x in g.items() if "[" in a},
                    "gain_vs_tap_m0": {v: stats.paired_gain(g[arm_name("tap_m0", v)], g[arm_name("tap_tuned", v)])
                                       for v in c.verifiers}}
                if proto == c.protocol and s == "train":
                    base[p] = g["base"]
            runner.partial("main_table", out)
    return MainTable(out, Tuning.of_table(tuned, c.verifiers, base))
