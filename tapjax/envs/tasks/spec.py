"""What a task is: its scripted-expert program, success predicate, chain precondition and effect,
reset setup and instruction templates, in one `TaskSpec`, registered by name.

    @register
    def open_drawer() -> TaskSpec: ...          # a family module builds and registers its specs
    TASKS, spec = tuple(REGISTRY), REGISTRY["open_drawer"]

A task's success is judged on the scene now (`Scene`) against a snapshot taken when the task
began. Its expert program is a list of waypoints for the grip site: an anchor point of the
snapshot (a block, a knob, ...) plus an offset, with a gripper command, a yaw rule, a position
tolerance and a number of steps to hold there (e.g. while the fingers close).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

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
PUSH_CLEARANCE = 0.075  # the closed hand beside a block, and a pushed block's new place, keep this
# far (centre to centre, metres) from every other block on the table
PUSH_STEP = 0.09
PUSH_Y_RANGE = (-0.27, 0.03)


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


def up(grip=OPEN) -> list[Waypoint]:
    """The setup every program starts with (SETUP_PHASES waypoints): rise straight up from wherever
    the task began with the hand open (a block still held is let go), then go to the ready pose
    above the table centre with the task's gripper command, so that every task starts from the
    posture the arm has at reset, whatever the previous task of a chain left."""
    return [Waypoint(GRIP_START, (0.0, 0.0, 0.18), OPEN, tol=0.03, hold=12, abs_z=True),
            Waypoint(READY, (0.0, 0.0, 0.0), grip, tol=0.02, hold=6)]


def grasp(ref, yaw=YAW_BLOCK) -> list[Waypoint]:
    return [
        Waypoint(ref, (0.0, 0.0, 0.10), OPEN, yaw, tol=0.015),
        Waypoint(ref, (0.0, 0.0, 0.0), OPEN, yaw, tol=0.007, hold=2),
        Waypoint(ref, (0.0, 0.0, 0.0), CLOSE, yaw, tol=0.02, hold=10),
    ]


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


class Scene(NamedTuple):
    """The quantities the success predicates read, computed once per step."""

    pos: jax.Array  # (3, 3) block positions
    drawer: jax.Array  # drawer joint
    slider: jax.Array
    led: jax.Array
    light: jax.Array
    fingers_open: jax.Array  # bool
    drawer_x: jax.Array  # the drawer body's x
    snap: Snapshot


def scene_of(d, snap: Snapshot, led, light) -> Scene:
    ix = scene.ids()
    pos, _ = block_poses(d)
    return Scene(pos, d.qpos[ix.drawer], d.qpos[ix.slider], led, light, jnp.min(d.qpos[ix.finger_qpos]) > 0.025,
                 d.xpos[ix.drawer_body, 0], snap)


@dataclasses.dataclass
class Symbolic:
    """The symbolic state the evaluation chains are built on (numpy)."""

    block_y: np.ndarray  # (3,) float, approximate y of each block
    free: np.ndarray  # (3,) bool, block on the table and free to manipulate
    drawer_open: bool
    slider_left: bool
    led: bool
    light: bool
    drawer_full: bool = False  # a block lies in the drawer (there is room for one)
    block_x: np.ndarray | None = None  # (3,) approximate x of each block (pushes and lifts keep it)
    on_table: np.ndarray | None = None  # (3,) bool, the block occupies its (x, y) on the table

    def copy(self) -> "Symbolic":
        return dataclasses.replace(self, block_y=self.block_y.copy(), free=self.free.copy(),
                                   block_x=None if self.block_x is None else self.block_x.copy(),
                                   on_table=None if self.on_table is None else self.on_table.copy())


def clear(s: Symbolic, color: int, x: float, y: float) -> bool:
    """No other block on the table within PUSH_CLEARANCE of (x, y)."""
    if s.block_x is None:
        return True
    others = [j for j in range(3) if j != color and (s.on_table is None or s.on_table[j])]
    return all(np.hypot(s.block_x[j] - x, s.block_y[j] - y) >= PUSH_CLEARANCE for j in others)


def _keep(qpos, led):
    return qpos, led


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """One task. `success(scene) -> () bool`; `feasible(symbolic) -> bool` (CALVIN-style
    precondition of a chain); `effect(symbolic)` updates a copy in place; `setup(qpos, led) ->
    (qpos, led)` makes a random initial scene one where the task can start (traced);
    `instructions` = (training paraphrases, held-out paraphrases)."""

    name: str
    program: tuple[Waypoint, ...]
    success: Callable[[Scene], jax.Array]
    feasible: Callable[[Symbolic], bool]
    effect: Callable[[Symbolic], None]
    instructions: tuple[tuple[str, ...], tuple[str, ...]]
    setup: Callable = _keep

    def __post_init__(self):
        if len(self.program) < SETUP_PHASES or not self.instructions[0] or not self.instructions[1]:
            raise ValueError(f"TaskSpec {self.name!r}: needs a program (starting with the setup phases) and both "
                             f"training and held-out instructions")


REGISTRY: dict[str, TaskSpec] = {}


def register(spec: TaskSpec) -> TaskSpec:
    if spec.name in REGISTRY:
        raise ValueError(f"task {spec.name!r} is registered twice")
    REGISTRY[spec.name] = spec
    return spec
