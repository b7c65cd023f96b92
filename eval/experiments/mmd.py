"""MMD of each sampler's draws to fresh policy samples, on held-out demonstration states."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from eval.experiments.demonstrations import held_arrays
from eval.experiments.runner import Runner
from eval.experiments.tuning import Tuning
from tapjax import metrics, policies, rollout
from tapjax.config import SamplerConfig
from tapjax.inference import make_sample_and_select
from tapjax.sampling import sample_policy


def run(runner: Runner, tuning: Tuning) -> dict:
    """MMD of each sampler's draws (built on N policy chunks, through `sample_and_select`) to fresh
    policy samples, on held-out demonstration states."""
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
    sample_and_select = make_sample_and_select(SamplerConfig(num_policy=c.num_policy, num_samples=n,
                                                             strategy=("gaussian", "posterior"),
                                               gripper_dims=()), fn)

    @jax.jit
    def per_state(pm, tap, o, tk, key):
        k1, k2 = jax.random.split(key)
        ref = sample_policy(fn, pm, o[None], tk[None], k1, n)[0]  # (n, H, A): the reference policy samples
        first = ref[None, :c.num_policy]  # both samplers are built on the first N policy chunks
        draw = lambda which: sample_and_select(tap, o[None], tk[None], k2, first, pm, jax.tree.map(  # noqa: E731
            jnp.asarray, rollout.knobs_for(1, 0.0, c.num_policy + n, sampler=which))).candidates[0, c.num_policy:]
        # Normalised chunks: each dim standardised by the training actions' statistics, and the
        # squared distance averaged over the H x A entries (so gamma reads per entry).
        norm = lambda x: ((x - mean) / std).reshape(n, -1) / jnp.sqrt(x.shape[1] * x.shape[2])  # noqa: E731
        r, gg, pp = norm(ref), norm(draw(0)), norm(draw(1))
        ref2 = norm(sample_policy(fn, pm, o[None], tk[None], jax.random.fold_in(k1, 7), n)[0])
        return (jnp.stack([metrics.mmd(gg, r, gm) for gm in gammas]),
                jnp.stack([metrics.mmd(pp, r, gm) for gm in gammas]),
                jnp.stack([metrics.mmd(ref2, r, gm) for gm in gammas]))

    keys = jax.random.split(jax.random.key(c.seed + 5), c.mmd_states)
    g, post, floor = (np.asarray(x) for x in jax.lax.map(lambda a: per_state(m, runner.models.tap, *a), (obs, ins,
                                                                                                         keys)))
    return {"gamma": gammas, "gaussian": g.mean(0).tolist(), "posterior": post.mean(0).tolist(),
            "policy_vs_policy": floor.mean(0).tolist(), "states": int(c.mmd_states), "samples": int(n),
            "policy": p, "states_from": "held-out demonstration frames"}
