"""The verifier diagnosis: does each verifier rank TapSampling's candidates by their real outcome,
and what does a threshold keep (a probe of forced decisions, and along closed-loop chains)?"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from eval import stats
from eval.experiments.config import DIAGNOSIS_THRESHOLDS, THRESHOLD
from eval.experiments.runner import Runner
from eval.experiments.tuning import Tuning
from tapjax import policies, rollout
from tapjax.selection import select


def run(runner: Runner, tuning: Tuning) -> dict:
    """Does each verifier rank TapSampling's candidates by their real outcome, and what does a
    threshold keep?

    Probe: S single-task states (all tasks), reached by the base policy after `diagnosis_at`
    decisions; from each, K + V copies execute candidate r (r < K) or the chunk each of the V
    verifiers' threshold rule selects, once, then the base policy to the end of the episode
    (outcome: task success). The pool is drawn once; every verifier scores the same candidates.
    Along chains: `ablation_chains` evaluation chains (protocol `hi3`, seen instructions) per
    verifier and threshold of DIAGNOSIS_THRESHOLDS; the kept candidates of every decision taken
    while the chain ran (the rollout's `num_kept`, `live`)."""
    c = runner.cfg
    p = c.policies[0]
    m = runner.models.policies[p]
    k = c.num_policy + c.num_samples
    vs = list(c.verifiers)
    thr = {v: tuning.threshold(p, v) for v in vs}
    tasks = len(runner.task_env.tasks)
    s = max(1, c.diagnosis_states // tasks) * tasks if c.diagnosis_states >= tasks else c.diagnosis_states
    task_ids = np.arange(s) % tasks
    reps = k + len(vs)
    group = np.repeat(np.arange(s), reps)
    base = rollout.knobs_for(s * reps, thr[vs[0]], k, rule=THRESHOLD)._replace(
        threshold=np.repeat(np.full(s, thr[vs[0]], np.float32), reps))
    arm_knobs = {**base._asdict(), "group": group.astype(np.int32), "replica": np.tile(np.arange(reps),
                                                                                       s).astype(np.int32),
          "force_at": np.full(s * reps, c.diagnosis_at, np.int32)}
    tap = rollout.tap_decider(runner.sampler(), m.config)
    dec = probe_decider(tap, m.config, num_extra=len(vs) - 1)
    extra = tuple(runner.models.with_verifier(v).verifier for v in vs[1:])
    # The K + V copies of a state share its reset key (reset id = its group) and one batch.
    rec = runner.run(f"probe-{p}-v{len(vs)}", dec, (m, runner.tap_models(labels=vs[0]), extra), np.repeat(task_ids,
                                                                                                          reps),
                     np.full(s * reps, c.seed + 77), arm_knobs, env="task", batch=s * reps, reset_ids=group,
                     protocol="chunk")
    ok = rec.success.reshape(s, reps).astype(float)
    scores = rec.aux["forced_scores"].sum(0).reshape(s, reps, len(vs), k)[:, 0]  # (S, V, K): the same in every copy
    cand_ok = ok[:, :k]
    varied = cand_ok.min(1) < cand_ok.max(1)
    out = {"policy": p, "states": int(s), "candidates": k, "forced_at_step": c.diagnosis_at * c.execute,
           "verifiers": vs, "states_with_varied_outcomes": int(varied.sum()),
           "success": {"mean_candidate": float(cand_ok.mean()), "policy_first_chunk": float(cand_ok[:, 0].mean()),
                       "policy_chunks": float(cand_ok[:, :c.num_policy].mean()),
                       "posterior_samples": float(cand_ok[:, c.num_policy:].mean()) if k > c.num_policy else None,
                       "oracle_best": float(cand_ok.max(1).mean())},
           "by_verifier": {}}
    for j, v in enumerate(vs):
        sc = scores[:, j]
        corr = [stats.rank_corr(sc[i], cand_ok[i]) for i in np.where(varied)[0]]
        out["by_verifier"][v] = {
            "threshold": thr[v], "top_scored": float(cand_ok[np.arange(s), sc.argmax(1)].mean()),
            "lowest_scored": float(cand_ok[np.arange(s), sc.argmin(1)].mean()), "selected": float(ok[:, k + j].mean()),
            "spearman_score_vs_success": float(np.nanmean(corr)) if corr and not np.all(np.isnan(corr)) else None,
            "mean_score_success": float(sc[cand_ok > 0].mean()) if (cand_ok > 0).any() else None,
            "mean_score_failure": float(sc[cand_ok == 0].mean()) if (cand_ok == 0).any() else None,
            "mean_score_policy_chunks": float(sc[:, :c.num_policy].mean()),
            "mean_score_posterior_samples": float(sc[:, c.num_policy:].mean()) if k > c.num_policy else None,
            **score_summary(sc, DIAGNOSIS_THRESHOLDS)}
    # Along chains: what each threshold keeps at the decisions of closed-loop hi3 chains.
    n = c.ablation_chains
    idx = np.arange(n)
    out["along_chains"] = {"chains": n, "protocol": c.protocol}
    for v in vs:
        arm_knobs = rollout.cat_knobs([rollout.knobs_for(n, t, k, rule=THRESHOLD) for t in DIAGNOSIS_THRESHOLDS])
        rec = runner.tap(p, np.tile(idx, len(DIAGNOSIS_THRESHOLDS)), arm_knobs, c.seed + 300, labels=v,
                     splits=np.zeros(n * len(DIAGNOSIS_THRESHOLDS), int))
        cells = {}
        for i, t in enumerate(DIAGNOSIS_THRESHOLDS):
            sl = slice(i * n, (i + 1) * n)
            live = np.asarray(rec.aux["live"])[:, sl]
            kept = np.asarray(rec.aux["num_kept"])[:, sl]
            cells[str(t)] = {"kept_fraction": float((kept * live).sum() / max(k * live.sum(), 1)),
                             "none_kept": float(((kept == 0) & live).sum() / max(live.sum(), 1)),
                             "decisions": int(live.sum()), **stats.chain_stats(rec.completed[sl])}
        out["along_chains"][v] = cells
    return out


def probe_decider(tap: Callable, policy_config, num_extra: int = 0) -> Callable:
    """For the verifier diagnosis: the base policy, except at decision knobs["force_at"] where
    environment r of a group executes candidate knobs["replica"] of `tap`'s pool (replica K: the
    chunk `tap` selects; replica K + 1 + v: the chunk the threshold rule selects by the scores of
    extra verifier v). params = (policy Model, TapModels, tuple of `num_extra` verifier Models);
    knobs = a dict with the `Knobs` fields and "group", "replica", "force_at".

    Environments of one group (knobs["group"]) start from the same state and draw the same policy
    noise (keys fold in the group), so they are identical until the forced decision; the scores
    of that decision, by the TapModels' verifier then each extra one, are returned in
    aux["forced_scores"] (B, 1 + num_extra, K) (zeros at the other decisions).
    """
    fn = policies.policy_fn(policy_config)
    k = tap.num_candidates

    def decide(params, obs, instruction, key, knobs):
        policy_model, models, extra = params
        keys = jax.vmap(lambda g: jax.random.fold_in(key, g))(knobs["group"])
        base = jax.vmap(lambda o, t, kk: fn(policy_model, o[None], t[None], kk)[0])(obs, instruction, keys)
        pool_key = jax.random.fold_in(key, 1 << 30)
        now = knobs["decision"] == knobs["force_at"]

        def forced_chunk(_):
            env_knobs = rollout.as_knobs(knobs)

            def pool(o, t, kk, knob):
                out = tap.sample_and_select(models, o[None], t[None], kk, policy_params=policy_model,
                                            knobs=jax.tree.map(lambda v: v[None], knob))
                cands, scores = out.candidates, [out.scores[0]]
                picks = [out.action[0]]
                for ver in extra:
                    sc = ver.module()(o[None], t[None], cands)
                    scores.append(sc[0])
                    picks.append(select(cands, sc, knob.threshold[None]).action[0])
                return cands[0], jnp.stack(scores), jnp.stack(picks)

            cands, scores, picks = jax.vmap(pool)(
                obs, instruction, jax.vmap(lambda g: jax.random.fold_in(pool_key, g))(knobs["group"]), env_knobs)
            choice = jnp.concatenate([cands, picks], axis=1)  # (B, K + 1 + num_extra, H, A)
            forced = jnp.take_along_axis(choice, knobs["replica"][:, None, None, None], axis=1)[:, 0]
            return jnp.where(now[:, None, None], forced, base), jnp.where(now[:, None, None], scores, 0.0)

        def base_chunk(_):
            return base, jnp.zeros((obs.shape[0], 1 + num_extra, k), base.dtype)

        # The K-candidate pool is drawn only at the forced decision, not at every one.
        chunk, scores = jax.lax.cond(jnp.any(now), forced_chunk, base_chunk, None)
        return chunk, {"forced_scores": scores}

    return decide


def score_summary(scores: np.ndarray, thresholds) -> dict:
    """How one decision's scores spread and what a threshold keeps of them. scores: (S, K), S states x
    K candidates. Kept means score > threshold, as in `tapjax.selection`; none_kept: the fraction of
    states where no candidate is kept (selection falls back to the top-scored one)."""
    sc = np.asarray(scores, np.float64)
    return {"score_std_within_state": float(sc.std(1).mean()), "score_std_between_states": float(sc.mean(1).std()),
            "kept_fraction": {str(t): float((sc > t).mean()) for t in thresholds},
            "none_kept": {str(t): float((sc <= t).all(1).mean()) for t in thresholds}}
