"""Single tasks: every policy x seen / held-out paraphrases x {base, + TapSampling}, success per task."""

from __future__ import annotations

import numpy as np

from eval import stats
from eval.experiments.config import SPLITS
from eval.experiments.runner import Runner, base_knobs
from eval.experiments.tuning import Tuning
from tapjax import rollout


def run(runner: Runner, tuning: Tuning) -> dict:
    """Every policy x seen / held-out paraphrases x {base, + TapSampling}: success on each of the
    suite's tasks alone, `task_episodes` episodes per task, all in one batch (the headline
    protocol). Base and TapSampling start from the same states (paired); the threshold is the one
    the main table tuned when it ran first, else the paper's (`Tuning`)."""
    c = runner.cfg
    k = c.num_policy + c.num_samples
    tasks = runner.task_env.tasks
    n = c.task_episodes
    ids = np.repeat(np.arange(len(tasks)), n)
    reset = np.arange(len(ids))
    thr = {p: tuning.primary_threshold(p) for p in c.policies}
    cells = [(p, s, arm) for p in c.policies for s in SPLITS for arm in ("base", "tap")]
    arm_knobs = rollout.cat_knobs([base_knobs(len(ids), k) if arm == "base" else rollout.knobs_for(len(ids), thr[p], k)
                      for p, _, arm in cells])
    which = np.concatenate([np.full(len(ids), c.policies.index(p)) for p, _, _ in cells])
    sp = np.concatenate([np.full(len(ids), SPLITS.index(s)) for _, s, _ in cells])
    rec = runner.tap_all(np.tile(ids, len(cells)), arm_knobs, which, c.seed + 200, splits=sp, env="task",
                     reset_ids=np.tile(reset, len(cells)))
    ok = dict(zip(cells, np.split(rec.success.astype(float), len(cells))))
    rows = {}
    for p in c.policies:
        for s in SPLITS:
            inst = "seen" if s == "train" else "held-out"
            row = {"policy": p, "instructions": inst, "threshold": thr[p], "episodes_per_task": n}
            for arm in ("base", "tap"):
                per = ok[(p, s, arm)].reshape(len(tasks), n)
                row[arm] = {"mean": float(per.mean()), "per_task": {t: float(per[i].mean()) for i,
                                                                    t in enumerate(tasks)}}
            row["gain"] = stats.paired_gain(ok[(p, s, "base")], ok[(p, s, "tap")])
            rows[f"{p}/{inst}"] = row
    for p in c.policies:
        rows[f"{p}/held-out"]["held_out_over_seen"] = {
            arm: rows[f"{p}/held-out"][arm]["mean"] / max(rows[f"{p}/seen"][arm]["mean"], 1e-9) for arm in ("base",
                                                                                                            "tap")}
    return {"rows": rows, "tasks": list(tasks), "protocol": c.protocol, "num_policy": c.num_policy,
            "num_samples": c.num_samples, "timings_s": dict(runner.timings)}
