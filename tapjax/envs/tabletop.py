"""The tabletop environments: pure, jittable and vmappable `reset` / `step`, and the scripted expert.

    env = tapjax.envs.make("tabletop")          # one task an episode
    state = env.reset(key, task="open_drawer")  # a task name or index; random when None
    state = env.step(state, action)             # action (7,) in [-1, 1]; (8,) with action_mode="joint"
    action = env.expert(state, key)

`State` is a pytree (mujoco_playground style): `data` (mjx.Data), `obs` ({"state": (42,),
"tokens": (16,)}), `reward`, `done`, `success`, `metrics`, `info`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from tapjax.envs import chains, control, language, scene, tasks


@struct.dataclass
class State:
    data: mjx.Data
    obs: dict
    reward: jax.Array
    done: jax.Array
    success: jax.Array
    metrics: dict
    info: dict


@dataclasses.dataclass(frozen=True)
class TabletopConfig:
    max_steps: int = 240  # control steps per (sub)task
    substeps: int = 10  # physics steps per control step (timestep 0.002 s: control at 50 Hz)
    instructions: str = "train"  # "train" or "eval" paraphrases
    expert_noise: float = 0.05  # std of the Gaussian noise on the expert's motion commands
    waypoint_jitter: float = 0.004  # metres, uniform, per waypoint and episode
    action_mode: str = "ee"  # "ee": 7-D relative end-effector command; "joint": 8-D joint targets + gripper

    def __post_init__(self):
        if self.max_steps < 1 or self.substeps < 1:
            raise ValueError(f"TabletopConfig: max_steps and substeps must be >= 1, got {self.max_steps}, {self.substeps}")
        if self.instructions not in ("train", "eval"):
            raise ValueError(f"TabletopConfig.instructions: expected 'train' or 'eval', got {self.instructions!r}")
        if self.expert_noise < 0 or self.waypoint_jitter < 0:
            raise ValueError("TabletopConfig: expert_noise and waypoint_jitter must be >= 0")
        if self.action_mode not in ("ee", "joint"):
            raise ValueError(f"TabletopConfig.action_mode: expected 'ee' or 'joint', got {self.action_mode!r}")


class Tabletop:
    """One task an episode; the episode ends on success or after `max_steps` control steps."""

    def __init__(self, config: TabletopConfig = TabletopConfig()):
        self.config = config
        self.mj_model: mujoco.MjModel = scene.mj_model()
        self.mjx_model: mjx.Model = mjx.put_model(self.mj_model, impl="jax")
        self.tasks = tasks.TASKS
        self.max_steps = config.max_steps
        self.action_dim = control.ACTION_DIM if config.action_mode == "ee" else control.JOINT_ACTION_DIM
        self.obs_dim = scene.OBS_DIM
        self.obs_token_sizes = scene.OBS_TOKEN_SIZES
        self.num_tokens = language.MAX_TOKENS
        self.vocab_size = len(language.vocabulary())
        self.dt = self.mj_model.opt.timestep * config.substeps
        self._programs = jax.tree.map(jnp.asarray, tasks.programs())
        table, counts = language.token_table(config.instructions)
        self._tokens, self._token_counts = jnp.asarray(table), jnp.asarray(counts)

    # ---- reset ----

    def _task_from(self, key, task):
        if task is None:
            return jax.random.randint(key, (), 0, tasks.NUM_TASKS)
        if isinstance(task, (str, int, np.integer)):
            return jnp.int32(tasks.task_index(task))
        return jnp.asarray(task, jnp.int32)  # a traced index (e.g. under vmap)

    def _instruction(self, key, task):
        n = self._token_counts[task]
        return self._tokens[task, jax.random.randint(key, (), 0, n)]

    def _begin_task(self, key, d, task, led, light, info):
        """Snapshot, instruction and a fresh expert phase machine for `task`."""
        k_tok, k_jit = jax.random.split(key)
        snap = tasks.snapshot(d, led, light)
        j = self.config.waypoint_jitter
        jitter = jax.random.uniform(k_jit, (tasks.MAX_WAYPOINTS, 3), minval=-j, maxval=j).at[:, 2].set(0.0)
        info = dict(info, task=task, steps=jnp.int32(0), snap=snap, phase=jnp.int32(0), hold=jnp.int32(0),
                    jitter=jitter, tokens=self._instruction(k_tok, task))
        return info

    def _initial(self, key, task, qpos, led):
        m = self.mjx_model
        ix = scene.ids()
        d = mjx.make_data(m)
        ctrl = jnp.concatenate([qpos[ix.arm_qpos], jnp.full((2,), scene.FINGER_OPEN)])
        d = d.replace(qpos=qpos, ctrl=ctrl)
        d = mjx.forward(m, d)
        light = scene.light_state(d.qpos[ix.switch], jnp.float32(0.0))
        pos, rot = control.grip_pose(m, d)
        info = dict(led=led, light=light, button_down=jnp.bool_(False), nan_action=jnp.bool_(False),
                    target_pos=pos, target_rot=rot)
        info = self._begin_task(key, d, task, led, light, info)
        obs = self._obs(d, info)
        zero = jnp.float32(0.0)
        metrics = dict(completed=jnp.int32(0))
        return State(d, obs, zero, jnp.bool_(False), jnp.bool_(False), metrics, info)

    def reset(self, key: jax.Array, task: Any = None) -> State:
        """A random scene where `task` (name, index, or None for a random one) can start."""
        k_task, k_scene, k_rest = jax.random.split(key, 3)
        t = self._task_from(k_task, task)
        qpos, led = tasks.prepare(t, scene.random_qpos(k_scene), scene.random_led(k_scene))
        return self._initial(k_rest, t, qpos, led)

    def _obs(self, d, info):
        return {"state": scene.observation(d, info["led"], info["light"]), "tokens": info["tokens"]}

    # ---- step ----

    def check_action(self, action) -> None:
        if not hasattr(action, "shape") or tuple(action.shape) != (self.action_dim,):
            raise ValueError(f"action: expected shape ({self.action_dim},), got {getattr(action, 'shape', action)!r}")
        if not isinstance(action, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(action))):
            raise ValueError(f"action: contains non-finite values: {np.asarray(action)}")

    def _physics(self, state: State, action: jax.Array):
        m, ix, info = self.mjx_model, scene.ids(), state.info
        finite = jnp.all(jnp.isfinite(action))
        action = jnp.where(finite, jnp.clip(action, -1.0, 1.0), 0.0)
        d = state.data
        pos, rot = control.grip_pose(m, d)
        if self.config.action_mode == "joint":
            tpos, trot = pos, rot  # the Cartesian target follows the arm, ready for a switch of mode
            d = d.replace(ctrl=control.joint_action_to_ctrl(action))
        else:
            tpos, trot = control.step_target(pos, rot, info["target_pos"], info["target_rot"], action)
            d = d.replace(ctrl=control.joint_targets(m, d, tpos, trot, action[6]))
        d = jax.lax.scan(lambda x, _: (mjx.step(m, x), None), d, None, length=self.config.substeps)[0]
        down = d.qpos[ix.button] < scene.BUTTON_PRESSED
        led = jnp.where(down & ~info["button_down"], 1.0 - info["led"], info["led"])
        light = scene.light_state(d.qpos[ix.switch], info["light"])
        info = dict(info, led=led, light=light, button_down=down, nan_action=~finite, target_pos=tpos,
                    target_rot=trot, steps=info["steps"] + 1)
        return d, info

    def _advance_expert(self, d, info):
        target, _, _, tol, hold, _ = self._waypoint(d, info)
        pos, _ = control.grip_pose(self.mjx_model, d)
        near = jnp.linalg.norm(pos - target) < tol
        count = jnp.where(near, info["hold"] + 1, 0)
        advance = count >= hold
        # Every program starts by rising clear (letting go of anything held) and going to the ready
        # pose; the scene is snapshotted again once that is done, so anchors never point at where a
        # dropped block was.
        resnap = advance & (info["phase"] == tasks.SETUP_PHASES - 1)
        fresh = tasks.snapshot(d, info["led"], info["light"])
        snap = jax.tree.map(lambda new, old: jnp.where(resnap, new, old), fresh, info["snap"])
        return dict(info, phase=info["phase"] + advance, hold=jnp.where(advance, 0, count), snap=snap)

    def step(self, state: State, action: jax.Array) -> State:
        """One control step (pure). NaN/inf actions become zero and set info['nan_action']."""
        self.check_action(action)
        d, info = self._physics(state, action)
        info = self._advance_expert(d, info)
        success = tasks.success(info["task"], d, info["snap"], info["led"], info["light"])
        done = success | (info["steps"] >= self.max_steps)
        metrics = dict(state.metrics, completed=state.metrics["completed"] + success.astype(jnp.int32))
        return State(d, self._obs(d, info), success.astype(jnp.float32), done, success, metrics, info)

    # ---- scripted expert ----

    def _waypoint(self, d, info):
        p, t = self._programs, info["task"]
        i = jnp.minimum(info["phase"], p.length[t] - 1)
        snap = info["snap"]
        ref = p.ref[t, i]
        target = snap.anchors[ref] + p.offset[t, i] + info["jitter"][i]
        target = target.at[2].set(jnp.where(p.abs_z[t, i], p.offset[t, i, 2], target[2]))
        base = snap.anchor_yaw[ref]
        block_yaw = jnp.mod(base + jnp.pi / 4, jnp.pi / 2) - jnp.pi / 4  # the nearest face-aligned yaw
        yaw = jnp.select([p.yaw[t, i] == tasks.YAW_BLOCK, p.yaw[t, i] == tasks.YAW_BLOCK_SIDE,
                          p.yaw[t, i] == tasks.YAW_SIDE],
                         [_clear_grasp_yaw(snap, ref, block_yaw), block_yaw + jnp.pi / 2, jnp.pi / 2], 0.0)
        return target, yaw, p.grip[t, i], p.tol[t, i], p.hold[t, i], p.speed[t, i]

    def expert(self, state: State, key: jax.Array) -> jax.Array:
        """The scripted expert's action (action_dim,) for the current task: a waypoint follower on
        privileged state. In joint mode it is the end-effector command turned into joint targets by
        the same differential IK that the end-effector mode runs inside `step`."""
        m, d = self.mjx_model, state.data
        target, yaw, grip, _, _, speed = self._waypoint(d, state.info)
        pos, rot = control.grip_pose(m, d)
        move = jnp.clip((target - pos) / control.POS_SCALE, -speed, speed)
        turn = jnp.clip(control.rotation_error(rot, control.down_rotation(yaw)) / control.ROT_SCALE, -1.0, 1.0)
        noise = self.config.expert_noise * jax.random.normal(key, (6,))
        action = jnp.concatenate([jnp.clip(jnp.concatenate([move, turn]) + noise, -1.0, 1.0), grip[None]])
        if self.config.action_mode == "ee":
            return action
        tpos, trot = control.step_target(pos, rot, pos, rot, action)  # no stored target: start from the pose
        return control.ctrl_to_joint_action(control.integrated_joint_targets(m, d, tpos, trot, grip), grip)


def _clear_grasp_yaw(snap, ref, yaw):
    """Of the two face-aligned grasp yaws (yaw, yaw + pi/2), the one whose open fingers come down
    farther from the other blocks on the table (the fingers spread along the hand's y axis)."""
    rel = snap.block_pos[:, :2] - snap.anchors[ref, :2]  # (3, 2)
    other = (jnp.linalg.norm(rel, axis=-1) > 1e-3) & (snap.block_pos[:, 2] < scene.BLOCK_HALF + 0.01)

    def room(y):
        f = jnp.stack([-jnp.sin(y), jnp.cos(y)])  # the finger axis in the world
        along = jnp.abs(rel @ f)
        across = jnp.abs(rel[:, 0] * f[1] - rel[:, 1] * f[0])
        return jnp.min(jnp.where(other & (across < 0.065), along, 1.0))

    return jnp.where(room(yaw + jnp.pi / 2) > room(yaw), yaw + jnp.pi / 2, yaw)


class TabletopChain(Tabletop):
    """Five-task chains from the fixed evaluation set: on a subtask's success the next instruction
    begins (from wherever the scene now is); a subtask that runs out of `max_steps` ends the chain.

    `reset(key, task=i)` starts evaluation chain i (random when None); `metrics["completed"]` counts
    the subtasks done, `success` is True on a step where a subtask succeeded, `done` when the chain
    is complete or failed. `info["subtask"]` is the index of the current subtask.
    """

    def __init__(self, config: TabletopConfig = TabletopConfig(), num_chains: int = chains.NUM_EVAL_CHAINS):
        super().__init__(config)
        self.chains = chains.evaluation_chains(num_chains)
        self.num_chains = num_chains
        self._chains = jnp.asarray(self.chains)

    def reset(self, key: jax.Array, task: Any = None) -> State:
        k_idx, k_rest = jax.random.split(key)
        if task is None:
            idx = jax.random.randint(k_idx, (), 0, self.num_chains)
        elif isinstance(task, (int, np.integer)) and not isinstance(task, bool):
            if not 0 <= task < self.num_chains:
                raise ValueError(f"task: chain index {task} out of range [0, {self.num_chains})")
            idx = jnp.int32(task)
        elif isinstance(task, str):
            raise ValueError("task: a chain environment takes a chain index, not a task name")
        else:
            idx = jnp.asarray(task, jnp.int32)
        k_scene = chains.scene_key(idx)
        chain = self._chains[idx]
        state = self._initial(k_rest, chain[0], scene.random_qpos(k_scene), scene.random_led(k_scene))
        info = dict(state.info, chain=chain, chain_index=idx, subtask=jnp.int32(0), rng=k_rest)
        return state.replace(info=info)

    def step(self, state: State, action: jax.Array) -> State:
        self.check_action(action)
        d, info = self._physics(state, action)
        info = self._advance_expert(d, info)
        success = tasks.success(info["task"], d, info["snap"], info["led"], info["light"])
        completed = state.metrics["completed"] + success.astype(jnp.int32)
        last = info["subtask"] >= chains.CHAIN_LENGTH - 1
        timeout = info["steps"] >= self.max_steps
        done = (success & last) | (~success & timeout)
        # On success (and not the last subtask) the next instruction begins from the current scene.
        nxt = jnp.minimum(info["subtask"] + 1, chains.CHAIN_LENGTH - 1)
        begun = self._begin_task(jax.random.fold_in(info["rng"], nxt), d, info["chain"][nxt], info["led"],
                                 info["light"], dict(info, subtask=nxt))
        switch = success & ~last
        info = jax.tree.map(lambda a, b: jnp.where(switch, a, b), begun, info)
        metrics = dict(state.metrics, completed=completed)
        return State(d, self._obs(d, info), success.astype(jnp.float32), done, success, metrics, info)


def expert_rollout(env: Tabletop, keys: jax.Array, task_arg: jax.Array, steps: int):
    """The scripted expert in B environments for `steps` control steps (not jitted; jit the caller).

    Environments that are done stay frozen. Returns (last state, (obs["state"] (steps, B, O), actions
    (steps, B, 7), done-before-the-step (steps, B))).
    """
    s0 = jax.vmap(env.reset)(keys, task_arg)

    def body(s, k):
        a = jax.vmap(env.expert)(s, jax.random.split(k, keys.shape[0]))
        s2 = jax.vmap(env.step)(s, a)
        s2 = jax.tree.map(lambda old, new: jnp.where(s.done.reshape((-1,) + (1,) * (new.ndim - 1)), old, new), s, s2)
        return s2, (s.obs["state"], a, s.done)

    return jax.lax.scan(body, s0, jax.random.split(keys[0], steps))
