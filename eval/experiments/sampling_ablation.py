"""The sampling ablation: Gaussian, posterior and policy samplers at the same K, and each one's latency."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from eval import stats
from eval.experiments.runner import Runner, arm_completions
from eval.experiments.tuning import Tuning, base_completed
from tapjax import rollout, timing


def run(runner: Runner, tuning: Tuning) -> dict:
    c = runner.cfg
    p = c.policies[0]
    n = c.ablation_chains
    k = c.num_policy + c.num_samples
    thr = tuning.threshold(p)
    idx = np.arange(n)
    arm_knobs = rollout.cat_knobs([rollout.knobs_for(n, thr, k, sampler=0), rollout.knobs_for(n, thr, k, sampler=1)])
    g, post = arm_completions(runner.tap(p, np.tile(idx, 2), arm_knobs, c.seed, strategy=("gaussian", "posterior")), [n,
                                                                                                                      n])
    pol = runner.tap(p, idx, rollout.knobs_for(n, thr, k), c.seed, strategy="policy").completed
    none = base_completed(runner, tuning, p, n)
    lat = decision_latency(runner, p)
    arms = {"none": none, "gaussian": g, "posterior": post, "policy": pol}
    return {"policy": p, "threshold": thr, "candidates": k,
            "arms": {a: dict(stats.chain_stats(v), latency_ms=lat[a]) for a, v in arms.items()},
            "gains": {a: stats.paired_gain(none, v) for a, v in arms.items() if a != "none"},
            # the paper's ordering, policy >= posterior >= Gaussian, paired on the same chains
            "pairs": {"posterior_vs_gaussian": stats.paired_gain(g, post),
                      "policy_vs_posterior": stats.paired_gain(post, pol)}}


def decision_latency(runner: Runner, p: str, b: int = 1) -> dict[str, float]:
    """Per-decision latency (one environment) of each sampling strategy, each compiled alone as the
    rollouts compile their decisions (`rollout.decision_jit`)."""
    m = runner.models.policies[p]
    env = runner.chain_env
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), b), jnp.zeros((b,), jnp.int32))
    obs, ins = s.obs["state"], s.obs["instruction"]
    out = {}
    base = rollout.decision_jit(lambda pm, o, t, key: rollout.policy_decider(m.config)(pm, o, t, key)[0])
    out["none"] = timing.time_fn(base, m, obs, ins, jax.random.key(1))["median_ms"]
    for strategy in ("gaussian", "posterior", "policy"):
        dec = rollout.tap_decider(runner.sampler(strategy=strategy), m.config)
        arm_knobs = jax.tree.map(jnp.asarray, rollout.knobs_for(b, 0.0, dec.num_candidates))
        fn = rollout.decision_jit(lambda params, o, t, key, arm_knobs, dec=dec: dec(params, o, t, key, arm_knobs)[0])
        out[strategy] = timing.time_fn(fn, (m, runner.models.tap), obs, ins, jax.random.key(1), arm_knobs)["median_ms"]
    return out
