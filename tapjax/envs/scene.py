"""The tabletop scene: the MJCF, named indices into it, the observation, and randomised initial states.

Layout (metres; robot at the origin facing +x, +y = the robot's left, table at z = 0):
  blocks (red, blue, pink; 5 cm cubes)  x in [0.36, 0.54], y in [-0.22, 0.00]
  cabinet with a drawer (slides -x by up to 0.16) and a slider on top (+y by up to 0.12), left-far
  a push button (toggles the LED) and a lever switch (toggles the light), right
"""

from __future__ import annotations

import functools
import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

XML_PATH = pathlib.Path(__file__).with_name("tabletop.xml")

BLOCKS = ("red", "blue", "pink")
ARM_JOINTS = tuple(f"j{i}" for i in range(1, 8))
# Grip site at (0.45, 0, 0.20), pointing down; solved once by damped least squares on the CPU model.
HOME_QPOS = np.array([0.0, 0.484, 0.0, 1.855, 0.0, 0.802, 0.0], np.float32)
FINGER_OPEN = 0.04
FINGER_SQUEEZE = -0.02  # closed: the servo aims past the joint limit, so a grasp presses harder
BLOCK_HALF = 0.025
DRAWER_OPEN = 0.16  # joint range [0, 0.16]
SLIDER_LEFT = 0.12  # joint range [0, 0.12]
SWITCH_ANGLE = 0.4  # the lever rests at +-0.4 rad; the light is on for angle > +0.25
SWITCH_ON, SWITCH_OFF = 0.25, -0.25
BUTTON_PRESSED = -0.008  # button joint below this is "pressed"; a press toggles the LED
BLOCK_X, BLOCK_Y = (0.36, 0.54), (-0.22, 0.0)
MIN_BLOCK_GAP = 0.085

# Observation layout, one group per entity: proprio 15 (grip pos 3, grip quat 4, gripper width 1,
# arm joints 7); each block 10 (pos 3, quat 4, pos relative to the grip 3); fixtures 18 (drawer,
# slider, button, led, switch, light states; then the drawer knob, slider knob, button top and lever
# tip, each relative to the grip). The relative vectors are what grasping and pressing are judged
# by: giving them spares a policy from subtracting two normalised absolute positions to the mm.
OBS_TOKEN_SIZES = (15, 10, 10, 10, 18)
OBS_DIM = sum(OBS_TOKEN_SIZES)


@functools.lru_cache(maxsize=1)
def mj_model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(XML_PATH))


class Ids:
    """Indices into qpos / qvel / geoms / sites of the model, resolved once by name."""

    def __init__(self, m: mujoco.MjModel):
        j = lambda n: m.joint(n)  # noqa: E731
        self.arm_qpos = np.array([m.jnt_qposadr[j(n).id] for n in ARM_JOINTS])
        self.arm_dof = np.array([m.jnt_dofadr[j(n).id] for n in ARM_JOINTS])
        self.finger_qpos = np.array([m.jnt_qposadr[j(n).id] for n in ("fl", "fr")])
        self.block_qpos = np.array([m.jnt_qposadr[j(n).id] for n in BLOCKS])  # start of each free joint
        self.block_dof = np.array([m.jnt_dofadr[j(n).id] for n in BLOCKS])
        self.drawer, self.slider, self.button, self.switch = (
            int(m.jnt_qposadr[j(n).id]) for n in ("drawer", "slider", "button", "switch"))
        self.grip_site = m.site("grip").id
        self.hand_body = m.body("hand").id
        self.block_geoms = np.array([m.geom(n).id for n in BLOCKS])
        self.drawer_body = m.body("drawer").id
        self.geom = {n: m.geom(n).id for n in ("drawer_knob", "slider_knob", "button_cap", "lever_tip", "drawer_floor",
                                               "led", "light")}
        self.arm_range = m.jnt_range[[j(n).id for n in ARM_JOINTS]].astype(np.float32)


@functools.lru_cache(maxsize=1)
def ids() -> Ids:
    return Ids(mj_model())


def quat_yaw(yaw: jax.Array) -> jax.Array:
    """Unit quaternion (w, x, y, z) of a rotation by yaw about +z."""
    return jnp.stack([jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw), jnp.sin(yaw / 2)], axis=-1)


