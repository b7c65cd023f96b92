"""The training loop every trainer shares: Optax optimizer, jitted multi-step updates, data
parallelism over all visible devices, Orbax checkpoints with exact resume, JSONL metrics and a plot.

    history = fit(FitSpec(...), optim, out_dir, resume=False)

Step t uses the key fold_in(base_key, t), so a resumed run draws the same batches and noise as an
uninterrupted one. The data arrays live on the device(s), replicated; each step draws its batch on
device and constrains it to be split over the devices along a "data" mesh axis (one device:
unchanged).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import pathlib
import shutil
import time
import warnings
from typing import Any, Callable, Literal

import jax
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from tqdm import tqdm

from tapjax import checkpoint, distributed, files
from tapjax.training.state import init_train_state, make_update


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    steps: int = 20_000  # optimizer steps in all (a multiple of steps_per_call)
    batch_size: int = 64  # examples per step (split over the devices)
    lr: float = 1e-4  # AdamW's peak learning rate (reached after the warm-up)
    schedule: Literal["linear", "cosine", "constant"] = "linear"  # decay to end_lr_fraction * lr
    warmup_steps: int = 0  # steps of linear warm-up from 0 to lr (0: none)
    end_lr_fraction: float = 0.0  # the final learning rate, as a fraction of lr
    weight_decay: float = 0.01  # AdamW's decoupled weight decay
    grad_clip: float = 1.0  # clip of the global gradient norm
    ema_decay: float | None = 0.999  # None: no EMA
    steps_per_call: int = 50  # update steps per jitted call (lax.scan)
    eval_every: int = 1000  # steps between held-out evaluations (a multiple of steps_per_call)
    checkpoint_every: int = 2000  # steps between checkpoints (a multiple of steps_per_call)
    keep_checkpoints: int = 2  # checkpoints kept on disk (the newest; older ones deleted)
    seed: int = 0  # PRNG seed of the initial weights, the batches and the loss noise

    def __post_init__(self):
        n = "OptimConfig"
        for f in ("steps", "batch_size", "steps_per_call", "eval_every", "checkpoint_every", "keep_checkpoints"):
            v = getattr(self, f)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"{n}.{f}: expected a positive int, got {v!r}")
        for f in ("eval_every", "checkpoint_every", "steps"):
            if getattr(self, f) % self.steps_per_call:
                raise ValueError(f"{n}.{f}: expected a multiple of steps_per_call={self.steps_per_call}, "
                                 f"got {getattr(self, f)}")
        if not (self.lr > 0 and np.isfinite(self.lr)):
            raise ValueError(f"{n}.lr: expected a finite number > 0, got {self.lr!r}")
        if self.schedule not in ("linear", "cosine", "constant"):
            raise ValueError(f"{n}.schedule: expected 'linear', 'cosine' or 'constant', got {self.schedule!r}")
        if not 0 <= self.warmup_steps < self.steps:
            raise ValueError(f"{n}.warmup_steps: expected an int in [0, steps={self.steps}), got {self.warmup_steps}")
        if not 0 <= self.end_lr_fraction <= 1:
            raise ValueError(f"{n}.end_lr_fraction: expected a fraction in [0, 1], got {self.end_lr_fraction!r}")
        if self.weight_decay < 0 or self.grad_clip <= 0:
            raise ValueError(f"{n}: weight_decay must be >= 0 and grad_clip > 0, got {self.weight_decay}, "
                             f"{self.grad_clip}")
        if self.ema_decay is not None and not 0 < self.ema_decay < 1:
            raise ValueError(f"{n}.ema_decay: expected None or a decay in (0, 1), got {self.ema_decay!r}")


def schedule(c: OptimConfig) -> optax.Schedule:
    decay_steps = c.steps - c.warmup_steps
    end = c.lr * c.end_lr_fraction
    if c.schedule == "linear":
        main = optax.linear_schedule(c.lr, end, decay_steps)
    elif c.schedule == "cosine":
        main = optax.cosine_decay_schedule(c.lr, decay_steps, alpha=c.end_lr_fraction)
    else:
        main = optax.constant_schedule(c.lr)
    if c.warmup_steps == 0:
        return main
    return optax.join_schedules([optax.linear_schedule(0.0, c.lr, c.warmup_steps), main], [c.warmup_steps])


def make_optimizer(c: OptimConfig) -> optax.GradientTransformation:
    """AdamW on the schedule, after clipping the global gradient norm."""
    return optax.chain(optax.clip_by_global_norm(c.grad_clip), optax.adamw(schedule(c), weight_decay=c.weight_decay))


@dataclasses.dataclass(frozen=True)
class FitSpec:
    """What one trainer hands the loop.

    name: for logs. model: the freshly initialised tapjax Model (its params are the start).
    loss: loss(params, batch, key) -> (scalar, aux). data: a pytree of arrays (train split).
    make_batch: make_batch(data, key, batch_size) -> batch (a pytree with leading axis batch_size),
      traced inside the update. evaluate: evaluate(params) -> {name: float} on held-out data (host side).
    meta: JSON-able, saved with every checkpoint; resuming requires it to be equal.
    """

    name: str
    model: Any
    loss: Callable
    data: Any
    make_batch: Callable
    evaluate: Callable[[Any], dict]
    meta: dict


def uniform_batch(data, key, batch_size):
    """Rows drawn uniformly with replacement from every array of `data` (same rows for all)."""
    n = jax.tree.leaves(data)[0].shape[0]
    idx = jax.random.randint(key, (batch_size,), 0, n)
    return jax.tree.map(lambda x: x[idx], data)


def check_out_dir(out: pathlib.Path) -> None:
    """Creates `out` and checks that it can be written, before any training starts."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-probe.{os.getpid()}"  # one per process: a multi-process run probes at once
        probe.write_text("ok")
        probe.unlink()
    except OSError as e:
        raise ValueError(f"out: cannot write to {out}: {e.strerror or e}") from e


