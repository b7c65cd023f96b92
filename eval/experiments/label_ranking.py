"""Label ranking: each verifier against measured (simulated) progress labels, open loop."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from eval.experiments.runner import Runner
from eval.experiments.tuning import Tuning


def run(runner: Runner, tuning: Tuning) -> dict:
    """Open loop, against measured labels: on the held-out states of a sim-label file (the policy's
    candidates at states it visits, each labelled by its simulated effect on the expert's remaining
    steps), how each verifier ranks one state's candidates and what its choices are worth; and what
    the candidates of each source (policy draws, posterior samples, the expert's chunk) are worth."""
    c = runner.cfg
    if c.sim_labels is None:
        raise ValueError("label_ranking: needs --sim-labels (a file of `python -m train.sim_labels`)")
    from tapjax.training import sim_labels as sim_lib
    from tapjax.training.verifier import within_state_rank

    vc = runner.models.tap.verifier.config
    d = sim_lib.load(c.sim_labels, obs_dim=vc.obs_dim, action_dim=vc.action_dim, encoder=vc.backbone.encoder)
    s_all = d["labels"].shape[0]
    order = np.random.default_rng(c.sim_split_seed).permutation(s_all)
    n_val = max(1, int(round(c.sim_val_fraction * s_all))) if c.sim_val_fraction > 0 else s_all
    held = np.sort(order[:n_val])
    lab = d["labels"][held]
    sources = d["header"]["sources"]
    src = np.asarray(sources)
    pool = src != "expert"  # TapSampling's own pool: policy draws and posterior samples
    out = {"states": int(len(held)), "of_states": int(s_all), "candidates": int(lab.shape[1]), "sources": sources,
           "file": str(c.sim_labels), "by_source": {}, "by_verifier": {}}
    for name in dict.fromkeys(sources):
        x = lab[:, src == name]
        out["by_source"][name] = {"mean": float(x.mean()), "median": float(np.median(x)),
                                  "below_zero": float((x < 0).mean()), "below_minus_half": float((x < -0.5).mean())}
    lp = lab[:, pool]
    rows = np.arange(len(held))
    out["pool"] = {"mean_candidate": float(lp.mean()), "oracle_best": float(lp.max(1).mean()),
                   "oracle_worst": float(lp.min(1).mean()), "first_policy_draw": float(lp[:, 0].mean())}
    score = jax.jit(lambda m, o, t, a: m.module()(o, t, a))
    for v in c.verifiers:
        ver = runner.models.with_verifier(v).verifier
        sc = np.concatenate([np.asarray(score(ver, jnp.asarray(d["obs"][i]), jnp.asarray(d["instruction"][i]),
                                              jnp.asarray(d["candidates"][i])))
                             for i in np.array_split(held, max(1, len(held) // 256))])[:, pool]
        thr = tuning.threshold(c.policies[0], v)
        kept = sc > thr
        out["by_verifier"][v] = {
            "within_state_spearman": within_state_rank(sc, lp), "top_scored": float(lp[rows, sc.argmax(1)].mean()),
            "lowest_scored": float(lp[rows, sc.argmin(1)].mean()), "threshold": thr,
            "kept_fraction": float(kept.mean()),
            "mean_label_kept": float(lp[kept].mean()) if kept.any() else None,
            "mean_label_dropped": float(lp[~kept].mean()) if (~kept).any() else None,
            "mean_score_by_source": {name: float(sc[:, src[pool] == name].mean()) for name in dict.fromkeys(src[pool])}}
    return out
