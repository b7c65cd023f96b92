"""The execution protocol: which steps of a cycle decide, and what each step executes.

  "hi3" (the authors' `rollout_hi3`, the headline protocol): cycles of 12 steps, decisions at
      steps 0, 1, 2 on the then-current observation, so steps 2-9 average three chunks, step 10 two
      and step 11 one (chunks of 10).
  "chunk": decide, run the first `execute` actions of the chunk, decide again.

The action run at step t of a cycle is the mean of what the cycle's chunks so far planned for t
(chunk j, decided at step d_j, plans t at index t - d_j), with the gripper dims then set to their
sign by `tapjax.selection.binarize` (the one place that rule lives).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import jax
import jax.numpy as jnp

from tapjax.envs import chains
from tapjax.selection import binarize

PROTOCOLS = ("hi3", "chunk")
LOOPS = ("auto", "device", "host")


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    protocol: str = "hi3"  # "hi3" (the authors' three overlapping queries per 12 steps) or "chunk"
    execute: int = 5  # "chunk": actions of each chunk run before the next decision
    num_cycles: int = 100  # the most cycles an episode gets (the loop ends earlier once all are done)
    gripper_dims: tuple[int, ...] = (-1,)  # set to their sign in every executed action
    trace: bool = False  # also record every step's qpos / LED / light / done (for rendering; memory T x B)
    loop: str = "auto"  # "device" (one program), "host" (jitted env pieces shared by rollouts), "auto" (host on CPU)

    def __post_init__(self):
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"RolloutConfig.protocol: expected one of {PROTOCOLS}, got {self.protocol!r}")
        if self.execute < 1:
            raise ValueError(f"RolloutConfig.execute: expected >= 1 steps per decision, got {self.execute}")
        if self.loop not in LOOPS:
            raise ValueError(f"RolloutConfig.loop: expected one of {LOOPS}, got {self.loop!r}")
        if self.num_cycles < 1:
            raise ValueError(f"RolloutConfig.num_cycles: expected >= 1, got {self.num_cycles}")

    @property
    def cycle(self) -> int:
        return 12 if self.protocol == "hi3" else self.execute

    @property
    def decide_at(self) -> tuple[int, ...]:
        return (0, 1, 2) if self.protocol == "hi3" else (0,)

    @property
    def num_decisions(self) -> int:
        return self.num_cycles * len(self.decide_at)


def rollout_config(env, protocol: str = "hi3", execute: int = 5, chain: bool = False) -> RolloutConfig:
    """Enough cycles for `env.max_steps` steps per subtask (five subtasks for a chain), each
    subtask starting with a cycle of its own."""
    config = RolloutConfig(protocol, execute)
    per_task = math.ceil(env.max_steps / config.cycle)
    return dataclasses.replace(config, num_cycles=(chains.CHAIN_LENGTH if chain else 1) * per_task)


def default_loop() -> str:
    """"host" on a CPU backend (the env's reset and step compile once per process, whatever the
    decider), "device" elsewhere (one program: no host round trip per step)."""
    return "host" if jax.default_backend() == "cpu" else "device"


def decision_slot(config: RolloutConfig, t) -> tuple:
    """(whether step t of a cycle decides, which of the cycle's decisions j it is; 0 where none).
    t: a Python int (the host loop) or a traced int32 (the device loop's scan)."""
    if isinstance(t, int):
        return t in config.decide_at, config.decide_at.index(t) if t in config.decide_at else 0
    slot_of = [dict((u, j) for j, u in enumerate(config.decide_at)).get(u, 0) for u in range(config.cycle)]
    return jnp.isin(t, jnp.asarray(config.decide_at)), jnp.asarray(slot_of)[t]


def planned_action(chunks: jax.Array, made: jax.Array, t: jax.Array, decide_at: Sequence[int],
                   gripper_dims: Sequence[int]) -> jax.Array:
    """The action for step t of a cycle: the mean over this cycle's chunks of what each planned for t.

    chunks: (q, B, H, A), chunk j decided at step decide_at[j]; made: (q,) bool, which exist yet.
    Chunk j plans step t at index t - decide_at[j]; the gripper dims of the mean are set to their
    sign (`tapjax.selection.binarize`).
    """
    q, _, horizon, _ = chunks.shape
    index = t - jnp.asarray(decide_at)
    use = made & (index >= 0) & (index < horizon)
    picked = chunks[jnp.arange(q), :, jnp.clip(index, 0, horizon - 1)]  # (q, B, A)
    weights = use.astype(chunks.dtype) / jnp.maximum(jnp.sum(use), 1)
    return binarize(jnp.einsum("q,qba->ba", weights, picked), gripper_dims)


def check_fits(config: RolloutConfig, horizon: int) -> None:
    """A cycle must not outrun the chunks decided in it."""
    if config.decide_at[-1] + horizon < config.cycle:
        raise ValueError(f"protocol {config.protocol!r}: a cycle of {config.cycle} steps outruns chunks of {horizon} "
                         f"decided at {config.decide_at}")
