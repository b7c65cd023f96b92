"""Verifier training data labelled in simulation: candidates from states the base policy visits,
each labelled by its measured effect on the expert's remaining work (`tapjax.envs.progress_labels`).

    python -m train.sim_labels --models tabletop --out runs/sim_labels.npz      # the shipped models
    python -m train.verifier default --labels sim --sim-labels runs/sim_labels.npz ...

For each state:
  1. the base policy runs closed loop (protocol `hi3`, seen instructions) on a training task (a
     scene prepared for it) or a training chain (`chains.TRAIN_SEED`: never an evaluation chain)
     and stops after a random number of control steps (`tapjax.rollout.make_rollout`'s `stop_at`);
  2. TapSampling's pool is drawn there (`tapjax.sample_and_select`: N policy chunks, M posterior
     samples), and the noise-free expert's own next chunk is added (C = N + M + 1 candidates);
  3. each candidate runs open loop for its H steps in a copy of the state, then the expert to the end:
     label = (T_rem(s) - T_rem(s')) / T, with T the expert's steps from the subtask's start state.

Every state's C copies run as one batch. The file (`save` / `load`) holds, per state S and
candidate C: obs (S, O), instruction (S, E), candidates (S, C, H, A), labels (S, C), the step counts
behind them (t_rem (S,), t_after (S, C), t_task (S,)), the demonstration verifier's scores (S, C),
what drew each candidate (`sources`), the state's task and origin, and a header (the suite, the
models, the command's config) that the trainer checks against its data.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from tapjax import files, pretrained, rollout, verifier as verifier_lib
from tapjax.config import SamplerConfig
from tapjax.data import lerobot
from tapjax.envs import chains, progress_labels, tasks
from tapjax.envs.tabletop import Tabletop, TabletopChain, TabletopConfig
from tapjax.inference import make_sample_and_select
from tapjax.policies import policy_fn

SUITE = "tapjax-tabletop"  # what a label file's header names as its simulator
ROBOT_TYPE = lerobot.ROBOT_TYPE  # the robot type of the suite's demonstrations (train.collect)
FIELDS = ("obs", "instruction", "candidates", "labels", "t_rem", "t_after", "t_task", "demo_scores", "task",
          "from_chain")


@dataclasses.dataclass(frozen=True)
class SimLabelConfig:
    models: str = "tabletop"  # a shipped set (tapjax.pretrained.SETS) or a folder: a train.all root or exports
    policy: str = "flow"  # the base policy whose states are visited and whose chunks are candidates
    out: pathlib.Path = pathlib.Path("runs/sim_labels.npz")  # the label file (.npz) to write
    task_states: int = 256  # states from single training tasks
    chain_states: int = 256  # states from training chains
    batch: int = 64  # states per generation call (x C candidate copies in the labelling batch); counts round up to it
    num_policy: int = 4  # N policy chunks per state
    num_samples: int = 8  # M Action-VAE posterior samples per state (the expert's chunk is added)
    max_visit: int = 160  # single-task states stop after a step count uniform in [0, max_visit)
    max_visit_chain: int = 480  # chain states likewise (a chain's later subtasks start wherever it is)
    cap: int | None = None  # the expert's step budget of each measurement (None: the episode limit)
    max_steps: int | None = None  # control steps per (sub)task (None: the suite's); small for tests
    seed: int = 0  # PRNG seed of the visited states (tasks, chains, scenes, stop steps) and the candidates

    def __post_init__(self):
        for f in ("task_states", "chain_states", "num_samples", "max_visit", "max_visit_chain"):
            if getattr(self, f) < 0:
                raise ValueError(f"SimLabelConfig.{f}: expected >= 0, got {getattr(self, f)}")
        for f in ("batch", "num_policy"):
            if getattr(self, f) < 1:
                raise ValueError(f"SimLabelConfig.{f}: expected >= 1, got {getattr(self, f)}")
        if self.task_states + self.chain_states == 0:
            raise ValueError("SimLabelConfig: no states to label (task_states and chain_states are both 0)")
        if self.cap is not None and self.cap < 1:
            raise ValueError(f"SimLabelConfig.cap: expected None or >= 1, got {self.cap}")
        if self.policy not in ("flow", "token"):
            raise ValueError(f"SimLabelConfig.policy: expected 'flow' or 'token', got {self.policy!r}")


def _envs(cfg: SimLabelConfig):
    over = {} if cfg.max_steps is None else {"max_steps": cfg.max_steps}
    conf = TabletopConfig(instructions="train", **over)
    return Tabletop(conf), TabletopChain(conf, num_chains=chains.NUM_EVAL_CHAINS, seed=chains.TRAIN_SEED)


def _labeller(env, cap: int, horizon: int):
    """One jitted function: (states, start states, candidates (B, C - 1, H, A)) -> the labels' parts."""
    ref = progress_labels.noise_free(env, max_steps=max(cap, env.max_steps))

    @jax.jit
    def label(states, starts, cands):
        t_rem, demo = progress_labels.remaining_steps(ref, states, cap, horizon)
        t_task, _ = progress_labels.remaining_steps(ref, starts, cap, horizon)
        allc = jnp.concatenate([cands, demo[:, None].astype(cands.dtype)], axis=1)
        t_after = progress_labels.steps_after_chunks(ref, states, allc, cap)
        return allc, t_rem, t_after, t_task, progress_labels.progress_labels(t_rem, t_after, t_task)

    return label


