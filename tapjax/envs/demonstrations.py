"""Rolls out the scripted experts of the tabletop suite, many environments at once, and writes the
episodes as a LeRobot v3.0 dataset.

    python -m train.collect --out runs/demos --episodes-per-task 8          # small, CPU
    python -m train.collect --out runs/demos --episodes-per-task 200 --batch 4096   # GPU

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
from tapjax.envs import scene
from tapjax.envs.tabletop import expert_rollout


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    out: pathlib.Path = pathlib.Path("runs/demos")
    episodes_per_task: int = 8
    batch: int = 168  # environments per rollout call
    seed: int = 0
    expert_noise: float = 0.05
    dart: float = 0.0  # DART: executed motion = expert + correlated noise of scale U(0, dart) per episode
    dart_rho: float = 0.9
    max_steps: int = 240
    keep_failures: bool = False


def make_rollout(env, dart: float = 0.0, dart_rho: float = 0.9):
    """A jitted expert rollout for B environments: (keys (B,), tasks (B,)) -> per-step arrays."""

    @jax.jit
    def rollout(keys, task_ids):
        last, (obs, act, was_done) = expert_rollout(env, keys, task_ids, env.max_steps, dart, dart_rho)
        return obs, act, was_done, last.success, last.info["steps"], last.info["paraphrase"]

    return rollout


def collect(cfg: CollectConfig) -> tuple[list[Episode], dict[str, float]]:
    env = envs.make("tabletop", max_steps=cfg.max_steps, expert_noise=cfg.expert_noise)
    rollout = make_rollout(env, cfg.dart, cfg.dart_rho)
    n_tasks = len(env.tasks)
    task_ids = np.repeat(np.arange(n_tasks), cfg.episodes_per_task)
    keys = jax.random.split(jax.random.key(cfg.seed), len(task_ids))
    episodes, wins = [], np.zeros(n_tasks)
    for lo in tqdm(range(0, len(task_ids), cfg.batch), desc="collect", unit="batch"):
        ids = task_ids[lo : lo + cfg.batch]
        rows = np.resize(np.arange(lo, lo + len(ids)), cfg.batch)  # a short last batch repeats rows: one shape
        k, t = keys[rows], jnp.asarray(task_ids[rows], jnp.int32)
        obs, act, was_done, success, steps, para = map(np.asarray, rollout(k, t))
        for b in range(len(ids)):
            n = int(steps[b])
            ok = bool(success[b])
            wins[ids[b]] += ok
            if ok or cfg.keep_failures:
                episodes.append(Episode(act[:n, b].astype(np.float32), obs[:n, b].astype(np.float32),
                                        env.instruction_text(ids[b], para[b]), ok, int(ids[b])))
    rates = {name: float(wins[i] / cfg.episodes_per_task) for i, name in enumerate(env.tasks)}
    return episodes, rates


def write(cfg: CollectConfig) -> tuple[dict[str, float], int]:
    """Collects and writes the dataset; returns (expert success per task, episodes written)."""
    if cfg.episodes_per_task < 1 or cfg.batch < 1:
        raise ValueError(f"episodes_per_task and batch must be >= 1, got {cfg.episodes_per_task}, {cfg.batch}")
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
