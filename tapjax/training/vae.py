"""Trains the Action-VAE on expert action chunks (the authors' recipe by default).

    python -m train.vae tiny --data runs/tiny/demos --out runs/tiny/vae
    python -m train.vae default --data runs/demos --out runs/vae --latent-sweep 8 16 24 32

AdamW, lr 1e-4 with linear decay, batch 64, gradient clip 1.0, EMA 0.999 (the EMA weights are
saved and used), Huber + 1e-6 KL. Reports the validation reconstruction error (posterior mean,
no dropout). `--latent-sweep` trains one VAE per latent size under <out>/latent_<D>.
"""

from __future__ import annotations

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from tapjax import checkpoint, vae as vae_lib
from tapjax.config import VAEConfig
from tapjax.data.chunks import action_stats, open_loop_chunks, split_episodes
from tapjax.data.readers import KeyMap
from tapjax.training import data as common
from tapjax.training.loop import FitSpec, OptimConfig, fit, uniform_batch


@dataclasses.dataclass(frozen=True)
class VAETrainConfig:
    data: str = "runs/demos"  # a dataset: "lerobot:PATH", "hdf5:PATH", "calvin:PATH" or a path
    keys: KeyMap = KeyMap()  # column / dataset names of actions and state, for datasets from elsewhere
    out: pathlib.Path = pathlib.Path("runs/vae")  # run folder: checkpoints/, metrics.jsonl, loss.png, summary.json
    model: VAEConfig = VAEConfig()  # the Action-VAE's architecture
    # AdamW: steps, batch size, learning-rate schedule, EMA, eval and checkpoint intervals
    optim: OptimConfig = OptimConfig(steps=20_000, batch_size=64, lr=1e-4, schedule="linear", grad_clip=1.0,
                                     ema_decay=0.999)
    val_fraction: float = 0.1  # share of the episodes held out for validation (0: validate on train)
    split_seed: int = 0  # seed of the train / validation split
    max_val_chunks: int = 4096  # at most this many validation chunks
    latent_sweep: tuple[int, ...] = ()  # latent sizes to train one VAE each, under <out>/latent_<D> (empty: `model`)
    resume: bool = False  # continue the run in `out` from its newest intact checkpoint
    overwrite: bool = False  # replace a run already in `out` (otherwise refused unless --resume)
    stop_at: int | None = None  # end early at this step (a checkpoint is written); --resume continues


def _evaluator(graphdef, cfg: VAEConfig, val: np.ndarray):
    loss = jax.jit(vae_lib.make_loss(graphdef, cfg))

    def evaluate(params) -> dict:
        total, m = loss(params, jnp.asarray(val), None)
        return {"val_loss": float(total), "val_recon_mse": float(m.mse), "val_huber": float(m.recon)}

    return evaluate


def train(cfg: VAETrainConfig) -> dict:
    if cfg.latent_sweep:
        out = {}
        for d in cfg.latent_sweep:
            sub = dataclasses.replace(cfg, out=pathlib.Path(cfg.out) / f"latent_{d}", latent_sweep=(),
                                      model=dataclasses.replace(cfg.model, latent_dim=d))
            out[d] = train(sub)
        return {"sweep": out}
    c = cfg.model
    episodes = common.load_episodes(cfg.data, c.horizon, keys=cfg.keys)
    if episodes[0].actions.shape[1] != c.action_dim:
        raise ValueError(f"model.action_dim: {c.action_dim}, but the data's actions have "
                         f"{episodes[0].actions.shape[1]} dims")
    train_eps, val_eps = split_episodes(episodes, cfg.val_fraction, cfg.split_seed)
    tr = open_loop_chunks(train_eps, c.horizon)["actions"]
    va = open_loop_chunks(val_eps, c.horizon)["actions"] if val_eps else tr
    va = va[np.random.default_rng(0).permutation(len(va))[: cfg.max_val_chunks]]
    model = vae_lib.init_model(c, jax.random.key(cfg.optim.seed))
    meta = {"model_config": checkpoint.config_to_dict(c), "train_config": common.run_dict(cfg),
            "data": common.fingerprint(cfg.data),
            "extra": {"action_stats": action_stats(train_eps), "episodes": len(episodes)}}
    loss = vae_lib.make_loss(model.graphdef, c)
    spec = FitSpec("vae", model, loss, tr, uniform_batch, _evaluator(model.graphdef, c, va), meta)
    hist = fit(spec, cfg.optim, cfg.out, resume=cfg.resume, stop_at=cfg.stop_at, overwrite=cfg.overwrite)
    summary = {"model": "vae", "latent_dim": c.latent_dim, "train_loss": hist["train_loss"][-1][1],
               **hist["final"], "wall_s": hist["wall_s"], "steps_per_s": hist["steps_per_s"],
               "train_chunks": int(len(tr)), "val_chunks": int(len(va))}
    common.write_summary(cfg.out, summary)
    return summary
