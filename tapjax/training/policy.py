"""Trains a stochastic base policy (flow matching or autoregressive tokens) on the demonstrations,
then measures it in closed loop on the suite.

    python -m train.policy tiny-flow --data runs/tiny/demos --out runs/tiny/flow
    python -m train.policy default-token --data runs/demos --out runs/token --max-episodes-per-task 50

The policy sees the state observation (normalised by the training data's statistics, stored in its
config) and the instruction, and predicts the chunk of H actions that starts there. After training:
single-task success over `eval_episodes_per_task` episodes of every task and the average length on
`eval_chains` five-task chains, with the held-out instruction paraphrases; `execute` actions of
each chunk are run before the next decision.
"""

from __future__ import annotations

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from tapjax import checkpoint, policies
from tapjax.config import PolicyConfig
from tapjax.data.chunks import action_stats, instruction_vectors, obs_stats, open_loop_chunks, split_episodes
from tapjax.data.readers import KeyMap
from tapjax.policies import PolicyBatch
from tapjax.training import data as common
from tapjax.training.loop import FitSpec, OptimConfig, fit


@dataclasses.dataclass(frozen=True)
class PolicyTrainConfig:
    data: str = "runs/demos"  # a dataset: "lerobot:PATH", "hdf5:PATH", "calvin:PATH" or a path
    keys: KeyMap = KeyMap()  # column / dataset names of actions and state, for datasets from elsewhere
    out: pathlib.Path = pathlib.Path("runs/policy")  # run folder: checkpoints/, metrics.jsonl, loss.png, summary.json
    model: PolicyConfig = PolicyConfig()  # the policy's architecture (its kind: flow or token)
    # AdamW: steps, batch size, learning-rate schedule, EMA, eval and checkpoint intervals
    optim: OptimConfig = OptimConfig(steps=20_000, batch_size=256, lr=3e-4, schedule="cosine", warmup_steps=500,
                                     weight_decay=0.01, grad_clip=1.0, ema_decay=0.999)
    max_episodes_per_task: int | None = None  # fewer demonstrations: a weaker policy
    normalize_obs: bool = True  # normalise observations by the training episodes' mean / std
    val_fraction: float = 0.1  # share of the episodes held out for validation (0: validate on train)
    split_seed: int = 0  # seed of the train / validation split
    max_val_samples: int = 4096  # at most this many validation chunks
    eval_episodes_per_task: int = 0  # after training: closed-loop episodes per task (0: none)
    eval_chains: int = 0  # after training: five-task evaluation chains (0: none)
    protocol: str = "hi3"  # closed-loop execution protocol (eval.rollout.PROTOCOLS)
    execute: int = 5  # "chunk" protocol: actions run per decision
    resume: bool = False  # continue the run in `out` from its newest intact checkpoint
    overwrite: bool = False  # replace a run already in `out` (otherwise refused unless --resume)
    stop_at: int | None = None  # end early at this step (a checkpoint is written); --resume continues


def _frames(episodes, c: PolicyConfig) -> dict:
    """Training frames: rows {obs (N, O), actions (N, H, A), instruction_id (N,)} and the (U, E)
    instruction vectors they index (one copy per distinct instruction, not per frame). Only chunks
    that are the expert's open-loop plan from their state (none spans a DART-perturbed step)."""
    ids, vectors = instruction_vectors(episodes, c.backbone.encoder)
    ch = open_loop_chunks(episodes, c.horizon)
    return {"rows": {"obs": ch["obs"], "actions": ch["actions"], "instruction_id": ids[ch["episode"]]},
            "vectors": vectors}


def _batch_rows(data, rows) -> PolicyBatch:
    r = jax.tree.map(lambda x: x[rows], data["rows"])
    return PolicyBatch(r["obs"], data["vectors"][r["instruction_id"]], r["actions"])


def _draw_batch(data, key, n) -> PolicyBatch:
    return _batch_rows(data, jax.random.randint(key, (n,), 0, data["rows"]["obs"].shape[0]))


def _evaluator(graphdef, val: PolicyBatch):
    loss = jax.jit(policies.make_loss(graphdef))
    keys = jax.random.split(jax.random.key(7), 4)

    def evaluate(params) -> dict:
        return {"val_loss": float(np.mean([float(loss(params, val, k)[0]) for k in keys]))}

    return evaluate


