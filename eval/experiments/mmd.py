"""MMD of each sampler's draws to fresh policy samples, on held-out demonstration states."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from eval.experiments.demonstrations import held_arrays
from eval.experiments.runner import Runner
from eval.experiments.tuning import Tuning
from tapjax import metrics, policies
from tapjax.config import SamplerConfig
from tapjax.inference import sample_more
from tapjax.sampling import sample_policy


def run(runner: Runner, tuning: Tuning) -> dict:
    """MMD of each sampler's M draws (built on the first N of the state's policy chunks, by the
    samplers `sample_and_select` uses: `tapjax.inference.sample_more`) to fresh policy samples, on
    held-out demonstration states; the posterior at each spread of cfg.mmd_posterior_scales."""
    c = runner.cfg
    p = c.policies[0]
    m = runner.models.policies[p]
    vc = runner.models.tap.verifier.config
    val, arr = held_arrays(c, vc)
    arr = jax.tree.map(np.asarray, arr)
    rng = np.random.default_rng(c.seed)
    e = rng.integers(0, len(val), c.mmd_states)
    t = (rng.random(c.mmd_states) * (arr["length"][e] - 1)).astype(int)
    obs, ins = jnp.asarray(arr["obs"][e, t]), jnp.asarray(arr["instruction"][e])
    stats_ = runner.models.meta[f"policy-{p}"].get("extra", {}).get("action_stats")
    mean = jnp.asarray(stats_["mean"]) if stats_ else 0.0
    std = jnp.maximum(jnp.asarray(stats_["std"]), 1e-3) if stats_ else 1.0
    n = c.mmd_samples
    gammas = [2.0, 4.0, 6.0, 8.0, 10.0]
    fn = policies.policy_fn(m.config)
    sampler = SamplerConfig(num_policy=c.num_policy, num_samples=n, gripper_dims=())
    scales = tuple(dict.fromkeys((1.0,) + tuple(float(x) for x in c.mmd_posterior_scales)))  # the paper's first

    @jax.jit
    def per_state(pm, tap, o, tk, key):
        k1, k2 = jax.random.split(key)
        ref = sample_policy(fn, pm, o[None], tk[None], k1, n)[0]  # (n, H, A): the reference policy samples
        first = ref[None, :c.num_policy]  # every sampler is built on the first N policy chunks
        # Normalised chunks: each dim standardised by the training actions' statistics, and the
        # squared distance averaged over the H x A entries (so gamma reads per entry).
        norm = lambda x: ((x - mean) / std).reshape(n, -1) / jnp.sqrt(x.shape[1] * x.shape[2])  # noqa: E731
        r = norm(ref)
        mmds = lambda x: jnp.stack([metrics.mmd(norm(x), r, gm) for gm in gammas])  # noqa: E731
        g = mmds(sample_more(sampler, "gaussian", tap, first, k2)[0])
        post = jnp.stack([mmds(sample_more(dataclasses.replace(sampler, posterior_scale=sc), "posterior", tap, first,
                                           k2)[0]) for sc in scales])
        floor = mmds(sample_policy(fn, pm, o[None], tk[None], jax.random.fold_in(k1, 7), n)[0])
        return g, post, floor

    keys = jax.random.split(jax.random.key(c.seed + 5), c.mmd_states)
    g, post, floor = (np.asarray(x) for x in jax.lax.map(lambda a: per_state(m, runner.models.tap, *a),
                                                         (obs, ins, keys)))
    by_scale = {f"{sc:g}": post[:, i].mean(0).tolist() for i, sc in enumerate(scales)}
    return {"gamma": gammas, "gaussian": g.mean(0).tolist(), "posterior": by_scale["1"],
            "posterior_by_scale": by_scale, "policy_vs_policy": floor.mean(0).tolist(),
            "states": int(c.mmd_states), "samples": int(n), "policy": p, "states_from": "held-out demonstration frames"}
