"""Trains the progress verifier on `progress_samples` of the demonstrations.

    python -m train.verifier tiny --data runs/tiny/demos --out runs/tiny/verifier

Every step draws batch_size / 2 training episodes; from each, one start index i and one k uniform
in [3, 12]: the positive chunk a[i : i + k] (label +k/T) and the reversed previous chunk (label
-k/T), both resampled to the horizon, scored from the observation at i. L1 loss, AdamW with cosine
decay. Reports the held-out L1 and the mean predicted score of forward vs reversed chunks (and how
often forward outranks reversed) on a fixed set of held-out samples.
"""

from __future__ import annotations

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from tapjax import checkpoint, progress, verifier as verifier_lib
from tapjax.config import VerifierConfig
from tapjax.data.chunks import action_stats, episode_arrays, obs_stats, split_episodes
from tapjax.verifier import ProgressBatch
from tapjax.data.readers import KeyMap
from tapjax.training import data as common
from tapjax.training.loop import FitSpec, OptimConfig, fit


@dataclasses.dataclass(frozen=True)
class VerifierTrainConfig:
    data: str = "runs/demos"  # a dataset: "lerobot:PATH", "hdf5:PATH", "calvin:PATH" or a path
    keys: KeyMap = KeyMap()  # column / dataset names of actions and state, for datasets from elsewhere
    out: pathlib.Path = pathlib.Path("runs/verifier")
    model: VerifierConfig = VerifierConfig()
    optim: OptimConfig = OptimConfig(steps=20_000, batch_size=256, lr=3e-4, schedule="cosine", warmup_steps=500,
                                     weight_decay=0.01, grad_clip=1.0, ema_decay=None)
    k_range: tuple[int, int] = (3, 12)
    action_type: str = "delta"
    gripper_dims: tuple[int, ...] = (-1,)
    normalize_obs: bool = True
    val_fraction: float = 0.1
    split_seed: int = 0
    val_samples_per_episode: int = 8
    resume: bool = False
    overwrite: bool = False  # replace a run already in `out` (otherwise refused unless --resume)
    stop_at: int | None = None  # end early at this step (a checkpoint is written); --resume continues


def _samples(data, key, per_episode, cfg: VerifierTrainConfig, horizon):
    """Progress samples from every episode of `data` (padded arrays): a ProgressBatch of 2 * E * per."""
    e = data["actions"].shape[0]

    def one(actions, length, k):
        return progress.progress_samples(actions, k, num_pairs=per_episode, horizon=horizon, k_range=cfg.k_range,
                                         action_type=cfg.action_type, gripper_dims=cfg.gripper_dims, length=length)

    s = jax.vmap(one)(data["actions"], data["length"], jax.random.split(key, e))  # fields (E, per, ...)
    obs = jnp.take_along_axis(data["obs"], s.start[..., None], axis=1)  # (E, per, O)
    ins = jnp.broadcast_to(data["instruction"][:, None], (e, per_episode) + data["instruction"].shape[1:])
    flat = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731
    return ProgressBatch(obs=jnp.concatenate([flat(obs), flat(obs)]), instruction=jnp.concatenate([flat(ins), flat(ins)]),
                         actions=jnp.concatenate([flat(s.positive), flat(s.negative)]),
                         target=jnp.concatenate([flat(s.positive_target), flat(s.negative_target)]))


def make_batcher(cfg: VerifierTrainConfig, horizon: int):
    def make_batch(data, key, batch_size):
        k_ep, k_s = jax.random.split(key)
        idx = jax.random.randint(k_ep, (batch_size // 2,), 0, data["actions"].shape[0])
        return _samples(jax.tree.map(lambda x: x[idx], data), k_s, 1, cfg, horizon)

    return make_batch


def _evaluator(graphdef, val: ProgressBatch):
    loss = jax.jit(verifier_lib.make_loss(graphdef))
    half = val.target.shape[0] // 2

    def evaluate(params) -> dict:
        l1, pred = loss(params, val)
        pred = np.asarray(pred)
        fwd, bwd = pred[:half], pred[half:]
        return {"val_l1": float(l1), "val_forward_mean": float(fwd.mean()), "val_reversed_mean": float(bwd.mean()),
                "val_forward_above_reversed": float((fwd > bwd).mean())}

    return evaluate


def train(cfg: VerifierTrainConfig) -> dict:
    if cfg.optim.batch_size % 2:
        raise ValueError(f"optim.batch_size: expected an even number (positive + negative pairs), got "
                         f"{cfg.optim.batch_size}")
    c = cfg.model
    episodes = common.load_episodes(cfg.data, max(c.horizon, 2 * cfg.k_range[0]), keys=cfg.keys)
    if episodes[0].actions.shape[1] != c.action_dim or episodes[0].states.shape[1] != c.obs_dim:
        raise ValueError(f"model: reads obs {c.obs_dim} / actions {c.action_dim} dims, the data has "
                         f"{episodes[0].states.shape[1]} / {episodes[0].actions.shape[1]}")
    train_eps, val_eps = split_episodes(episodes, cfg.val_fraction, cfg.split_seed)
    if cfg.normalize_obs and hasattr(c.backbone, "obs_mean"):
        mean, std = obs_stats(train_eps)
        c = dataclasses.replace(c, backbone=dataclasses.replace(c.backbone, obs_mean=mean, obs_std=std))
    if c.backbone.instruction_kind != "float":
        raise ValueError(f"model.backbone: the verifier trainer reads instructions as sentence embeddings; "
                         f"{type(c.backbone).__name__} reads token ids")
    tr = episode_arrays(train_eps, c.backbone.encoder)
    va_arrays = jax.tree.map(jnp.asarray, episode_arrays(val_eps or train_eps, c.backbone.encoder))
    val = _samples(va_arrays, jax.random.key(12345), cfg.val_samples_per_episode, cfg, c.horizon)
    model = verifier_lib.init_model(c, jax.random.key(cfg.optim.seed))
    meta = {"model_config": checkpoint.config_to_dict(c), "train_config": common.run_dict(cfg),
            "data": common.fingerprint(cfg.data),
            "extra": {"action_stats": action_stats(train_eps), "episodes": len(episodes)}}
    spec = FitSpec("verifier", model, verifier_lib.make_loss(model.graphdef), tr, make_batcher(cfg, c.horizon),
                   _evaluator(model.graphdef, val), meta)
    hist = fit(spec, cfg.optim, cfg.out, resume=cfg.resume, stop_at=cfg.stop_at, overwrite=cfg.overwrite)
    summary = {"model": "verifier", "train_loss": hist["train_loss"][-1][1], **hist["final"],
               "wall_s": hist["wall_s"], "steps_per_s": hist["steps_per_s"], "train_episodes": len(train_eps),
               "val_episodes": len(val_eps)}
    common.write_summary(cfg.out, summary)
    return summary
