"""The closed-loop summaries the trainers and experiments print."""

from __future__ import annotations

from typing import Any

import numpy as np

from tapjax.envs import chains
from tapjax.rollout.batching import run_batched
from tapjax.rollout.make import make_rollout
from tapjax.rollout.schedule import rollout_config


def single_task_success(env, decide, params, episodes_per_task: int, protocol: str = "hi3", execute: int = 5,
                        seed: int = 0, knobs=None) -> dict[str, float]:
    """Success rate of every task over `episodes_per_task` episodes (env: a "tabletop" environment)."""
    ids = np.repeat(np.arange(len(env.tasks)), episodes_per_task)
    run = make_rollout(env, decide, rollout_config(env, protocol, execute, chain=False))
    rec = run_batched(run, params, ids, np.full(len(ids), seed), knobs, batch=len(ids))
    ok = rec.success.reshape(len(env.tasks), episodes_per_task)
    return {name: float(ok[i].mean()) for i, name in enumerate(env.tasks)}


def chain_lengths(env, decide, params, num_chains: int, protocol: str = "hi3", execute: int = 5, seed: int = 0,
                  first: int = 0, knobs=None) -> np.ndarray:
    """Subtasks completed (0..5) on evaluation chains first .. first + num_chains - 1 (env: "tabletop-chain")."""
    run = make_rollout(env, decide, rollout_config(env, protocol, execute, chain=True))
    rec = run_batched(run, params, np.arange(first, first + num_chains), np.full(num_chains, seed), knobs,
                      batch=num_chains)
    return rec.completed


def chain_summary(completed: np.ndarray) -> dict[str, Any]:
    return {"chains": int(len(completed)), "avg_len": float(completed.mean()),
            "success_at": [float((completed >= i).mean()) for i in range(1, chains.CHAIN_LENGTH + 1)]}
