"""The thresholds: tuned on held-out chains (the main table runs it), and what the later
experiments read of them, a typed `Tuning`, with the one fallback rule where none was tuned
(`tapjax.config.threshold_or_default`: the paper's threshold)."""

from __future__ import annotations

import dataclasses
from typing import Mapping

import numpy as np

from eval.experiments.config import HELD_OUT_FIRST, THRESHOLD, VERIFIERS
from eval.experiments.runner import Runner, arm_completions, base_knobs
from tapjax import rollout
from tapjax.config import threshold_or_default


@dataclasses.dataclass(frozen=True)
class Tuning:
    """What the later experiments take from the main table: its tuned thresholds and its base arm.
    Empty where the main table did not run (every threshold then falls back to the paper's)."""

    # policy -> the threshold tuned with the demonstration verifier (or the first one compared)
    primary: Mapping[str, float] = dataclasses.field(default_factory=dict)
    # verifier -> policy -> its tuned threshold
    by_verifier: Mapping[str, Mapping[str, float]] = dataclasses.field(default_factory=dict)
    # policy -> the base arm's subtasks completed on evaluation chains 0 .. (seen instructions, headline protocol)
    base_completed: Mapping[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def threshold(self, policy: str, verifier: str = "demo") -> float:
        """The threshold tuned for `policy` and `verifier`, else the paper's."""
        return threshold_or_default(self.by_verifier.get(verifier, {}).get(policy))

    def primary_threshold(self, policy: str) -> float:
        """The threshold tuned for `policy` with the primary verifier, else the paper's."""
        return threshold_or_default(self.primary.get(policy))

    @classmethod
    def of_table(cls, tuning: dict, verifiers=VERIFIERS, base_completed=None) -> "Tuning":
        """From a main table's "tuning" (policy -> {"threshold", "by_verifier": {v: {"threshold"}}})."""
        return cls(primary={p: a["threshold"] for p, a in tuning.items()},
                   by_verifier={v: {p: a["by_verifier"][v]["threshold"] for p, a in tuning.items()
                                    if v in a.get("by_verifier", {})} for v in verifiers},
                   base_completed=dict(base_completed or {}))


def base_completed(runner: Runner, tuning: Tuning, p: str, n: int) -> np.ndarray:
    """The base arm of policy p on evaluation chains 0 .. n - 1: the main table's, else run now."""
    rec = tuning.base_completed.get(p)
    if rec is not None and len(rec) >= n:
        return rec[:n]
    c = runner.cfg
    return runner.tap(p, np.arange(n), base_knobs(n, c.num_policy + c.num_samples), c.seed).completed


def tune_thresholds(runner: Runner) -> dict:
    """Per policy and verifier, the threshold of cfg.thresholds with the best average length on the
    held-out chains (indices >= 1000, never evaluated; seen instructions, the headline protocol);
    each verifier's arms of every policy and threshold in one batch. tuning[p]["threshold"] is the
    demonstration verifier's (or the first compared one's); tuning[p]["by_verifier"][v] each one's."""
    c = runner.cfg
    k = c.num_policy + c.num_samples
    held = HELD_OUT_FIRST + np.arange(c.tune_chains)
    out = {p: {"held_out_chains": 0 if len(c.thresholds) == 1 else len(held), "split": "train",
               "protocol": c.protocol, "by_verifier": {}} for p in c.policies}
    for v in c.verifiers:
        if len(c.thresholds) == 1:  # nothing to choose: no tuning run
            for p in c.policies:
                out[p]["by_verifier"][v] = {"threshold": c.thresholds[0], "avg_len": {}}
            continue
        arms = [(p, t) for p in c.policies for t in c.thresholds]
        arm_knobs = rollout.cat_knobs([rollout.knobs_for(len(held), t, k, rule=THRESHOLD) for _, t in arms])
        which = np.concatenate([np.full(len(held), c.policies.index(p)) for p, _ in arms])
        rec = runner.tap_all(np.tile(held, len(arms)), arm_knobs, which, c.seed + 100,
                             splits=np.zeros(len(held) * len(arms), int), labels=v)
        lens = {arm: float(x.mean()) for arm, x in zip(arms, arm_completions(rec, [len(held)] * len(arms)))}
        for p in c.policies:
            best = max(c.thresholds, key=lambda t: (lens[(p, t)], -t))
            out[p]["by_verifier"][v] = {"threshold": best, "avg_len": {str(t): lens[(p, t)] for t in c.thresholds}}
    for p in c.policies:
        first = out[p]["by_verifier"]["demo" if "demo" in c.verifiers else c.verifiers[0]]
        out[p].update(threshold=first["threshold"], avg_len=first["avg_len"])
    return out