def _mesh() -> Mesh:
    """The "data" mesh over every device of every process (`tapjax.distributed`)."""
    return Mesh(np.array(jax.devices()), ("data",))


def read_metrics_rows(metrics_file: pathlib.Path) -> list[dict]:
    """The rows of metrics.jsonl; a truncated last line (a crash mid-write) is skipped with a
    warning, a damaged line elsewhere is an error naming it."""
    lines = metrics_file.read_text().splitlines() if metrics_file.exists() else []
    rows = []
    for i, ln in enumerate(lines):
        if not ln.strip():
            continue
        try:
            rows.append(json.loads(ln))
        except json.JSONDecodeError as e:
            if i == len(lines) - 1:
                warnings.warn(f"{metrics_file}: skipping a truncated last line ({e}); the checkpoint is intact",
                              stacklevel=2)
                continue
            raise ValueError(f"{metrics_file}: line {i + 1} is not JSON ({e}); fix or remove that line") from e
    return rows


def fit(spec: FitSpec, optim: OptimConfig, out: str | os.PathLike, resume: bool = False,
        progress: bool = True, stop_at: int | None = None, overwrite: bool = False) -> dict:
    """Trains, evaluates every `eval_every` steps, checkpoints every `checkpoint_every` and at the end.

    `stop_at` (a multiple of steps_per_call) ends the run early after a checkpoint at that step, as
    if it had been interrupted there (the schedule still spans optim.steps); `--resume` continues
    from the newest intact step (a damaged newer one is skipped, with a warning). A folder that
    already holds checkpoints is refused unless `resume` or `overwrite` (which deletes that run).
    Resuming requires the same model, trainer and optimizer configs and the same data (`meta["data"]`,
    a fingerprint of the dataset's files). A step whose evaluation is not finite is not saved.

    Returns {"train_loss": [(step, loss)], "eval": [(step, {...})], "wall_s", "steps_per_s",
    "final": {...}, "params": final params, "ema": EMA params or None}.
    """
    out = pathlib.Path(out)
    check_out_dir(out)
    ckpt_dir = out / "checkpoints"
    mesh = _mesh()
    ndev = mesh.devices.size
    primary = distributed.is_primary()  # in a multi-process run process 0 writes the files
    if optim.batch_size % ndev:
        raise ValueError(f"OptimConfig.batch_size: {optim.batch_size} does not split over {ndev} devices")
    optimizer = make_optimizer(optim)
    update = make_update(spec.loss, optimizer, optim.ema_decay)
    replicated = NamedSharding(mesh, P())
    split = NamedSharding(mesh, P("data"))
    meta = dict(spec.meta, optim=dataclasses.asdict(optim),
                extra=dict(spec.meta.get("extra", {}), has_ema=optim.ema_decay is not None))
    base_key = jax.random.key(optim.seed)
    state = init_train_state(spec.model.params, optimizer, ema=optim.ema_decay is not None)
    metrics_file = out / "metrics.jsonl"
    existing = checkpoint.steps(ckpt_dir)
    if resume and overwrite:
        raise ValueError("resume and overwrite: pass one of them, not both")
    if resume:
        if not existing:
            raise FileNotFoundError(f"resume: no checkpoint under {ckpt_dir}")
        step0 = checkpoint.latest_intact_step(ckpt_dir)
        if step0 is None:
            raise checkpoint.CheckpointError(f"resume: every step under {ckpt_dir} ({existing}) is damaged or "
                                             f"incomplete; start again with --overwrite")
        if step0 != existing[0]:
            print(f"resume: step {existing[0]} under {ckpt_dir} is damaged; resuming from step {step0}", flush=True)
        saved = checkpoint.read_meta(ckpt_dir, step0)
        want = json.loads(json.dumps(meta, default=str))
        keys = ("model_config", "train_config", "optim", "data")
        diff = checkpoint.config_diff({k: saved.get(k) for k in keys}, {k: want.get(k) for k in keys})
        if diff:
            raise ValueError(f"resume: the checkpoint in {ckpt_dir} was written with another config or data: "
                             + "; ".join(diff))
        state, base_key, _ = checkpoint.restore(ckpt_dir, state, step0)
        rows = [r for r in read_metrics_rows(metrics_file) if r["step"] <= int(state.step)]
        if primary:
            files.write_text(metrics_file, "".join(json.dumps(r) + "\n" for r in rows))
    else:
        if existing and not overwrite:
            raise ValueError(f"out: {out} already holds a run (checkpoint steps {existing}); pass --resume to "
                             f"continue it or --overwrite to replace it")
        if primary:
            if existing:
                shutil.rmtree(ckpt_dir)
            files.write_text(metrics_file, "")
    distributed.barrier("tapjax.fit.start")  # process 0 has cleared the folder the others' Orbax reads
    # The key is placed like the state: a restored key is committed to one device, a fresh one is
    # not, and the two would compile the step program twice (a resumed run would miss the cache).
    state, base_key = distributed.put((state, base_key), replicated)
    data = distributed.put(spec.data, replicated)

    def one(data, base_key, state, _):
        key = jax.random.fold_in(base_key, state.step)
        k_batch, k_loss = jax.random.split(key)
        batch = spec.make_batch(data, k_batch, optim.batch_size)
        batch = jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, split), batch)
        state, (loss, _) = update(state, batch, k_loss)
        return state, loss

    # Data and key are arguments (not closed-over constants baked into the executable); the state is donated.
    def train_steps(s, d, k):  # named: compile logs say jit(train_steps)
        return jax.lax.scan(functools.partial(one, d, k), s, None, length=optim.steps_per_call)

    run = jax.jit(train_steps, donate_argnums=0)
    start = int(state.step)
    history = {"train_loss": [], "eval": []}
    if resume:  # the resumed run's history so far, so the summary covers the whole run
        history["train_loss"] = [(r["step"], r["loss"]) for r in rows]
        history["eval"] = [(r["step"], r["eval"]) for r in rows if "eval" in r]
    t0, trained = time.perf_counter(), 0
    bar = tqdm(total=optim.steps, initial=start, desc=spec.name, unit="step", disable=not progress)
    board = _tensorboard(out) if primary else None
    with metrics_file.open("a") if primary else open(os.devnull, "w") as log:
        end = optim.steps if stop_at is None else min(stop_at, optim.steps)
        while int(state.step) < end:
            state, losses = run(state, data, base_key)
            losses = np.asarray(losses)
            if not np.all(np.isfinite(losses)):
                raise FloatingPointError(f"{spec.name}: the loss became non-finite at step ~{int(state.step)}")
            step = int(state.step)
            trained += optim.steps_per_call
            bar.update(optim.steps_per_call)
            bar.set_postfix(loss=f"{losses.mean():.4g}")
            row = {"step": step, "loss": float(losses.mean()), "lr": float(schedule(optim)(step - 1)),
                   "time_s": time.perf_counter() - t0}
            history["train_loss"].append((step, row["loss"]))
            if step % optim.eval_every == 0 or step == end:
                ev = spec.evaluate(state.ema if state.ema is not None else state.params)
                bad = [k for k, v in ev.items() if isinstance(v, float) and not np.isfinite(v)]
                if bad:
                    raise FloatingPointError(f"{spec.name}: the evaluation at step {step} is not finite ({bad}); "
                                             f"not saving this step (the last saved one is intact)")
                row["eval"] = ev
                history["eval"].append((step, ev))
            log.write(json.dumps(row) + "\n")
            log.flush()
            if board is not None:
                board.add_scalar("train/loss", row["loss"], step)
                for k, v in row.get("eval", {}).items():
                    board.add_scalar(f"eval/{k}", v, step)
            if step % optim.checkpoint_every == 0 or step == end:
                checkpoint.save(ckpt_dir, step, state, base_key, meta, keep=optim.keep_checkpoints)
    bar.close()
    if board is not None:
        board.close()
    wall = time.perf_counter() - t0
    history.update(wall_s=wall, steps_per_s=trained / wall if wall > 0 else 0.0,
                   final=history["eval"][-1][1] if history["eval"] else {}, params=state.params, ema=state.ema,
                   step=int(state.step))
    if primary:
        plot_losses(metrics_file, out / "loss.png", spec.name)
    return history


