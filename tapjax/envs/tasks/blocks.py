"""The block tasks: lift, push left / right, stack red on blue, put in the drawer (one spec each)."""

from __future__ import annotations

import jax.numpy as jnp

from tapjax.envs import scene
from tapjax.envs.tasks.spec import (
    BLUE,
    CLOSE,
    DRAWER_SLOT,
    OPEN,
    PUSH_SIDE,
    PUSH_STEP,
    PUSH_Y_RANGE,
    RED,
    YAW_BLOCK,
    YAW_BLOCK_SIDE,
    TaskSpec,
    Waypoint,
    clear,
    grasp,
    up,
)

H = scene.BLOCK_HALF
LIFT = (["lift the {c} block", "pick up the {c} block", "raise the {c} block", "pick the {c} block up",
         "grab the {c} block and lift it", "take the {c} block off the table", "lift up the {c} cube",
         "hold the {c} block up in the air"],
        ["grasp the {c} block and raise it"])
PUSH = {+1: (["push the {c} block to the left", "slide the {c} block left", "shove the {c} block to the left",
              "nudge the {c} block left", "move the {c} block to the left", "push the {c} cube over to the left",
              "slide the {c} block to the left side", "move the {c} block left"],
             ["move the {c} block leftwards"]),
        -1: (["push the {c} block to the right", "slide the {c} block right", "shove the {c} block to the right",
              "nudge the {c} block right", "move the {c} block to the right", "push the {c} cube over to the right",
              "slide the {c} block to the right side", "move the {c} block right"],
             ["move the {c} block rightwards"])}
PLACE = (["put the {c} block in the drawer", "place the {c} block into the drawer", "drop the {c} block in the drawer",
          "put the {c} cube into the drawer", "move the {c} block into the drawer",
          "place the {c} block in the open drawer",
          "pick up the {c} block and put it in the drawer", "set the {c} block down in the drawer"],
         ["store the {c} block inside the drawer"])
STACK = (["stack the red block on the blue block", "put the red block on top of the blue one",
          "place the red cube on the blue cube", "stack red on blue", "set the red block on top of the blue block",
          "pick up the red block and stack it on the blue one", "lay the red block on the blue block",
          "build a tower with the red block on the blue block"],
         ["place the red block onto the blue block"])


def _fmt(templates, color):
    return tuple(t.format(c=color) for t in templates[0]), tuple(t.format(c=color) for t in templates[1])


def _place_program(c, target, z):
    return [
        *up(),
        *grasp(c),
        Waypoint(c, (0.0, 0.0, 0.13), CLOSE, YAW_BLOCK, tol=0.02),
        Waypoint(target, (0.0, 0.0, z + 0.08), CLOSE, YAW_BLOCK, tol=0.012),
        Waypoint(target, (0.0, 0.0, z), CLOSE, YAW_BLOCK, tol=0.008, hold=2),
        Waypoint(target, (0.0, 0.0, z), OPEN, YAW_BLOCK, tol=0.03, hold=6),
        Waypoint(target, (0.0, 0.0, z + 0.10), OPEN, tol=0.02, hold=30),
    ]


def lift(c: int) -> TaskSpec:
    def effect(s):
        s.free[c] = False  # held, then dropped where the next task lets go of it

    return TaskSpec(
        name=f"lift_{scene.BLOCKS[c]}_block",
        program=(*up(), *grasp(c), Waypoint(c, (0.0, 0.0, 0.12), CLOSE, YAW_BLOCK, tol=0.015, hold=30)),
        success=lambda x: x.pos[c, 2] > H + 0.05,
        feasible=lambda s: bool(s.free[c]),
        effect=effect,
        instructions=_fmt(LIFT, scene.BLOCKS[c]),
    )


def push(c: int, sign: int) -> TaskSpec:
    """sign +1: toward +y (the robot's left)."""
    side = -PUSH_SIDE * sign

    def success(x):
        dy = x.pos[c, 1] - x.snap.block_pos[c, 1]
        return (sign * dy > 0.05) & (x.pos[c, 2] < H + 0.01)

    def feasible(s):
        y = s.block_y[c] + sign * PUSH_STEP
        xx = None if s.block_x is None else s.block_x[c]
        room = xx is None or (clear(s, c, xx, s.block_y[c] - sign * PUSH_SIDE) and clear(s, c, xx, y))
        return bool(s.free[c]) and PUSH_Y_RANGE[0] <= y <= PUSH_Y_RANGE[1] and room  # hand down, and where it ends

    def effect(s):
        s.block_y[c] += sign * PUSH_STEP

    return TaskSpec(
        name=f"push_{scene.BLOCKS[c]}_block_{'left' if sign > 0 else 'right'}",
        program=(*up(CLOSE),
                 Waypoint(c, (0.0, side, 0.10), CLOSE, YAW_BLOCK_SIDE, tol=0.015),
                 Waypoint(c, (0.0, side, 0.0), CLOSE, YAW_BLOCK_SIDE, tol=0.008),
                 Waypoint(c, (0.0, 0.065 * sign, 0.0), CLOSE, YAW_BLOCK_SIDE, tol=0.01),
                 Waypoint(c, (0.0, 0.065 * sign, 0.12), CLOSE, YAW_BLOCK_SIDE, tol=0.02, hold=30)),
        success=success, feasible=feasible, effect=effect, instructions=_fmt(PUSH[sign], scene.BLOCKS[c]),
    )


def stack() -> TaskSpec:
    def success(x):
        rel = x.pos[RED] - x.pos[BLUE]
        return (jnp.linalg.norm(rel[:2]) < 0.03) & (rel[2] > 0.04) & (rel[2] < 0.065) & x.fingers_open

    def effect(s):
        s.free[RED] = s.free[BLUE] = False
        if s.on_table is not None:
            s.on_table[RED] = False  # it sits on blue, which keeps its place

    return TaskSpec(name="stack_red_block_on_blue", program=tuple(_place_program(RED, BLUE, 2 * H + 0.004)),
                    success=success, feasible=lambda s: bool(s.free[RED] and s.free[BLUE]), effect=effect,
                    instructions=(tuple(STACK[0]), tuple(STACK[1])))


def place(c: int) -> TaskSpec:
    def success(x):
        p = x.pos[c]
        return ((p[0] - x.drawer_x > 0.005) & (p[0] - x.drawer_x < 0.175) & (jnp.abs(p[1] - 0.22) < 0.085)
                & (p[2] > 0.045) & (p[2] < 0.07) & x.fingers_open)

    def effect(s):
        s.free[c] = False
        s.drawer_full = True
        if s.on_table is not None:
            s.on_table[c] = False

    def setup(qpos, led):
        return qpos.at[scene.ids().drawer].set(scene.DRAWER_OPEN), led

    return TaskSpec(name=f"place_{scene.BLOCKS[c]}_block_in_drawer", program=tuple(_place_program(c, DRAWER_SLOT, 0.0)),
                    success=success, feasible=lambda s: bool(s.drawer_open and s.free[c] and not s.drawer_full),
                    effect=effect, instructions=_fmt(PLACE, scene.BLOCKS[c]), setup=setup)