def yaw_of_quat(q: jax.Array) -> jax.Array:
    """Yaw (rotation about +z) of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def sample_block_xy(key: jax.Array, tries: int = 64) -> jax.Array:
    """Three block positions (3, 2) at least MIN_BLOCK_GAP apart: the first of `tries` draws that fits.

    If none fits (probability far below 1e-9 for this area), a fixed spread layout is used.
    """
    lo = jnp.array([BLOCK_X[0], BLOCK_Y[0]])
    hi = jnp.array([BLOCK_X[1], BLOCK_Y[1]])
    xy = jax.random.uniform(key, (tries, 3, 2), minval=lo, maxval=hi)
    d = jnp.linalg.norm(xy[:, :, None] - xy[:, None, :], axis=-1) + jnp.eye(3) * 1e3
    ok = jnp.all(d >= MIN_BLOCK_GAP, axis=(1, 2))
    fallback = jnp.array([[0.40, -0.18], [0.48, -0.08], [0.40, 0.0]])
    return jnp.where(jnp.any(ok), xy[jnp.argmax(ok)], fallback)


def random_qpos(key: jax.Array) -> jax.Array:
    """A randomised initial qpos (nq,): blocks, drawer/slider/switch states, and arm jitter.

    The LED state is not part of qpos; see `random_led`.
    """
    m, ix = mj_model(), ids()
    k_xy, k_yaw, k_art, k_arm = jax.random.split(key, 4)
    qpos = jnp.asarray(m.qpos0, jnp.float32)
    qpos = qpos.at[ix.arm_qpos].set(HOME_QPOS + jax.random.uniform(k_arm, (7,), minval=-0.03, maxval=0.03))
    qpos = qpos.at[ix.finger_qpos].set(FINGER_OPEN)
    xy = sample_block_xy(k_xy)
    yaw = jax.random.uniform(k_yaw, (3,), minval=-0.3, maxval=0.3)
    pose = jnp.concatenate([xy, jnp.full((3, 1), BLOCK_HALF), quat_yaw(yaw)], axis=1)  # (3, 7)
    for b in range(3):
        qpos = qpos.at[ix.block_qpos[b] : ix.block_qpos[b] + 7].set(pose[b])
    flags = jax.random.bernoulli(k_art, 0.5, (3,))
    qpos = qpos.at[ix.drawer].set(jnp.where(flags[0], DRAWER_OPEN, 0.0))
    qpos = qpos.at[ix.slider].set(jnp.where(flags[1], SLIDER_LEFT, 0.0))
    qpos = qpos.at[ix.switch].set(jnp.where(flags[2], SWITCH_ANGLE, -SWITCH_ANGLE))
    return qpos


def random_led(key: jax.Array) -> jax.Array:
    return jax.random.bernoulli(jax.random.fold_in(key, 7), 0.5).astype(jnp.float32)


def light_state(switch_angle: jax.Array, previous: jax.Array) -> jax.Array:
    """The light follows the lever with hysteresis: on above +0.25 rad, off below -0.25 rad."""
    return jnp.where(switch_angle > SWITCH_ON, 1.0, jnp.where(switch_angle < SWITCH_OFF, 0.0, previous))


def observation(d, led: jax.Array, light: jax.Array) -> jax.Array:
    """The flat observation (OBS_DIM,) from an mjx Data whose kinematics are current."""
    ix = ids()
    grip_pos = d.site_xpos[ix.grip_site]
    grip_quat = d.xquat[ix.hand_body]
    width = d.qpos[ix.finger_qpos].sum(keepdims=True)
    arm = d.qpos[ix.arm_qpos]
    blocks = jnp.concatenate([jnp.concatenate([d.qpos[a : a + 7], d.qpos[a : a + 3] - grip_pos])
                              for a in ix.block_qpos])
    art = jnp.stack([d.qpos[ix.drawer], d.qpos[ix.slider], d.qpos[ix.button], led, d.qpos[ix.switch], light])
    g = ix.geom
    fixtures = jnp.concatenate([d.geom_xpos[g[n]] - grip_pos
                                for n in ("drawer_knob", "slider_knob", "button_cap", "lever_tip")])
    return jnp.concatenate([grip_pos, grip_quat, width, arm, blocks, art, fixtures])
