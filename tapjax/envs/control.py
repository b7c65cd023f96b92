"""From a 7-D relative end-effector action to joint position targets, inside the jitted step.

Action a in [-1, 1]^7: (dx, dy, dz) * POS_SCALE metres and (droll, dpitch, dyaw) * ROT_SCALE
radians (a rotation vector in the world frame) move a stored Cartesian target of the grip site,
and the gripper (>= 0: open, < 0: closed). The target stays inside a workspace box and within a
small lead of the actual pose; joint targets come from damped least squares on the MJX Jacobian
toward it, with a null-space pull toward the home posture.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.spatial.transform import Rotation
from mujoco import mjx

from tapjax.envs import scene

POS_SCALE = 0.01  # metres per control step at |a| = 1
ROT_SCALE = 0.06  # radians per control step at |a| = 1
# NumPy, not jnp: importing tapjax must not start a JAX backend (jax.distributed.initialize comes first)
WORKSPACE_LO = np.array([0.25, -0.45, 0.012], np.float32)
WORKSPACE_HI = np.array([0.78, 0.45, 0.40], np.float32)
DAMPING = 0.05
NULL_GAIN = 0.05
POS_LEAD = 0.03  # the target never leads the grip by more than this (m) ...
ROT_LEAD = 0.3  # ... or this (rad)
JOINT_LEAD = 0.05  # joint mode's expert: a joint target never leads its joint by more than this (rad)
GAIN = 1.5
ACTION_DIM = 7  # the end-effector mode
JOINT_ACTION_DIM = 8  # the joint mode: 7 arm joint targets, normalised to their ranges, and the gripper


def grip_pose(m: mjx.Model, d: mjx.Data):
    """Grip-site position (3,) and rotation matrix (3, 3); kinematics must be current."""
    ix = scene.ids()
    return d.site_xpos[ix.grip_site], d.site_xmat[ix.grip_site]


def step_target(pos, rot, target_pos, target_rot, action):
    """Moves the stored Cartesian target by the action, kept within POS_LEAD / ROT_LEAD of the actual
    grip pose (so a blocked arm cannot wind up) and inside the workspace box.

    pos (3,), rot (3, 3): the grip pose now; target_pos (3,), target_rot (3, 3): the stored target.
    Returns the new (target_pos, target_rot).
    """
    tp = jnp.clip(target_pos + action[:3] * POS_SCALE, pos - POS_LEAD, pos + POS_LEAD)
    tp = jnp.clip(tp, WORKSPACE_LO, WORKSPACE_HI)
    tr = Rotation.from_rotvec(action[3:6] * ROT_SCALE).as_matrix() @ target_rot
    lead = Rotation.from_matrix(tr @ rot.T).as_rotvec()
    n = jnp.linalg.norm(lead)
    lead = lead * jnp.minimum(1.0, ROT_LEAD / jnp.maximum(n, 1e-9))
    return tp, Rotation.from_rotvec(lead).as_matrix() @ rot


def joint_targets(m: mjx.Model, d: mjx.Data, target_pos, target_rot, gripper) -> jax.Array:
    """ctrl (nu,): 7 arm joint targets by damped least squares toward the Cartesian target, then the
    two finger targets (gripper >= 0: open). Kinematics of `d` must be current."""
    ix = scene.ids()
    pos, rot = grip_pose(m, d)
    err = jnp.concatenate([target_pos - pos, rotation_error(rot, target_rot)])  # (6,)
    jacp, jacr = mjx.jac(m, d, pos, jnp.asarray(ix.hand_body))  # (nv, 3) each
    jac = jnp.concatenate([jacp.T, jacr.T])[:, ix.arm_dof]  # (6, 7)
    jjt = jac @ jac.T + DAMPING**2 * jnp.eye(6)
    dq = jac.T @ jnp.linalg.solve(jjt, err)
    pinv_j = jac.T @ jnp.linalg.solve(jjt, jac)  # (7, 7) ~ J+ J
    q = d.qpos[ix.arm_qpos]
    dq = dq + (jnp.eye(7) - pinv_j) @ (NULL_GAIN * (jnp.asarray(scene.HOME_QPOS) - q))
    lo, hi = ix.arm_range[:, 0], ix.arm_range[:, 1]
    arm = jnp.clip(q + GAIN * dq, lo, hi)
    finger = jnp.where(gripper >= 0, scene.FINGER_OPEN, scene.FINGER_SQUEEZE)
    return jnp.concatenate([arm, jnp.stack([finger, finger])])


def integrated_joint_targets(m: mjx.Model, d: mjx.Data, target_pos, target_rot, gripper) -> jax.Array:
    """ctrl (nu,) like `joint_targets`, but the IK step is added to the previous joint targets
    (d.ctrl) instead of to the joints: an integrator that takes out the servos' steady-state error
    under load (the end-effector mode gets the same from its stored Cartesian target), kept within
    JOINT_LEAD of the joints so that a blocked arm cannot wind up."""
    ix = scene.ids()
    q = d.qpos[ix.arm_qpos]
    ctrl = joint_targets(m, d, target_pos, target_rot, gripper)
    arm = jnp.clip(d.ctrl[:7] + ctrl[:7] - q, q - JOINT_LEAD, q + JOINT_LEAD)
    return ctrl.at[:7].set(jnp.clip(arm, ix.arm_range[:, 0], ix.arm_range[:, 1]))


def rotation_error(rot: jax.Array, target: jax.Array) -> jax.Array:
    """World-frame rotation vector taking `rot` to `target` (both (3, 3))."""
    return Rotation.from_matrix(target @ rot.T).as_rotvec()


def down_rotation(yaw: jax.Array) -> jax.Array:
    """Grip frame pointing straight down, turned by yaw about world z (yaw 0 = the home pose)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    rz = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return rz @ jnp.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])


def joint_action_to_ctrl(action: jax.Array) -> jax.Array:
    """Joint mode: ctrl (nu,) from an 8-D action, a[:7] in [-1, 1] spanning each arm joint's range
    (0 = the middle of the range) and a[7] the gripper (>= 0: open)."""
    lo, hi = scene.ids().arm_range[:, 0], scene.ids().arm_range[:, 1]
    arm = lo + (action[:7] + 1.0) * 0.5 * (hi - lo)
    finger = jnp.where(action[7] >= 0, scene.FINGER_OPEN, scene.FINGER_SQUEEZE)
    return jnp.concatenate([arm, jnp.stack([finger, finger])])


def ctrl_to_joint_action(ctrl: jax.Array, gripper: jax.Array) -> jax.Array:
    """The inverse of `joint_action_to_ctrl` for the arm: (8,) from ctrl (nu,) and the gripper command."""
    lo, hi = scene.ids().arm_range[:, 0], scene.ids().arm_range[:, 1]
    return jnp.concatenate([2.0 * (ctrl[:7] - lo) / (hi - lo) - 1.0, jnp.reshape(gripper, (1,))])