def generate(cfg: SimLabelConfig, models: pretrained.Pretrained | None = None) -> dict:
    """Generates, labels and saves the states of `cfg`; returns the file's arrays and header."""
    models = models or pretrained.load_models(cfg.models, (cfg.policy,))
    pol = models.policies[cfg.policy]
    task_env, chain_env = _envs(cfg)
    h = pol.config.horizon
    cap = cfg.cap or task_env.max_steps
    sampler = SamplerConfig(num_policy=cfg.num_policy, num_samples=cfg.num_samples, sign_gripper=False,
                            gripper_dims=(-1,))
    pool = make_sample_and_select(sampler, policy_fn(pol.config))
    decide = rollout.policy_decider(pol.config)
    rng = np.random.default_rng(cfg.seed)
    parts: dict[str, list] = {f: [] for f in FIELDS}
    t0 = time.perf_counter()
    jobs = [(task_env, False, cfg.task_states, cfg.max_visit), (chain_env, True, cfg.chain_states, cfg.max_visit_chain)]
    total = sum(-(-n // cfg.batch) * cfg.batch for _, _, n, _ in jobs)
    with tqdm(total=total, desc="sim labels", unit="state") as bar:
        for env, from_chain, n, max_visit in jobs:
            if n == 0:
                continue
            run = rollout.make_rollout(env, decide, rollout.rollout_config(env, "hi3", chain=from_chain))
            label = _labeller(env, cap, h)
            for i0 in range(0, n, cfg.batch):  # every call the same shapes: one compile per piece
                b = cfg.batch
                arg = (rng.integers(0, env.num_chains, b) if from_chain else rng.integers(0, tasks.NUM_TASKS, b))
                stop = rng.integers(0, max(max_visit, 1), b)
                seeds = np.full(b, cfg.seed * 100_003 + i0 + (1 << 20 if from_chain else 0))
                ids = i0 + np.arange(b)
                last: list = []
                rec = rollout.run_batched(run, pol, arg, seeds, None, b, reset_ids=ids, stop_at=stop, last=last)
                states = jax.tree.map(lambda x: x[:b], last[0])
                # The subtask's start: the same rollout stopped where the current subtask began.
                sub = np.asarray(states.info["subtask"]) if from_chain else np.zeros(b, int)
                begun = np.array([rec.steps_at[j, :sub[j]].sum() for j in range(b)], np.int32)
                first: list = []
                rollout.run_batched(run, pol, arg, seeds, None, b, reset_ids=ids, stop_at=begun, last=first)
                starts = jax.tree.map(lambda x: x[:b], first[0])
                obs, ins = states.obs["state"], states.obs["instruction"]
                key = jax.random.fold_in(jax.random.key(cfg.seed), i0 + (1 << 20 if from_chain else 0))
                out = pool(models.tap, obs, ins, key, policy_params=pol)
                allc, t_rem, t_after, t_task, lab = label(states, starts, out.candidates)
                scores = verifier_lib.score(models.tap.verifier, obs, ins, allc)
                alive = ~np.asarray(states.done) & (np.asarray(t_task) < cap)
                for f, v in (("obs", obs), ("instruction", ins), ("candidates", allc), ("labels", lab),
                             ("t_rem", t_rem), ("t_after", t_after), ("t_task", t_task), ("demo_scores", scores),
                             ("task", states.info["task"]), ("from_chain", np.full(b, from_chain))):
                    parts[f].append(np.asarray(v)[alive])
                bar.update(b)
    data = {f: np.concatenate(v) for f, v in parts.items()}
    sources = ["policy"] * cfg.num_policy + ["posterior"] * cfg.num_samples + ["expert"]
    header = {"suite": SUITE, "obs_dim": int(task_env.obs_dim), "action_dim": int(task_env.action_dim),
              "horizon": int(h), "encoder": task_env.config.encoder, "sources": sources, "cap": int(cap),
              "max_steps": int(task_env.max_steps), "models": str(cfg.models), "policy": cfg.policy,
              "config": json.loads(json.dumps(dataclasses.asdict(cfg), default=str)),
              "states_visited": int(total), "states_kept": int(len(data["labels"])),
              "wall_s": time.perf_counter() - t0, "device": jax.devices()[0].device_kind}
    save(cfg.out, data, header)
    return {"header": header, **data}


def save(path, data: dict, header: dict) -> pathlib.Path:
    """Writes a label file (npz) atomically: the arrays of FIELDS and the JSON header."""
    path = pathlib.Path(path)
    missing = [f for f in FIELDS if f not in data]
    if missing:
        raise ValueError(f"sim labels: missing field(s) {missing}")
    path.parent.mkdir(parents=True, exist_ok=True)
    return files.write_npz(path, header, {f: data[f] for f in FIELDS})


def load(path, obs_dim: int | None = None, action_dim: int | None = None, encoder: str | None = None) -> dict:
    """A label file's arrays and "header", checked (and, where given, against the data the verifier
    trains on: the observation and action sizes and the instruction encoder). Clear errors name the file."""
    path = pathlib.Path(path)
    header, data = files.read_npz(path, "sim-label file", f"; make one with `python -m train.sim_labels --out {path}`")
    missing = [f for f in FIELDS if f not in data]
    if missing:
        raise ValueError(f"{path}: not a readable sim-label file (no {missing})")
    s, c = data["labels"].shape if data["labels"].ndim == 2 else (None, None)
    if s is None or data["candidates"].shape[:2] != (s, c) or data["obs"].shape[0] != s:
        raise ValueError(f"{path}: inconsistent shapes: obs {data['obs'].shape}, candidates "
                         f"{data['candidates'].shape}, labels {data['labels'].shape}")
    if s == 0:
        raise ValueError(f"{path}: holds no labelled state")
    for name, want, got in (("observation", obs_dim, data["obs"].shape[1]),
                            ("action", action_dim, data["candidates"].shape[-1])):
        if want is not None and want != got:
            raise ValueError(f"{path}: its states have {name} size {got}, the verifier's data {want}: the labels "
                             f"come from another suite or action space")
    if encoder is not None and header.get("encoder") != encoder:
        raise ValueError(f"{path}: instructions embedded by {header.get('encoder')!r}, the verifier reads {encoder!r}")
    for f in ("obs", "instruction", "candidates", "labels"):
        if not np.all(np.isfinite(data[f])):
            raise ValueError(f"{path}: non-finite values in {f!r}")
    return {"header": header, **data}