def _tensorboard(out: pathlib.Path):
    """A TensorBoard writer beside the metrics when tensorboardX is installed, else None."""
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(out / "tensorboard"))


def read_metrics(path: pathlib.Path) -> list[dict]:
    return read_metrics_rows(pathlib.Path(path))


def plot_losses(metrics_file: pathlib.Path, png: pathlib.Path, title: str) -> None:
    """Train loss and every scalar eval metric against step, one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(metrics_file)
    if not rows:
        return
    evals = [(r["step"], r["eval"]) for r in rows if "eval" in r]
    names = sorted({k for _, e in evals for k, v in e.items() if isinstance(v, (int, float))})
    fig, axes = plt.subplots(1, 1 + bool(names), figsize=(5 + 5 * bool(names), 3.6), squeeze=False)
    ax = axes[0, 0]
    ax.plot([r["step"] for r in rows], [r["loss"] for r in rows], lw=1)
    ax.set(xlabel="step", ylabel="train loss", title=title)
    ax.set_yscale("log" if min(r["loss"] for r in rows) > 0 else "linear")
    if names:
        ax = axes[0, 1]
        for n in names:
            ax.plot([s for s, _ in evals], [e.get(n, np.nan) for _, e in evals], marker="o", ms=3, label=n)
        ax.set(xlabel="step", title="held-out")
        ax.legend(fontsize=7)
    fig.tight_layout()
    files.write_figure(png, fig)
