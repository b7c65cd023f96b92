"""Trains the progress verifier on `progress_samples` of the demonstrations, and optionally on
candidates labelled in simulation.

    python -m train.verifier tiny --data runs/tiny/demos --out runs/tiny/verifier
    python -m train.verifier default --labels sim --sim-labels runs/default/sim_labels.npz \
        --out runs/default/verifier-sim

labels "demo" (the paper's): every step draws batch_size / 2 training episodes; from each, one
start index i and one k uniform in [3, 12]: the positive chunk a[i : i + k] (label +k/T) and the
reversed previous chunk (label -k/T), both resampled to the horizon, scored from the observation at
i. labels "sim": a fraction `sim_fraction` of every batch is instead (state, candidate, label) rows
of a label file (`tapjax.training.sim_labels`: the policy's own candidates at states it visits,
labelled by the measured change in the expert's remaining steps), the rest demonstration pairs as
above; the same architecture and L1 loss, AdamW with cosine decay. Reports the held-out L1 and the
mean predicted score of forward vs reversed chunks (and how often forward outranks reversed) on a
fixed set of held-out samples; with sim labels also, on held-out labelled states, the L1 and the
within-state rank correlation of score and label (does it rank one state's candidates?).
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from tapjax import checkpoint, progress, verifier as verifier_lib
from tapjax.config import VerifierConfig
from tapjax.data.chunks import action_stats, episode_arrays, obs_stats, split_episodes
from tapjax.data.readers import KeyMap, robot_type
from tapjax.training import data as common, sim_labels as sim_labels_lib
from tapjax.training.loop import FitSpec, OptimConfig, fit
from tapjax.verifier import ProgressBatch


@dataclasses.dataclass(frozen=True)
class VerifierTrainConfig:
    data: str = "runs/demos"  # a dataset: "lerobot:PATH", "hdf5:PATH", "calvin:PATH" or a path
    keys: KeyMap = KeyMap()  # column / dataset names of actions and state, for datasets from elsewhere
    out: pathlib.Path = pathlib.Path("runs/verifier")  # run folder: checkpoints/, metrics.jsonl, loss.png, summary.json
    model: VerifierConfig = VerifierConfig()  # the verifier's architecture
    # AdamW: steps, batch size (even: positive + negative pairs), schedule, eval and checkpoint intervals
    optim: OptimConfig = OptimConfig(steps=20_000, batch_size=256, lr=3e-4, schedule="cosine", warmup_steps=500,
                                     weight_decay=0.01, grad_clip=1.0, ema_decay=None)
    k_range: tuple[int, int] = (3, 12)  # (k_min, k_max): demo pairs' chunk length k in steps, uniform in it
    action_type: str = "delta"  # "delta" (reversal negates the motion dims) or "absolute" (only order flips)
    gripper_dims: tuple[int, ...] = (-1,)  # action dims of the gripper: never negated, resampled by nearest step
    normalize_obs: bool = True  # normalise observations by the training episodes' mean / std
    val_fraction: float = 0.1  # share of the episodes held out for validation (0: validate on train)
    split_seed: int = 0  # seed of the train / validation split
    val_samples_per_episode: int = 8  # (positive, negative) pairs per validation episode
    labels: str = "demo"  # "demo": the paper's demonstration pairs; "sim": mixed with simulated progress labels
    sim_labels: str | None = None  # labels "sim": the label file (`python -m train.sim_labels`)
    sim_fraction: float = 0.5  # labels "sim": the share of every batch drawn from the label file
    sim_label_clip: float = 1.0  # labels "sim": labels clipped to [-c, c] (a broken state is far below -1)
    # labels "sim": weight of a pairwise ranking term over each state's candidates (0: L1 alone, the
    # paper's loss): softplus(-(score_i - score_j) / temperature) for every pair of one state whose
    # labels differ by more than the margin (i the better one).
    sim_rank_weight: float = 0.0
    sim_rank_margin: float = 0.02  # labels "sim": least label difference of a ranked pair
    sim_rank_temperature: float = 0.02  # labels "sim": temperature of the ranking term (> 0)
    sim_val_fraction: float = 0.1  # labels "sim": held-out labelled states (seeded by split_seed)
    # Start from a trained verifier's weights and configuration (its input normalisation included):
    # a model file (.npz, `tapjax.pretrained`), a checkpoint folder, or a shipped set's name (its
    # demonstration verifier); None: a fresh initialisation of `model`.
    init_from: str | None = None
    resume: bool = False  # continue the run in `out` from its newest intact checkpoint
    overwrite: bool = False  # replace a run already in `out` (otherwise refused unless --resume)
    stop_at: int | None = None  # end early at this step (a checkpoint is written); --resume continues

    def __post_init__(self):
        n = type(self).__name__
        if self.labels not in LABELS:
            raise ValueError(f"{n}.labels: expected one of {LABELS}, got {self.labels!r}")
        if self.labels == "sim" and not self.sim_labels:
            raise ValueError(f"{n}.sim_labels: labels 'sim' needs a label file (make one with "
                             f"`python -m train.sim_labels`)")
        if self.labels == "demo" and self.sim_labels:
            raise ValueError(f"{n}.sim_labels: a label file is given but labels is 'demo'; pass --labels sim")
        if not 0.0 < self.sim_fraction <= 1.0:
            raise ValueError(f"{n}.sim_fraction: expected a fraction in (0, 1], got {self.sim_fraction!r}")
        if not self.sim_label_clip > 0:
            raise ValueError(f"{n}.sim_label_clip: expected > 0, got {self.sim_label_clip!r}")
        if not (self.sim_rank_weight >= 0 and self.sim_rank_margin >= 0 and self.sim_rank_temperature > 0):
            raise ValueError(f"{n}: sim_rank_weight and sim_rank_margin must be >= 0 and sim_rank_temperature > 0, "
                             f"got {self.sim_rank_weight}, {self.sim_rank_margin}, {self.sim_rank_temperature}")
        if not 0.0 <= self.sim_val_fraction < 1.0:
            raise ValueError(f"{n}.sim_val_fraction: expected a fraction in [0, 1), got {self.sim_val_fraction!r}")


LABELS = ("demo", "sim")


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
    return ProgressBatch(obs=jnp.concatenate([flat(obs), flat(obs)]),
                         instruction=jnp.concatenate([flat(ins), flat(ins)]),
                         actions=jnp.concatenate([flat(s.positive), flat(s.negative)]),
                         target=jnp.concatenate([flat(s.positive_target), flat(s.negative_target)]))


def make_batcher(cfg: VerifierTrainConfig, horizon: int):
    """make_batch(data, key, batch_size) -> ProgressBatch. data: the padded demonstration arrays, or
    {"demo": those, "sim": a label file's train arrays} (labels "sim": `sim_rows(batch_size)` rows
    from the label file, uniform over (state, candidate), the rest demonstration pairs)."""

    def demo_batch(data, key, pairs):
        k_ep, k_s = jax.random.split(key)
        idx = jax.random.randint(k_ep, (pairs,), 0, data["actions"].shape[0])
        return _samples(jax.tree.map(lambda x: x[idx], data), k_s, 1, cfg, horizon)

    def make_batch(data, key, batch_size):
        if cfg.labels == "demo":
            return demo_batch(data, key, batch_size // 2)
        g, pairs = sim_split(cfg, batch_size, data["sim"]["labels"].shape[1])
        k_demo, k_sim = jax.random.split(key)
        i = jax.random.randint(k_sim, (g,), 0, data["sim"]["labels"].shape[0])
        sim = {f: data["sim"][f][i] for f in ("obs", "instruction", "candidates", "labels")}
        return {"demo": demo_batch(data["demo"], k_demo, pairs), "sim": sim}

    return make_batch


def sim_split(cfg: VerifierTrainConfig, batch_size: int, candidates: int) -> tuple[int, int]:
    """(G labelled states, P demonstration pairs) of a batch: about sim_fraction of its rows are
    the G states' C candidates each, the rest P (forward, reversed) pairs; at least one state."""
    g = max(1, int(round(batch_size * cfg.sim_fraction / candidates)))
    return g, max(0, (batch_size - g * candidates) // 2)


def make_loss(graphdef: nnx.GraphDef, cfg: VerifierTrainConfig) -> Callable:
    """The trainer's loss. labels "demo": `tapjax.verifier.make_loss` (L1). labels "sim": L1 over the
    demonstration rows and every candidate of the batch's labelled states (labels clipped), scored
    with the shared backbone (one pass per state), plus sim_rank_weight times the pairwise ranking
    term within each state. Returns (loss, (demo predictions, sim predictions (G, C)))."""
    if cfg.labels == "demo":
        return verifier_lib.make_loss(graphdef)
    clip, margin, tau, w = cfg.sim_label_clip, cfg.sim_rank_margin, cfg.sim_rank_temperature, cfg.sim_rank_weight

    def loss(params, batch, key=None):
        del key
        model = nnx.merge(graphdef, params)
        d, s = batch["demo"], batch["sim"]
        target = jnp.clip(s["labels"], -clip, clip)
        pred_s = model(s["obs"], s["instruction"], s["candidates"])  # (G, C)
        err = [jnp.abs(pred_s - target).ravel()]
        pred_d = jnp.zeros((0,), pred_s.dtype)
        if d.target.shape[0]:
            pred_d = model(d.obs, d.instruction, d.actions[:, None])[:, 0]
            err.append(jnp.abs(pred_d - d.target))
        total = jnp.mean(jnp.concatenate(err))
        if w > 0:
            better = (target[:, :, None] - target[:, None, :]) > margin  # (G, C, C): i better than j
            gap = (pred_s[:, :, None] - pred_s[:, None, :]) / tau
            total = total + w * jnp.sum(jnp.where(better, jax.nn.softplus(-gap), 0.0)) / jnp.maximum(jnp.sum(better), 1)
        return total, (pred_d, pred_s)

    return loss


def within_state_rank(scores: np.ndarray, labels: np.ndarray) -> float:
    """The mean over states of the Spearman rank correlation between one state's C scores and
    labels (ties share their mean rank; states whose labels are all equal are skipped). (S, C) each."""
    from scipy.stats import spearmanr

    rho = [spearmanr(a, b)[0] for a, b in zip(scores, labels) if np.ptp(b) > 0 and np.ptp(a) > 0]
    return float(np.mean(rho)) if rho else float("nan")


def _evaluator(graphdef, val: ProgressBatch, sim_val: dict | None = None, clip: float = 1.0):
    loss = jax.jit(verifier_lib.make_loss(graphdef))
    half = val.target.shape[0] // 2
    score = jax.jit(lambda params, o, t, c: nnx.merge(graphdef, params)(o, t, c))

    def evaluate(params) -> dict:
        l1, pred = loss(params, val)
        pred = np.asarray(pred)
        fwd, bwd = pred[:half], pred[half:]
        out = {"val_l1": float(l1), "val_forward_mean": float(fwd.mean()), "val_reversed_mean": float(bwd.mean()),
               "val_forward_above_reversed": float((fwd > bwd).mean())}
        if sim_val is not None:
            sc = np.asarray(score(params, sim_val["obs"], sim_val["instruction"], sim_val["candidates"]))
            lab = np.asarray(sim_val["labels"])
            out.update(val_sim_l1=float(np.abs(sc - np.clip(lab, -clip, clip)).mean()),
                       val_sim_rank=within_state_rank(sc, lab),
                       val_sim_top_label=float(lab[np.arange(len(lab)), sc.argmax(1)].mean()),
                       val_sim_mean_label=float(lab.mean()))
        return out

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
    if cfg.init_from is not None:
        model = _initial_weights(cfg.init_from, c)
        c = model.config
    meta = {"model_config": checkpoint.config_to_dict(c), "train_config": common.run_dict(cfg),
            "data": common.fingerprint(cfg.data),
            "extra": {"action_stats": action_stats(train_eps), "episodes": len(episodes), "labels": cfg.labels}}
    sim_val = None
    if cfg.labels == "sim":
        sim_tr, sim_val, header = _sim_split(cfg, c)
        tr = {"demo": tr, "sim": sim_tr}
        meta["sim_labels"] = common.fingerprint(cfg.sim_labels)
        meta["extra"].update(sim_states=int(sim_tr["labels"].shape[0]), sim_val_states=int(sim_val["labels"].shape[0]),
                             sim_candidates=int(sim_tr["labels"].shape[1]), sim_sources=header.get("sources"),
                             sim_fraction=cfg.sim_fraction)
    spec = FitSpec("verifier", model, make_loss(model.graphdef, cfg), tr, make_batcher(cfg, c.horizon),
                   _evaluator(model.graphdef, val, sim_val, cfg.sim_label_clip), meta)
    hist = fit(spec, cfg.optim, cfg.out, resume=cfg.resume, stop_at=cfg.stop_at, overwrite=cfg.overwrite)
    summary = {"model": "verifier", "train_loss": hist["train_loss"][-1][1], **hist["final"],
               "wall_s": hist["wall_s"], "steps_per_s": hist["steps_per_s"], "train_episodes": len(train_eps),
               "val_episodes": len(val_eps)}
    common.write_summary(cfg.out, summary)
    return summary


def _initial_weights(source: str, c: VerifierConfig):
    """The verifier of `source` (see VerifierTrainConfig.init_from), checked to have the
    architecture of `c` (everything but the input normalisation, which it brings)."""
    from tapjax import pretrained

    path = pathlib.Path(source)
    if source in pretrained.SETS:
        model = pretrained.load(source).tap.verifier
    elif path.is_file():
        model, _ = pretrained.load_file(path)
    elif checkpoint.latest_step(path) is not None:
        model, _ = checkpoint.load_model(path)
    else:
        raise FileNotFoundError(f"init_from: {source} is neither a shipped set ({sorted(pretrained.SETS)}), a model "
                                f"file nor a checkpoint folder")
    def strip(x):
        if not hasattr(getattr(x, "backbone", None), "obs_mean"):
            return x
        return dataclasses.replace(x, backbone=dataclasses.replace(x.backbone, obs_mean=None, obs_std=None))

    if not isinstance(model.config, VerifierConfig) or strip(model.config) != strip(c):
        raise ValueError(f"init_from: {source} holds {model.config}, not the configured verifier {strip(c)}")
    return model


def _sim_split(cfg: VerifierTrainConfig, c: VerifierConfig):
    """The label file's train and held-out states (arrays on device), checked against the suite of
    the demonstrations and the verifier's spaces."""
    robot = robot_type(cfg.data)
    if robot != sim_labels_lib.ROBOT_TYPE:
        raise ValueError(f"labels 'sim': the demonstrations {cfg.data} were not recorded by the simulator that "
                         f"labels candidates (robot type {robot!r}, not {sim_labels_lib.ROBOT_TYPE!r}): sim labels "
                         f"need tapjax's tabletop suite to replay states; use labels 'demo' for this dataset")
    d = sim_labels_lib.load(cfg.sim_labels, obs_dim=c.obs_dim, action_dim=c.action_dim, encoder=c.backbone.encoder)
    if d["header"].get("suite") != sim_labels_lib.SUITE:
        raise ValueError(f"{cfg.sim_labels}: labelled by {d['header'].get('suite')!r}, not {sim_labels_lib.SUITE!r}")
    if d["candidates"].shape[2] != c.horizon:
        raise ValueError(f"{cfg.sim_labels}: chunks of {d['candidates'].shape[2]} steps, the verifier reads "
                         f"{c.horizon}")
    s = d["labels"].shape[0]
    order = np.random.default_rng(cfg.split_seed).permutation(s)
    n_val = 0 if cfg.sim_val_fraction == 0 else max(1, int(round(cfg.sim_val_fraction * s)))
    if n_val >= s:
        raise ValueError(f"{cfg.sim_labels}: {s} labelled state(s) cannot give both a train and a held-out split")
    keep = ("obs", "instruction", "candidates", "labels")
    pick = lambda idx: {f: jnp.asarray(d[f][np.sort(idx)], jnp.float32) for f in keep}  # noqa: E731
    val = pick(order[:n_val]) if n_val else pick(order[:1])
    return pick(order[n_val:]), val, d["header"]
