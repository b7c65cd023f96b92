"""The latent size: an Action-VAE trained per latent size, and TapSampling with each."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np

import configs
from eval import stats
from eval.experiments.runner import Runner
from eval.experiments.tuning import Tuning
from tapjax import checkpoint, rollout


def run(runner: Runner, tuning: Tuning) -> dict:
    from tapjax.training import vae as vae_train

    c = runner.cfg
    p = c.policies[0]
    n = c.ablation_chains
    thr = tuning.threshold(p)
    k = c.num_policy + c.num_samples
    root = c.models / "vae-latent"
    out = {"policy": p, "latent": [], "val_recon": [], "avg_len": [], "avg_len_ci": []}
    base_cfg = configs.training("vae", c.preset)
    for d in c.latents:
        sub = root / f"latent_{d}"
        if (sub / "summary.json").exists():
            summary = json.loads((sub / "summary.json").read_text())
        else:
            tc = dataclasses.replace(base_cfg, data=c.data, out=sub, model=dataclasses.replace(base_cfg.model,
                                                                                               latent_dim=d),
                                     optim=dataclasses.replace(base_cfg.optim, steps=c.latent_steps,
                                                               steps_per_call=math.gcd(base_cfg.optim.steps_per_call,
                                                                                       c.latent_steps),
                                                               warmup_steps=min(base_cfg.optim.warmup_steps,
                                                                                c.latent_steps // 10),
                                                               eval_every=c.latent_steps,
                                                               checkpoint_every=c.latent_steps))
            summary = vae_train.train(tc)
        vae, _ = checkpoint.load_model(sub / "checkpoints")
        comp = runner.tap(p, np.arange(n), rollout.knobs_for(n, thr, k), c.seed, vae=vae).completed
        st = stats.chain_stats(comp)
        out["latent"].append(int(d))
        out["val_recon"].append(float(summary.get("val_recon_mse", float("nan"))))
        out["avg_len"].append(st["avg_len"])
        out["avg_len_ci"].append(st["avg_len_ci"])
    out["vae_steps"] = c.latent_steps
    return out
