"""The soak: many chains in batches, NaNs and device memory watched."""

from __future__ import annotations

import jax
import numpy as np

from eval.experiments.runner import Runner
from eval.experiments.tuning import Tuning
from tapjax import rollout
from tapjax.envs import chains


def run(runner: Runner, tuning: Tuning) -> dict:
    c = runner.cfg
    p = c.policies[0]
    k = c.num_policy + c.num_samples
    thr = tuning.threshold(p)
    per_batch = min(c.batch, c.soak_chains)
    out = {"policy": p, "chains": 0, "nonfinite_steps": 0, "nan_scores": 0, "batches": [], "threshold": thr}
    dev = jax.devices()[0]
    done = 0
    while done < c.soak_chains:
        n = min(per_batch, c.soak_chains - done)
        idx = (done + np.arange(n)) % chains.NUM_EVAL_CHAINS
        rec = runner.tap(p, idx, rollout.knobs_for(n, thr, k), c.seed + 1 + done // chains.NUM_EVAL_CHAINS,
                     reset_ids=idx + 10_000 * (done // chains.NUM_EVAL_CHAINS))
        mem = (dev.memory_stats() or {}) if hasattr(dev, "memory_stats") else {}
        out["batches"].append({"chains": int(n), "avg_len": float(rec.completed.mean()),
                               "nonfinite_steps": int(rec.nonfinite.sum()),
                               "bytes_in_use": int(mem.get("bytes_in_use", -1)),
                               "peak_bytes_in_use": int(mem.get("peak_bytes_in_use", -1))})
        out["nonfinite_steps"] += int(rec.nonfinite.sum())
        out["nan_scores"] += int(sum(np.isnan(v).sum() for v in rec.aux.values()))
        out["chains"] += int(n)
        done += n
    used = [b["bytes_in_use"] for b in out["batches"] if b["bytes_in_use"] >= 0]
    out["memory_flat"] = bool(used) and (max(used) - min(used)) <= 0.05 * max(used) if used else None
    out["avg_len"] = float(np.mean([b["avg_len"] for b in out["batches"]]))
    return out
