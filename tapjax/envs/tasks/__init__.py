"""The suite's 21 tasks, one `TaskSpec` each (program, success, precondition, effect, setup,
instructions), registered by name in a fixed order; and the vectorised views the environment uses.

    tasks.TASKS                    the names, in registry order (the task index)
    tasks.REGISTRY["open_drawer"]  its TaskSpec
    tasks.success(task, d, snap, led, light)   () bool, task a traced index
    tasks.prepare(task, qpos, led)             a random scene made one where the task can start
    tasks.feasible(task, symbolic), tasks.apply(task, symbolic)   the chain preconditions and effects

Adding a task: write its spec (a family module: `blocks.py`, `fixtures.py`) and list it in
`_build` below; nothing else names tasks.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tapjax.envs.tasks import blocks, fixtures
from tapjax.envs.tasks.spec import (
    BLUE,
    BUTTON_TOP,
    CLOSE,
    COLORS,
    DRAWER_KNOB,
    DRAWER_SLOT,
    GRIP_START,
    LEVER_TIP,
    NUM_ANCHORS,
    OPEN,
    PINK,
    PUSH_CLEARANCE,
    PUSH_SIDE,
    PUSH_STEP,
    PUSH_Y_RANGE,
    READY,
    READY_POS,
    RED,
    REGISTRY,
    SETUP_PHASES,
    SLIDER_KNOB,
    YAW_BLOCK,
    YAW_BLOCK_SIDE,
    YAW_SIDE,
    YAW_ZERO,
    Scene,
    Snapshot,
    Symbolic,
    TaskSpec,
    Waypoint,
    block_poses,
    register,
    scene_of,
    snapshot,
)


def _build() -> None:
    colors = range(len(COLORS))
    for spec in ([blocks.lift(c) for c in colors] + [blocks.push(c, +1) for c in colors]
                 + [blocks.push(c, -1) for c in colors]
                 + [fixtures.drawer(True), fixtures.drawer(False), fixtures.slider(True), fixtures.slider(False),
                    fixtures.led(True), fixtures.led(False), fixtures.light(True), fixtures.light(False),
                    blocks.stack()] + [blocks.place(c) for c in colors]):
        register(spec)


_build()
SPECS: tuple[TaskSpec, ...] = tuple(REGISTRY.values())
TASKS: tuple[str, ...] = tuple(REGISTRY)
NUM_TASKS = len(TASKS)
MAX_WAYPOINTS = max(len(s.program) for s in SPECS)


def task_index(task) -> int:
    """A task name or index -> its index, with a clear error for unknown ones."""
    if isinstance(task, str):
        if task not in REGISTRY:
            raise ValueError(f"task: unknown task {task!r}; known tasks: {', '.join(TASKS)}")
        return TASKS.index(task)
    if isinstance(task, (int, np.integer)) and not isinstance(task, bool):
        if not 0 <= task < NUM_TASKS:
            raise ValueError(f"task: index {task} out of range [0, {NUM_TASKS})")
        return int(task)
    raise ValueError(f"task: expected a task name or index, got {task!r}")


class Programs(NamedTuple):
    """All expert programs as arrays (T = tasks, P = MAX_WAYPOINTS), padded by repeating the last."""

    ref: np.ndarray  # (T, P) int32
    offset: np.ndarray  # (T, P, 3)
    grip: np.ndarray  # (T, P)
    yaw: np.ndarray  # (T, P) int32
    tol: np.ndarray  # (T, P)
    hold: np.ndarray  # (T, P) int32
    abs_z: np.ndarray  # (T, P) bool
    speed: np.ndarray  # (T, P)
    length: np.ndarray  # (T,) int32


def programs() -> Programs:
    rows = [list(s.program) + [s.program[-1]] * (MAX_WAYPOINTS - len(s.program)) for s in SPECS]
    f = lambda attr, dt: np.array([[getattr(w, attr) for w in r] for r in rows], dt)  # noqa: E731
    return Programs(f("ref", np.int32), f("offset", np.float32), f("grip", np.float32), f("yaw", np.int32),
                    f("tol", np.float32), f("hold", np.int32), f("abs_z", bool), f("speed", np.float32),
                    np.array([len(s.program) for s in SPECS], np.int32))


def success(task: jax.Array, d, snap: Snapshot, led: jax.Array, light: jax.Array) -> jax.Array:
    """() bool: has `task` succeeded in state d, judged against the snapshot at its start?"""
    x = scene_of(d, snap, led, light)
    return jnp.stack([s.success(x) for s in SPECS])[task]


def prepare(task: jax.Array, qpos: jax.Array, led: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Sets the articulations of a random initial qpos so that `task`'s preconditions hold (each
    spec's setup, chosen by the traced task index)."""
    outs = [s.setup(qpos, led) for s in SPECS]
    return (jnp.stack([o[0] for o in outs])[task],
            jnp.stack([jnp.asarray(o[1], jnp.float32) for o in outs])[task])


def feasible(task: int, s: Symbolic) -> bool:
    """Whether `task` can start from symbolic state s (CALVIN-style preconditions)."""
    return SPECS[task].feasible(s)


def apply(task: int, s: Symbolic) -> Symbolic:
    """The symbolic effect of a successful `task` (on a copy)."""
    out = s.copy()
    SPECS[task].effect(out)
    return out


__all__ = ["BLUE", "BUTTON_TOP", "CLOSE", "COLORS", "DRAWER_KNOB", "DRAWER_SLOT", "GRIP_START", "LEVER_TIP",
           "MAX_WAYPOINTS", "NUM_ANCHORS", "NUM_TASKS", "OPEN", "PINK", "PUSH_CLEARANCE", "PUSH_SIDE", "PUSH_STEP",
           "PUSH_Y_RANGE", "Programs", "READY", "READY_POS", "RED", "REGISTRY", "SETUP_PHASES", "SLIDER_KNOB", "SPECS",
           "Scene", "Snapshot", "Symbolic", "TASKS", "TaskSpec", "Waypoint", "YAW_BLOCK", "YAW_BLOCK_SIDE", "YAW_SIDE",
           "YAW_ZERO", "apply", "block_poses", "feasible", "prepare", "programs", "snapshot", "success", "task_index"]