def closed_loop(model, episodes_per_task: int, chains: int, protocol: str = "hi3", execute: int = 5) -> dict:
    """A policy's single-task success (`episodes_per_task` per task, seen and held-out instruction
    paraphrases in one batch) and its average length on `chains` five-task chains (seen)."""
    import tapjax.envs as envs
    from tapjax import rollout

    out = {"protocol": protocol}
    decide = rollout.policy_decider(model.config)
    if episodes_per_task:
        env = envs.make("tabletop")
        ids = np.tile(np.repeat(np.arange(len(env.tasks)), episodes_per_task), 2)
        splits = np.repeat([0, 1], len(ids) // 2)
        run = rollout.make_rollout(env, decide, rollout.rollout_config(env, protocol, execute, chain=False))
        rec = rollout.run_batched(run, model, ids, np.zeros(len(ids), int), None, batch=len(ids), splits=splits,
                                  reset_ids=np.tile(np.arange(len(ids) // 2), 2))
        for split, name in ((0, "seen"), (1, "held_out")):
            ok = rec.success[splits == split].reshape(len(env.tasks), episodes_per_task)
            rates = {t: float(ok[i].mean()) for i, t in enumerate(env.tasks)}
            out[f"single_task_{name}"] = {"per_task": rates, "mean": float(ok.mean()),
                                          "episodes_per_task": episodes_per_task}
        out["held_out_over_seen"] = out["single_task_held_out"]["mean"] / max(out["single_task_seen"]["mean"], 1e-9)
    if chains:
        env = envs.make("tabletop-chain", instructions="train")
        out["chains_seen"] = rollout.chain_summary(rollout.chain_lengths(env, decide, model, chains, protocol, execute))
    return out


def train(cfg: PolicyTrainConfig) -> dict:
    c = cfg.model
    episodes = common.load_episodes(cfg.data, c.horizon, cfg.max_episodes_per_task, keys=cfg.keys)
    if episodes[0].actions.shape[1] != c.action_dim or episodes[0].states.shape[1] != c.obs_dim:
        raise ValueError(f"model: reads obs {c.obs_dim} / actions {c.action_dim} dims, the data has "
                         f"{episodes[0].states.shape[1]} / {episodes[0].actions.shape[1]}")
    train_eps, val_eps = split_episodes(episodes, cfg.val_fraction, cfg.split_seed)
    if cfg.normalize_obs:
        mean, std = obs_stats(train_eps)
        c = dataclasses.replace(c, backbone=dataclasses.replace(c.backbone, obs_mean=mean, obs_std=std))
    tr = _frames(train_eps, c)
    va = _frames(val_eps or train_eps, c)
    pick = np.random.default_rng(0).permutation(len(va["rows"]["obs"]))[: cfg.max_val_samples]
    val = jax.tree.map(jnp.asarray, _batch_rows(va, pick))
    model = policies.init_model(c, jax.random.key(cfg.optim.seed))
    meta = {"model_config": checkpoint.config_to_dict(c), "train_config": common.run_dict(cfg),
            "data": common.fingerprint(cfg.data),
            "extra": {"action_stats": action_stats(train_eps), "episodes": len(episodes)}}
    loss = policies.make_loss(model.graphdef)
    spec = FitSpec(f"policy-{c.kind}", model, loss, tr, _draw_batch, _evaluator(model.graphdef, val), meta)
    hist = fit(spec, cfg.optim, cfg.out, resume=cfg.resume, stop_at=cfg.stop_at, overwrite=cfg.overwrite)
    summary = {"model": f"policy-{c.kind}", "train_loss": hist["train_loss"][-1][1], **hist["final"],
               "wall_s": hist["wall_s"], "steps_per_s": hist["steps_per_s"], "train_episodes": len(train_eps),
               "val_episodes": len(val_eps), "train_frames": int(len(tr["rows"]["obs"]))}
    if cfg.eval_episodes_per_task or cfg.eval_chains:
        trained, _ = checkpoint.load_model(pathlib.Path(cfg.out) / "checkpoints")
        summary["closed_loop"] = closed_loop(trained, cfg.eval_episodes_per_task, cfg.eval_chains, cfg.protocol,
                                             cfg.execute)
    common.write_summary(cfg.out, summary)
    return summary
