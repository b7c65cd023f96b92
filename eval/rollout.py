"""Closed-loop rollouts in the MJX suite: one jitted function, `lax.scan` over decisions and steps,
batched over environments (the policy and TapSampling see the whole batch at once).

    decide = policy_decider(policy_model.config)                  # or arm_decider(...)
    run = make_rollout(env, decide, RolloutConfig(execute=5, num_decisions=240))
    last, rec = run(params, keys (B,), task_arg (B,), key, knobs)  # rec.completed: (B,)

At every decision `decide(params, obs (B, O), tokens (B, L), key, knobs) -> (chunk (B, H, A), aux)`
picks a chunk; its first `execute` actions are run (with `ensemble` > 1, each executed action is
the mean of the actions that the last `ensemble` chunks planned for that step: the authors'
temporal ensembling); environments that are done stay frozen. `knobs` is a pytree of (B, ...)
arrays that the decider reads per environment (threshold, candidate count, ...; a dict also gets
"decision", the index of the current decision): arms of an
experiment that differ only there share one compiled rollout and one batch.

The environment batch (and the knobs) are split over all visible devices (`jax.sharding`, a 1-D
mesh "env"); with one device nothing changes.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from tapjax import policies
from tapjax.envs import chains
from tapjax.sampling import gaussian_sample, mixture_posterior_sample, sample_policy
from tapjax.selection import binarize, select

SAMPLERS = {"gaussian": 0, "posterior": 1}  # knob values of `arm_decider(extra="mixed")`
NEVER = 1e9  # a threshold no score passes: selection falls back to the best valid candidate


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    execute: int = 5  # actions of each chunk run before the next decision
    num_decisions: int = 240  # decisions per episode (5 tasks x 240 steps / 5 for a chain)
    ensemble: int = 1  # temporal ensembling over this many overlapping chunks (1: off; the authors use 3)
    gripper_dims: tuple[int, ...] = (-1,)  # binarised after ensembling

    def __post_init__(self):
        if self.execute < 1:
            raise ValueError(f"RolloutConfig.execute: expected >= 1 steps per decision, got {self.execute}")
        if self.num_decisions < 1:
            raise ValueError(f"RolloutConfig.num_decisions: expected >= 1, got {self.num_decisions}")
        if self.ensemble < 1:
            raise ValueError(f"RolloutConfig.ensemble: expected >= 1 chunks, got {self.ensemble}")


class Record(NamedTuple):
    """What a rollout reports per environment (B leading) and per decision (D, B leading)."""

    completed: jax.Array  # (B,) subtasks done (single task: 0 / 1)
    steps_at: jax.Array  # (B, 5) control steps spent in each subtask (0 where never reached)
    success: jax.Array  # (B,) the episode ended in success (chain: all five done)
    nonfinite: jax.Array  # (B,) control steps where a state, action or score was NaN / inf
    aux: Any  # the decider's aux, stacked over decisions: leaves (D, B, ...)


def decisions_for(env, execute: int, chain: bool) -> int:
    return math.ceil((chains.CHAIN_LENGTH if chain else 1) * env.max_steps / execute)


def _freeze(done, old, new):
    return jax.tree.map(lambda o, n: jnp.where(done.reshape((-1,) + (1,) * (n.ndim - 1)), o, n), old, new)


def _finite(tree) -> jax.Array:
    leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x.reshape(x.shape[0], -1)), axis=1) for x in leaves]), axis=0)


def ensemble_action(buffer: jax.Array, filled: jax.Array, j: int | jax.Array, execute: int,
                    gripper_dims: Sequence[int]) -> jax.Array:
    """The action for step j of the current decision from the last q chunks.

    buffer: (q, B, H, A), buffer[i] = the chunk chosen i decisions ago; filled: (q,) bool, which
    exist. Chunk i planned this step at index i * execute + j; those inside the chunk are averaged.
    """
    q, _, h, _ = buffer.shape
    idx = jnp.arange(q) * execute + j
    use = filled & (idx < h)
    picked = buffer[jnp.arange(q), :, jnp.clip(idx, 0, h - 1)]  # (q, B, A)
    w = use.astype(buffer.dtype) / jnp.maximum(jnp.sum(use), 1)
    return binarize(jnp.einsum("q,qba->ba", w, picked), gripper_dims) if q > 1 else picked[0]


def _at(knobs, i):
    """The knobs a decider sees: with a dict, "decision" holds the index of the current decision."""
    return dict(knobs, decision=jnp.asarray(i, jnp.int32)) if isinstance(knobs, dict) else knobs


def make_rollout(env, decide: Callable, config: RolloutConfig = RolloutConfig()) -> Callable:
    """A jitted `run(params, keys (B,), task_arg (B,), key, knobs=None) -> (last State, Record)`."""
    e, q = config.execute, config.ensemble

    def from_state(params, s0, key, knobs):
        b = s0.done.shape[0]

        def decision(carry, k, i):
            s, buf, filled, steps_at, bad = carry
            chunk, aux = decide(params, s.obs["state"], s.obs["tokens"], k, _at(knobs, i))
            if chunk.shape[1] < e:
                raise ValueError(f"execute: {e} steps per decision exceed the chunk length {chunk.shape[1]}")
            buf = jnp.concatenate([chunk[None], buf[:-1]]) if q > 1 else chunk[None]
            filled = jnp.concatenate([jnp.ones((1,), bool), filled[:-1]])
            chunk_ok = _finite(chunk) & _finite(aux) if jax.tree.leaves(aux) else _finite(chunk)

            def act(c, j):
                s, steps_at, bad = c
                a = ensemble_action(buf, filled, j, e, config.gripper_dims)
                sub = s.info.get("subtask", jnp.zeros((b,), jnp.int32))
                live = ~s.done
                steps_at = steps_at + (live[:, None] & (jnp.arange(steps_at.shape[1]) == sub[:, None]))
                s2 = _freeze(s.done, s, jax.vmap(env.step)(s, a))
                ok = _finite(s2.obs) & chunk_ok
                return (s2, steps_at, bad + (live & ~ok)), None

            (s, steps_at, bad), _ = jax.lax.scan(act, (s, steps_at, bad), jnp.arange(e))
            return (s, buf, filled, steps_at, bad), aux

        chunk0, aux0 = jax.eval_shape(lambda: decide(params, s0.obs["state"], s0.obs["tokens"], key, _at(knobs, 0)))
        buf = jnp.zeros((q,) + chunk0.shape, chunk0.dtype)
        filled = jnp.zeros((q,), bool)
        steps_at = jnp.zeros((b, chains.CHAIN_LENGTH), jnp.int32)
        init = (s0, buf, filled, steps_at, jnp.zeros((b,), jnp.int32))
        keys = jax.random.split(key, config.num_decisions)
        aux_buf = jax.tree.map(lambda x: jnp.zeros((config.num_decisions,) + x.shape, x.dtype), aux0)

        # A while loop, not a scan: it stops once every environment is done (a batch of failed
        # chains costs one subtask, not five). Decisions never taken keep zeros in `aux`.
        def cond(c):
            i, carry, _ = c
            return (i < config.num_decisions) & ~jnp.all(carry[0].done)

        def body(c):
            i, carry, aux_buf = c
            carry, aux = decision(carry, keys[i], i)
            aux_buf = jax.tree.map(lambda buf_, x: jax.lax.dynamic_update_index_in_dim(buf_, x, i, 0), aux_buf, aux)
            return i + 1, carry, aux_buf

        _, (s, _, _, steps_at, bad), aux = jax.lax.while_loop(cond, body, (jnp.int32(0), init, aux_buf))
        return s, Record(s.metrics["completed"], steps_at, s.success > 0, bad, aux)

    @jax.jit
    def run(params, keys, task_arg, key, knobs=None):
        return from_state(params, jax.vmap(env.reset)(keys, task_arg), key, knobs)

    return run


# ---- sharding over devices ----

def env_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    return Mesh(np.asarray(devices if devices is not None else jax.devices()), ("env",))


def shard(tree, mesh: Mesh):
    """Puts every (B, ...) array of `tree` split over the mesh's "env" axis (B divisible by its size)."""
    spec = NamedSharding(mesh, PartitionSpec("env"))
    return jax.tree.map(lambda x: jax.device_put(x, spec), tree)


