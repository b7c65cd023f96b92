"""Rolls out the scripted experts of the tabletop suite, many environments at once, and writes the
episodes as a LeRobot v3.0 dataset.

    python -m train.collect --out runs/demos --episodes-per-task 8          # small, CPU
    python -m train.collect --out runs/demos --episodes-per-task 200 --chains 1000 --batch 4096   # GPU

Two sources, one episode per (sub)task: single-task episodes from scenes prepared for their task,
and (`chains` > 0) the subtasks of five-task training chains (chains.TRAIN_SEED: scenes and task
orders disjoint from the evaluation set), which start wherever the previous subtask left the scene,
a block in hand or the arm at the drawer: the states a policy meets in the evaluation chains.

Only successful episodes are kept unless --keep-failures; each episode's success flag is recorded.
Prints the expert's measured success rate per task.
"""

from __future__ import annotations

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

import tapjax.envs as envs
from tapjax.data import Episode, write_lerobot
from tapjax.envs import chains as chain_sets, scene, tasks
from tapjax.envs.tabletop import TabletopChain, TabletopConfig, check_dart_bursts, expert_rollout


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    out: pathlib.Path = pathlib.Path("runs/demos")  # the LeRobot v3.0 dataset folder to write
    episodes_per_task: int = 8  # single-task episodes attempted per task (0: chains only)
    batch: int = 168  # environments per rollout call
    seed: int = 0  # PRNG seed of the scenes and of the expert's and DART noise
    expert_noise: float = 0.05  # std of the Gaussian noise on the expert's motion commands (in the recorded action)
    dart: float = 0.0  # DART: executed motion = expert + correlated noise of scale U(0, dart) per episode
    dart_rho: float = 0.9  # DART noise's AR(1) correlation from step to step, in [0, 1)
    dart_on: int = 5  # the noise comes in bursts of this many steps (0: on every step) ... (see expert_rollout)
    dart_off: int = 20  # ... separated by this many clean steps; chunks spanning a burst are not policy targets
    max_steps: int = 240  # control steps per (sub)task
    keep_failures: bool = False  # also write failed episodes (their success flag recorded); default: successes only
    chains: int = 0  # five-task training chains whose subtasks are recorded too (0: single tasks only)
    min_steps: int = 16  # shorter episodes are dropped (a subtask that the previous one had all but done)

    def __post_init__(self):
        if self.episodes_per_task < 0 or self.chains < 0 or self.batch < 1:
            raise ValueError(f"CollectConfig: episodes_per_task and chains must be >= 0 and batch >= 1, got "
                             f"{self.episodes_per_task}, {self.chains}, {self.batch}")
        if self.episodes_per_task + self.chains == 0:
            raise ValueError("CollectConfig: nothing to collect (episodes_per_task and chains are both 0)")
        check_dart_bursts(self.dart_on, self.dart_off)


def make_rollout(env, dart: float = 0.0, dart_rho: float = 0.9, steps: int | None = None, dart_on: int = 5,
                 dart_off: int = 20):
    """A jitted expert rollout for B environments: (keys (B,), tasks or chain indices (B,)) ->
    (per-step record of `expert_rollout`, subtasks completed at the end (B,))."""

    @jax.jit
    def rollout(keys, task_arg):
        last, traj = expert_rollout(env, keys, task_arg, steps or env.max_steps, dart, dart_rho, dart_on, dart_off)
        return traj, last.metrics["completed"]

    return rollout


def segments(traj: dict, completed: np.ndarray, b: int, keep_failures: bool = False):
    """The (sub)task episodes of environment b: (rows of traj, task, paraphrase, success) for every
    subtask k it completed (and the one it failed, with keep_failures). Subtask k's rows are the
    steps taken while k subtasks were done and the episode was not over."""
    done_pre, count = traj["done"][:, b], traj["completed"][:, b]
    last = int(completed[b]) + (1 if keep_failures else 0)
    for k in range(last):
        rows = np.flatnonzero((count == k) & ~done_pre)
        if len(rows):
            yield rows, int(traj["task"][rows[0], b]), int(traj["paraphrase"][rows[0], b]), k < int(completed[b])


