"""The tasks: names, success predicates, chain preconditions, and each task's scripted-expert program.

A task's success is judged on the state now against a snapshot taken when the task began. Each
expert program is a list of waypoints for the grip site; a waypoint's target is an anchor point of
the snapshot (a block, a knob, ...) plus an offset, with a gripper command, a yaw rule, a position
tolerance and a number of steps to hold there (e.g. while the fingers close).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tapjax.envs import scene

COLORS = scene.BLOCKS
# Anchor indices: the three blocks, then fixtures, then the grip pose when the task began.
RED, BLUE, PINK, DRAWER_KNOB, SLIDER_KNOB, BUTTON_TOP, LEVER_TIP, GRIP_START, DRAWER_SLOT, READY = range(10)
NUM_ANCHORS = 10
READY_POS = (0.45, 0.0, 0.20)  # the grip at the home posture: every program passes through it first
SETUP_PHASES = 2  # rise, then the ready pose; the scene is snapshotted again when they are done

OPEN, CLOSE = 1.0, -1.0
PUSH_SIDE = 0.065  # a push puts the closed hand down this far beside the block (metres)
YAW_ZERO, YAW_BLOCK, YAW_BLOCK_SIDE, YAW_SIDE = 0, 1, 2, 3  # yaw rules: 0, block-aligned, +pi/2 of those


@dataclasses.dataclass(frozen=True)
class Waypoint:
    ref: int
    offset: tuple[float, float, float]
    grip: float
    yaw: int = YAW_ZERO
    tol: float = 0.012
    hold: int = 1
    abs_z: bool = False  # offset z is an absolute height
    speed: float = 1.0  # fraction of the full motion command


def _up(grip=OPEN):
    """The setup every program starts with (SETUP_PHASES waypoints): rise straight up from wherever
    the task began with the hand open (a block still held is let go), then go to the ready pose
    above the table centre with the task's gripper command, so that every task starts from the
    posture the arm has at reset, whatever the previous task of a chain left."""
    return [Waypoint(GRIP_START, (0.0, 0.0, 0.18), OPEN, tol=0.03, hold=12, abs_z=True),
            Waypoint(READY, (0.0, 0.0, 0.0), grip, tol=0.02, hold=6)]


def _grasp(ref, yaw=YAW_BLOCK):
    return [
        Waypoint(ref, (0.0, 0.0, 0.10), OPEN, yaw, tol=0.015),
        Waypoint(ref, (0.0, 0.0, 0.0), OPEN, yaw, tol=0.007, hold=2),
        Waypoint(ref, (0.0, 0.0, 0.0), CLOSE, yaw, tol=0.02, hold=10),
    ]


def _lift(c):
    return [*_up(), *_grasp(c), Waypoint(c, (0.0, 0.0, 0.12), CLOSE, YAW_BLOCK, tol=0.015, hold=30)]


def _push(c, sign):
    side = -PUSH_SIDE * sign
    return [
        *_up(CLOSE),
        Waypoint(c, (0.0, side, 0.10), CLOSE, YAW_BLOCK_SIDE, tol=0.015),
        Waypoint(c, (0.0, side, 0.0), CLOSE, YAW_BLOCK_SIDE, tol=0.008),
        Waypoint(c, (0.0, 0.065 * sign, 0.0), CLOSE, YAW_BLOCK_SIDE, tol=0.01),
        Waypoint(c, (0.0, 0.065 * sign, 0.12), CLOSE, YAW_BLOCK_SIDE, tol=0.02, hold=30),
    ]


def _pull_knob(ref, delta):
    return [
        *_up(),
        *_grasp(ref, YAW_ZERO),
        Waypoint(ref, delta, CLOSE, tol=0.01, speed=0.4),
        Waypoint(ref, delta, OPEN, tol=0.03, hold=6),
        Waypoint(ref, (delta[0], delta[1], 0.10), OPEN, tol=0.02, hold=30),
    ]


def _press_button():
    return [
        *_up(CLOSE),
        Waypoint(BUTTON_TOP, (0.0, 0.0, 0.08), CLOSE, tol=0.012),
        Waypoint(BUTTON_TOP, (0.0, 0.0, -0.002), CLOSE, tol=0.006, hold=3),
        Waypoint(BUTTON_TOP, (0.0, 0.0, 0.08), CLOSE, tol=0.02, hold=30),
    ]


def _flip_lever(sign):
    """Push the lever tip through to the other side (sign +1: toward -y, turning the light on)."""
    start, end = 0.05 * sign, -0.13 * sign
    return [
        *_up(CLOSE),
        Waypoint(LEVER_TIP, (0.0, start, 0.08), CLOSE, YAW_SIDE, tol=0.012),
        Waypoint(LEVER_TIP, (0.0, start, -0.012), CLOSE, YAW_SIDE, tol=0.014),
        Waypoint(LEVER_TIP, (0.0, end, -0.02), CLOSE, YAW_SIDE, tol=0.01, speed=0.4),
        Waypoint(LEVER_TIP, (0.0, end, 0.10), CLOSE, YAW_SIDE, tol=0.02, hold=30),
    ]


def _place(c, target, z):
    return [
        *_up(),
        *_grasp(c),
        Waypoint(c, (0.0, 0.0, 0.13), CLOSE, YAW_BLOCK, tol=0.02),
        Waypoint(target, (0.0, 0.0, z + 0.08), CLOSE, YAW_BLOCK, tol=0.012),
        Waypoint(target, (0.0, 0.0, z), CLOSE, YAW_BLOCK, tol=0.008, hold=2),
        Waypoint(target, (0.0, 0.0, z), OPEN, YAW_BLOCK, tol=0.03, hold=6),
        Waypoint(target, (0.0, 0.0, z + 0.10), OPEN, tol=0.02, hold=30),
    ]


class TaskSpec(NamedTuple):
    name: str
    program: list


def _specs() -> list[TaskSpec]:
    s = []
    for c, name in enumerate(COLORS):
        s.append(TaskSpec(f"lift_{name}_block", _lift(c)))
    for c, name in enumerate(COLORS):
        s.append(TaskSpec(f"push_{name}_block_left", _push(c, +1)))
    for c, name in enumerate(COLORS):
        s.append(TaskSpec(f"push_{name}_block_right", _push(c, -1)))
    s += [
        TaskSpec("open_drawer", _pull_knob(DRAWER_KNOB, (-0.165, 0.0, 0.0))),
        TaskSpec("close_drawer", _pull_knob(DRAWER_KNOB, (0.165, 0.0, 0.0))),
        TaskSpec("move_slider_left", _pull_knob(SLIDER_KNOB, (0.0, 0.125, 0.0))),
        TaskSpec("move_slider_right", _pull_knob(SLIDER_KNOB, (0.0, -0.125, 0.0))),
        TaskSpec("turn_on_led", _press_button()),
        TaskSpec("turn_off_led", _press_button()),
        TaskSpec("turn_on_light", _flip_lever(+1)),
        TaskSpec("turn_off_light", _flip_lever(-1)),
        TaskSpec("stack_red_block_on_blue", _place(RED, BLUE, 2 * scene.BLOCK_HALF + 0.004)),
    ]
    for c, name in enumerate(COLORS):
        s.append(TaskSpec(f"place_{name}_block_in_drawer", _place(c, DRAWER_SLOT, 0.0)))
    return s


SPECS = _specs()
TASKS: tuple[str, ...] = tuple(t.name for t in SPECS)
NUM_TASKS = len(TASKS)
MAX_WAYPOINTS = max(len(t.program) for t in SPECS)


def task_index(task) -> int:
    """A task name or index -> its index, with a clear error for unknown ones."""
    if isinstance(task, str):
        if task not in TASKS:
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
    rows = []
    for t in SPECS:
        p = t.program + [t.program[-1]] * (MAX_WAYPOINTS - len(t.program))
        rows.append(p)
    f = lambda attr, dt: np.array([[getattr(w, attr) for w in r] for r in rows], dt)  # noqa: E731
    return Programs(f("ref", np.int32), f("offset", np.float32), f("grip", np.float32), f("yaw", np.int32),
                    f("tol", np.float32), f("hold", np.int32), f("abs_z", bool), f("speed", np.float32),
                    np.array([len(t.program) for t in SPECS], np.int32))


class Snapshot(NamedTuple):
    """What the success predicates and the expert compare against: the scene when the task began."""

    block_pos: jax.Array  # (3, 3)
    drawer: jax.Array  # ()
    slider: jax.Array
    led: jax.Array
    light: jax.Array
    anchors: jax.Array  # (NUM_ANCHORS, 3)
    anchor_yaw: jax.Array  # (NUM_ANCHORS,)


def block_poses(d) -> tuple[jax.Array, jax.Array]:
    ix = scene.ids()
    pos = jnp.stack([d.qpos[a : a + 3] for a in ix.block_qpos])
    quat = jnp.stack([d.qpos[a + 3 : a + 7] for a in ix.block_qpos])
    return pos, quat


def snapshot(d, led, light) -> Snapshot:
    """Takes the snapshot from an mjx Data with current kinematics."""
    ix = scene.ids()
    pos, quat = block_poses(d)
    g = ix.geom
    button_top = d.geom_xpos[g["button_cap"]] + jnp.array([0.0, 0.0, 0.012])
    drawer_x = d.xpos[ix.drawer_body, 0]
    slot = jnp.array([0.0, 0.0, 0.0]).at[0].set(drawer_x + 0.075).at[1].set(0.22).at[2].set(0.03 + scene.BLOCK_HALF)
    anchors = jnp.stack([pos[0], pos[1], pos[2], d.geom_xpos[g["drawer_knob"]], d.geom_xpos[g["slider_knob"]],
                         button_top, d.geom_xpos[g["lever_tip"]], d.site_xpos[ix.grip_site], slot,
                         jnp.asarray(READY_POS, pos.dtype)])
    yaw = jnp.zeros((NUM_ANCHORS,)).at[:3].set(scene.yaw_of_quat(quat))
    return Snapshot(pos, d.qpos[ix.drawer], d.qpos[ix.slider], led, light, anchors, yaw)


def success(task: jax.Array, d, snap: Snapshot, led: jax.Array, light: jax.Array) -> jax.Array:
    """() bool: has `task` succeeded in state d, judged against the snapshot at its start?"""
    ix = scene.ids()
    pos, _ = block_poses(d)
    drawer, slider = d.qpos[ix.drawer], d.qpos[ix.slider]
    fingers_open = jnp.min(d.qpos[ix.finger_qpos]) > 0.025
    h = scene.BLOCK_HALF
    lifted = pos[:, 2] > h + 0.05
    on_table = pos[:, 2] < h + 0.01
    dy = pos[:, 1] - snap.block_pos[:, 1]
    drawer_x = d.xpos[ix.drawer_body, 0]
    in_drawer = ((pos[:, 0] - drawer_x > 0.005) & (pos[:, 0] - drawer_x < 0.175) & (jnp.abs(pos[:, 1] - 0.22) < 0.085)
                 & (pos[:, 2] > 0.045) & (pos[:, 2] < 0.07) & fingers_open)
    rel = pos[RED] - pos[BLUE]
    stacked = (jnp.linalg.norm(rel[:2]) < 0.03) & (rel[2] > 0.04) & (rel[2] < 0.065) & fingers_open
    per_task = jnp.concatenate([
        lifted,
        (dy > 0.05) & on_table,
        (dy < -0.05) & on_table,
        jnp.stack([drawer > 0.12, drawer < 0.03, slider > 0.09, slider < 0.03, led > 0.5, led < 0.5, light > 0.5,
                   light < 0.5, stacked]),
        in_drawer,
    ])
    return per_task[task]


# ---- chains: symbolic state and preconditions (numpy; used to build the evaluation chains) ----

@dataclasses.dataclass
class Symbolic:
    block_y: np.ndarray  # (3,) float, approximate y of each block
    free: np.ndarray  # (3,) bool, block on the table and free to manipulate
    drawer_open: bool
    slider_left: bool
    led: bool
    light: bool
    drawer_full: bool = False  # a block lies in the drawer (there is room for one)
    block_x: np.ndarray | None = None  # (3,) approximate x of each block (pushes and lifts keep it)
    on_table: np.ndarray | None = None  # (3,) bool, the block occupies its (x, y) on the table


PUSH_CLEARANCE = 0.075  # the closed hand beside a block, and a pushed block's new place, keep this
# far (centre to centre, metres) from every other block on the table


def _clear(s: Symbolic, color: int, x: float, y: float) -> bool:
    if s.block_x is None:
        return True
    others = [j for j in range(3) if j != color and (s.on_table is None or s.on_table[j])]
    return all(np.hypot(s.block_x[j] - x, s.block_y[j] - y) >= PUSH_CLEARANCE for j in others)


PUSH_STEP = 0.09
PUSH_Y_RANGE = (-0.27, 0.03)


def feasible(task: int, s: Symbolic) -> bool:
    """Whether `task` can start from symbolic state s (CALVIN-style preconditions)."""
    name = TASKS[task]
    color = next((c for c, n in enumerate(COLORS) if f"_{n}_" in f"_{name}_"), None)
    if name.startswith("lift_"):
        return bool(s.free[color])
    if name.startswith("push_"):
        sign = 1 if name.endswith("left") else -1
        y = s.block_y[color] + sign * PUSH_STEP
        x = None if s.block_x is None else s.block_x[color]
        room = x is None or (_clear(s, color, x, s.block_y[color] - sign * PUSH_SIDE)
                             and _clear(s, color, x, y))  # where the hand goes down, and the block ends up
        return bool(s.free[color]) and PUSH_Y_RANGE[0] <= y <= PUSH_Y_RANGE[1] and room
    if name == "open_drawer":
        return not s.drawer_open
    if name == "close_drawer":
        return s.drawer_open
    if name == "move_slider_left":
        return not s.slider_left
    if name == "move_slider_right":
        return s.slider_left
    if name == "turn_on_led":
        return not s.led
    if name == "turn_off_led":
        return s.led
    if name == "turn_on_light":
        return not s.light
    if name == "turn_off_light":
        return s.light
    if name == "stack_red_block_on_blue":
        return bool(s.free[RED] and s.free[BLUE])
    if name.startswith("place_"):
        return bool(s.drawer_open and s.free[color] and not s.drawer_full)
    raise AssertionError(name)


def apply(task: int, s: Symbolic) -> Symbolic:
    """The symbolic effect of a successful `task`."""
    s = dataclasses.replace(s, block_y=s.block_y.copy(), free=s.free.copy(),
                            block_x=None if s.block_x is None else s.block_x.copy(),
                            on_table=None if s.on_table is None else s.on_table.copy())
    name = TASKS[task]
    color = next((c for c, n in enumerate(COLORS) if f"_{n}_" in f"_{name}_"), None)
    if name.startswith("lift_"):
        s.free[color] = False  # held, then dropped where the next task lets go of it
    elif name.startswith("push_"):
        s.block_y[color] += PUSH_STEP if name.endswith("left") else -PUSH_STEP
    elif name in ("open_drawer", "close_drawer"):
        s.drawer_open = name == "open_drawer"
    elif name.startswith("move_slider"):
        s.slider_left = name.endswith("left")
    elif name.endswith("_led"):
        s.led = name == "turn_on_led"
    elif name.endswith("_light"):
        s.light = name == "turn_on_light"
    elif name == "stack_red_block_on_blue":
        s.free[RED] = s.free[BLUE] = False
        if s.on_table is not None:
            s.on_table[RED] = False  # it sits on blue, which keeps its place
    elif name.startswith("place_"):
        s.free[color] = False
        s.drawer_full = True
        if s.on_table is not None:
            s.on_table[color] = False
    return s


def prepare(task: jax.Array, qpos: jax.Array, led: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Sets the articulations of a random initial qpos so that `task`'s preconditions hold.

    (Block tasks need nothing: the initial layout keeps every block free and pushable both ways.)
    """
    ix = scene.ids()
    idx = {n: TASKS.index(n) for n in TASKS}
    need_open = (task == idx["close_drawer"]) | (task >= idx["place_red_block_in_drawer"])
    drawer = jnp.where(task == idx["open_drawer"], 0.0, jnp.where(need_open, scene.DRAWER_OPEN, qpos[ix.drawer]))
    slider = jnp.where(task == idx["move_slider_left"], 0.0,
                       jnp.where(task == idx["move_slider_right"], scene.SLIDER_LEFT, qpos[ix.slider]))
    switch = jnp.where(task == idx["turn_on_light"], -scene.SWITCH_ANGLE,
                       jnp.where(task == idx["turn_off_light"], scene.SWITCH_ANGLE, qpos[ix.switch]))
    led = jnp.where(task == idx["turn_on_led"], 0.0, jnp.where(task == idx["turn_off_led"], 1.0, led))
    qpos = qpos.at[ix.drawer].set(drawer).at[ix.slider].set(slider).at[ix.switch].set(switch)
    return qpos, led
