"""OOD verification: the verifier's scores of forward, backward, half-speed, random and corrupted chunks."""

from __future__ import annotations

import jax
import numpy as np

from eval.experiments.demonstrations import ood_chunks
from eval.experiments.runner import Runner
from eval.experiments.tuning import Tuning
from tapjax import progress
from tapjax.config import SamplerConfig

BINS = [-0.20, -0.16, -0.12, -0.08, -0.04, 0.0, 0.04, 0.08, 0.12, 0.16, 0.20]


def run(runner: Runner, tuning: Tuning) -> dict:
    """App. D: each verifier's scores of forward, half-speed, backward, random and corrupted chunks
    of the held-out demonstrations (one batch of states x chunk types per verifier), their
    histogram in the paper's bins and the share of bad chunks the paper's threshold filters. The
    top-level keys are the first verifier's; `by_verifier` holds every one."""
    c = runner.cfg
    vc = runner.models.tap.verifier.config
    obs, ins, s, ood = ood_chunks(c, vc)
    score = jax.jit(lambda m, o, t, a: m.module()(o, t, a[:, None], "shared")[:, 0])
    thr = SamplerConfig.threshold  # the paper's
    edges = np.array([-np.inf] + BINS + [np.inf])
    bad = ("backward", "random", "corrupted")
    by = {}
    for v in c.verifiers:
        ver = runner.models.with_verifier(v).verifier
        cell = {"mean": {}, "histogram": {}, "above_threshold": {}}
        for name in progress.OODChunks._fields:
            x = np.asarray(score(ver, obs, ins, getattr(ood, name)))
            cell["mean"][name] = float(x.mean())
            h, _ = np.histogram(x, edges)
            cell["histogram"][name] = (h / len(x)).tolist()
            cell["above_threshold"][name] = float((x > thr).mean())
        cell["filtered_at_threshold"] = float(np.mean([1 - cell["above_threshold"][b] for b in bad]))
        by[v] = cell
    out = dict(by[c.verifiers[0]], samples=int(obs.shape[0]), threshold=thr, by_verifier=by)
    out["bins"] = ["< -0.20"] + [f"[{a:.2f}, {b:.2f})" for a, b in zip(BINS[:-1], BINS[1:])] + [">= 0.20"]
    out["label_scale"] = {"mean_forward_target": float(np.asarray(s.positive_target).mean())}
    return out