def _run(env, rollout, task_arg: np.ndarray, keys, cfg: CollectConfig, desc: str):
    """Rolls out every row of task_arg in batches; returns (episodes, attempts per task, successes per task)."""
    n_tasks = len(env.tasks)
    batch = min(cfg.batch, len(task_arg))
    episodes, tries, wins = [], np.zeros(n_tasks), np.zeros(n_tasks)
    for lo in tqdm(range(0, len(task_arg), batch), desc=desc, unit="batch"):
        n = min(batch, len(task_arg) - lo)
        rows = np.resize(np.arange(lo, lo + n), batch)  # a short last batch repeats rows: one shape
        traj, completed = rollout(keys[rows], jnp.asarray(task_arg[rows], jnp.int32))
        traj, completed = jax.tree.map(np.asarray, traj), np.asarray(completed)
        for b in range(n):
            for r, task, para, ok in segments(traj, completed, b, keep_failures=True):
                if len(r) < cfg.min_steps:
                    continue
                tries[task] += 1
                wins[task] += ok
                if ok or cfg.keep_failures:
                    episodes.append(Episode(traj["action"][r, b].astype(np.float32),
                                            traj["state"][r, b].astype(np.float32),
                                            env.instruction_text(task, para), ok, task,
                                            traj["perturbed"][r, b].astype(bool)))
    return episodes, tries, wins


def collect(cfg: CollectConfig) -> tuple[list[Episode], dict[str, float]]:
    """Single-task episodes, then (cfg.chains > 0) the subtasks of training chains. Returns (episodes,
    the expert's success rate per task over both sources)."""
    over = dict(max_steps=cfg.max_steps, expert_noise=cfg.expert_noise)
    n_tasks = len(tasks.TASKS)
    episodes, tries, wins = [], np.zeros(n_tasks), np.zeros(n_tasks)
    key_tasks = jax.random.key(cfg.seed)
    key_chains = jax.random.fold_in(key_tasks, 1 << 20)
    if cfg.episodes_per_task:
        env = envs.make("tabletop", **over)
        task_ids = np.repeat(np.arange(n_tasks), cfg.episodes_per_task)
        got = _run(env, make_rollout(env, cfg.dart, cfg.dart_rho, dart_on=cfg.dart_on, dart_off=cfg.dart_off), task_ids,
                   jax.random.split(key_tasks, len(task_ids)), cfg, "collect tasks")
        episodes, tries, wins = got[0], tries + got[1], wins + got[2]
    if cfg.chains:
        env = TabletopChain(TabletopConfig(**over), num_chains=cfg.chains, seed=chain_sets.TRAIN_SEED)
        rollout = make_rollout(env, cfg.dart, cfg.dart_rho, chain_sets.CHAIN_LENGTH * cfg.max_steps,
                               dart_on=cfg.dart_on, dart_off=cfg.dart_off)
        got = _run(env, rollout, np.arange(cfg.chains), jax.random.split(key_chains, cfg.chains), cfg,
                   "collect chains")
        episodes, tries, wins = episodes + got[0], tries + got[1], wins + got[2]
        print(f"training chains: {int(got[2].sum())} subtasks done of {cfg.chains * chain_sets.CHAIN_LENGTH} "
              f"(avg len {got[2].sum() / cfg.chains:.2f})")
    rates = {name: float(wins[i] / max(tries[i], 1)) for i, name in enumerate(tasks.TASKS)}
    return episodes, rates


def write(cfg: CollectConfig) -> tuple[dict[str, float], int]:
    """Collects and writes the dataset; returns (expert success per task, episodes written)."""
    episodes, rates = collect(cfg)
    for name, r in rates.items():
        print(f"{name:32s} expert success {r:6.1%}")
    print(f"mean expert success {np.mean(list(rates.values())):.1%}; writing {len(episodes)} episodes")
    if not episodes:
        raise RuntimeError("collect: no successful episode to write")
    env_fps = 1.0 / (scene.mj_model().opt.timestep * envs.TabletopConfig().substeps)
    write_lerobot(cfg.out, episodes, fps=env_fps)
    print(f"wrote {cfg.out}")
    return rates, len(episodes)