def replicate(tree, mesh: Mesh):
    spec = NamedSharding(mesh, PartitionSpec())
    return jax.tree.map(lambda x: jax.device_put(x, spec) if isinstance(x, jax.Array) else x, tree)


def run_batched(run: Callable, params, task_arg: np.ndarray, seeds: np.ndarray, knobs: dict | None,
                batch: int, mesh: Mesh | None = None, progress: Callable | None = None,
                reset_ids: np.ndarray | None = None) -> Record:
    """Runs `len(task_arg)` episodes in batches of exactly `batch` environments (the last padded
    with repeats that are dropped; sharded over `mesh`), results on host.

    Episode i uses reset key fold_in(key(seeds[i]), reset_ids[i]) (default: its index; episodes
    with equal ids start from the same state) and the batch's decision key
    fold_in(key(seeds[i0]), i0) of its first episode i0, so results do not depend on how many
    episodes are run together only through the batch composition (fixed for a fixed `batch`).
    """
    mesh = mesh or env_mesh()
    n = len(task_arg)
    if n == 0:
        raise ValueError("task_arg: no episodes to run")
    per = len(mesh.devices.flat)
    batch = max(per, (batch + per - 1) // per * per)  # fixed: every call has one shape (one compile)
    params = replicate(params, mesh)
    out = []
    for i0 in range(0, n, batch):
        idx = np.arange(i0, i0 + batch) % n  # pad the last batch with repeats (dropped below)
        ids = idx if reset_ids is None else np.asarray(reset_ids)[idx]
        keys = jax.vmap(lambda s, i: jax.random.fold_in(jax.random.key(s), i))(jnp.asarray(seeds[idx]),
                                                                               jnp.asarray(ids))
        kn = None if knobs is None else {k: v[idx] for k, v in knobs.items()}
        args = shard((keys, jnp.asarray(task_arg[idx], jnp.int32), kn), mesh)
        _, rec = run(params, *args[:2], jax.random.fold_in(jax.random.key(int(seeds[i0])), i0), args[2])
        take = min(batch, n - i0)
        out.append(Record(*(np.asarray(x)[:take] for x in rec[:4]),
                          jax.tree.map(lambda x: np.asarray(x)[:, :take], rec.aux)))
        if progress:
            progress(take)
    return _cat(out)


def _cat(recs: list[Record]) -> Record:
    per_env = lambda xs: np.concatenate(xs, 0)  # noqa: E731
    return Record(per_env([r.completed for r in recs]), per_env([r.steps_at for r in recs]),
                  per_env([r.success for r in recs]), per_env([r.nonfinite for r in recs]),
                  jax.tree.map(lambda *xs: np.concatenate(xs, 1), *[r.aux for r in recs]))


# ---- deciders ----

def policy_decider(config) -> Callable:
    """The base policy alone: one sampled chunk per environment. params = the policy Model."""
    fn = policies.policy_fn(config)

    def decide(model, obs, tokens, key, knobs=None):
        return fn(model, obs, tokens, key), {}

    return decide


def arm_decider(policy_config, num_policy: int, num_extra: int, extra: str = "mixed",
                gripper_dims: Sequence[int] = (-1,)) -> Callable:
    """TapSampling with per-environment knobs. params = (policy Model, TapModels).

    Candidates: N = `num_policy` policy chunks, then M = `num_extra` more: extra="mixed" draws both
    the Action-VAE mixture posterior and RoboMonkey's Gaussian and keeps, per environment, the one
    named by knobs["sampler"] (`SAMPLERS`); extra="policy" draws M more policy chunks. The verifier
    scores all K = N + M with its shared backbone; selection is `tapjax.select` (threshold rule)
    with, per environment:
      knobs["threshold"] (B,) float  the threshold (`NEVER`: the best candidate)
      knobs["n"] (B,) int            only the first n candidates count (the rest are invalid)
      knobs["sign"] (B,) float       +1 as the paper; -1 picks the lowest-scoring (Fig. 6)
    With knobs n = K, sign = +1 and the posterior sampler it computes what
    `tapjax.make_sample_and_select` computes for the same key (a test holds this).
    """
    if extra not in ("mixed", "policy"):
        raise ValueError(f"extra: expected 'mixed' or 'policy', got {extra!r}")
    fn = policies.policy_fn(policy_config)
    k_total = num_policy + num_extra

    def candidates(params, obs, tokens, key, knobs):
        """(candidates (B, K, H, A), scores (B, K), live (B, K)): the pool and its verifier scores."""
        policy_model, models = params
        b = obs.shape[0]
        k_policy, k_sample, _ = jax.random.split(key, 3)  # as in tapjax.inference
        chunks = sample_policy(fn, policy_model, obs, tokens, k_policy, num_policy)
        if num_extra == 0:
            more = chunks[:, :0]
        elif extra == "policy":
            more = sample_policy(fn, policy_model, obs, tokens, k_sample, num_extra)
        else:
            vae = models.vae.module()
            mu, logvar = vae.encode(chunks)
            z = jax.vmap(mixture_posterior_sample, in_axes=(0, 0, 0, None))(jax.random.split(k_sample, b), mu, logvar,
                                                                             num_extra)
            post = vae.decode(z).astype(chunks.dtype)
            gauss = jax.vmap(gaussian_sample, in_axes=(0, 0, None))(jax.random.split(k_sample, b), chunks, num_extra)
            more = jnp.where((knobs["sampler"] == SAMPLERS["posterior"])[:, None, None, None], post, gauss)
        cands = jnp.concatenate([chunks, more], axis=1)
        scores = models.verifier.module()(obs, tokens, cands, "shared")
        live = jnp.arange(k_total)[None, :] < knobs["n"][:, None]
        return cands, scores, live

    def decide(params, obs, tokens, key, knobs):
        cands, scores, live = candidates(params, obs, tokens, key, knobs)
        eff = jnp.where(live, knobs["sign"][:, None] * scores, jnp.nan)
        sel = jax.vmap(lambda c, s, t: select(c, s, t, gripper_dims=gripper_dims))(cands, eff, knobs["threshold"])
        masked = jnp.where(live, scores, jnp.nan)
        nk = jnp.sum(sel.kept, 1)
        chosen = jnp.take_along_axis(scores, jnp.nanargmax(eff, 1)[:, None], 1)[:, 0]  # the fallback when none kept
        aux = {"selected_score": jnp.where(nk > 0, jnp.sum(jnp.where(sel.kept, scores, 0.0), 1) / jnp.maximum(nk, 1),
                                           chosen),
               "num_kept": jnp.sum(sel.kept, 1).astype(jnp.float32),
               "best_score": jnp.nanmax(masked, 1), "first_score": scores[:, 0],
               "spread": jnp.mean(jnp.std(cands, axis=1, where=live[..., None, None]), axis=(1, 2))}
        return sel.action, aux

    decide.candidates = candidates
    decide.num_candidates = k_total
    return decide


def probe_decider(policy_config, tap: Callable, gripper_dims: Sequence[int] = (-1,)) -> Callable:
    """For the verifier diagnosis: the base policy, except at decision knobs["force_at"] where
    environment r of a group executes candidate knobs["replica"] of `tap`'s pool (replica K: the
    chunk `tap` selects). params = (policy Model, TapModels).

    Environments of one group (knobs["group"]) start from the same state and draw the same policy
    noise (keys fold in the group), so they are identical until the forced decision; the scores
    of that decision are returned in aux["forced_scores"] (zeros at the other decisions).
    """
    fn = policies.policy_fn(policy_config)

    def decide(params, obs, tokens, key, knobs):
        policy_model, _ = params
        keys = jax.vmap(lambda g: jax.random.fold_in(key, g))(knobs["group"])
        one = lambda o, t, k: fn(policy_model, o[None], t[None], k)[0]  # noqa: E731
        base = jax.vmap(one)(obs, tokens, keys)
        pool_key = jax.random.fold_in(key, 1 << 30)
        now = knobs["decision"] == knobs["force_at"]

        def forced_chunk(_):
            cands, scores, live = jax.vmap(lambda o, t, k, kn: jax.tree.map(
                lambda x: x[0], tap.candidates(params, o[None], t[None], k, jax.tree.map(lambda v: v[None], kn))))(
                obs, tokens, jax.vmap(lambda g: jax.random.fold_in(pool_key, g))(knobs["group"]),
                {k: knobs[k] for k in ("n", "sampler")})
            eff = jnp.where(live, scores, jnp.nan)
            sel = jax.vmap(lambda c, s, t: select(c, s, t, gripper_dims=gripper_dims))(cands, eff, knobs["threshold"])
            pool = jnp.concatenate([cands, sel.action[:, None]], axis=1)  # (B, K + 1, H, A)
            forced = jnp.take_along_axis(pool, knobs["replica"][:, None, None, None], axis=1)[:, 0]
            return jnp.where(now[:, None, None], forced, base), jnp.where(now[:, None], scores, 0.0)

        def base_chunk(_):
            k = tap.num_candidates
            return base, jnp.zeros((obs.shape[0], k), base.dtype)

        # The K-candidate pool is drawn only at the forced decision, not at every one.
        chunk, scores = jax.lax.cond(jnp.any(now), forced_chunk, base_chunk, None)
        return chunk, {"forced_scores": scores}

    return decide


def knobs_for(n_env: int, threshold: float, n: int, sampler: str = "posterior", sign: float = 1.0) -> dict:
    if sampler not in SAMPLERS:
        raise ValueError(f"sampler: expected one of {sorted(SAMPLERS)}, got {sampler!r}")
    return {"threshold": np.full((n_env,), threshold, np.float32), "n": np.full((n_env,), n, np.int32),
            "sampler": np.full((n_env,), SAMPLERS[sampler], np.int32), "sign": np.full((n_env,), sign, np.float32)}


def cat_knobs(parts: Sequence[dict]) -> dict:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


# ---- the summaries the trainers and experiments print ----

def single_task_success(env, decide, params, episodes_per_task: int, execute: int, seed: int = 0) -> dict[str, float]:
    """Success rate of every task over `episodes_per_task` episodes (env: a "tabletop" environment)."""
    ids = np.repeat(np.arange(len(env.tasks)), episodes_per_task)
    run = make_rollout(env, decide, RolloutConfig(execute, decisions_for(env, execute, chain=False)))
    rec = run_batched(run, params, ids, np.full(len(ids), seed), None, batch=len(ids))
    ok = rec.success.reshape(len(env.tasks), episodes_per_task)
    return {name: float(ok[i].mean()) for i, name in enumerate(env.tasks)}


def chain_lengths(env, decide, params, num_chains: int, execute: int, seed: int = 0, first: int = 0) -> np.ndarray:
    """Subtasks completed (0..5) on evaluation chains first .. first + num_chains - 1 (env: "tabletop-chain")."""
    run = make_rollout(env, decide, RolloutConfig(execute, decisions_for(env, execute, chain=True)))
    rec = run_batched(run, params, np.arange(first, first + num_chains), np.full(num_chains, seed), None,
                      batch=num_chains)
    return rec.completed


def chain_summary(completed: np.ndarray) -> dict[str, Any]:
    return {"chains": int(len(completed)), "avg_len": float(completed.mean()),
            "success_at": [float((completed >= i).mean()) for i in range(1, 6)]}
