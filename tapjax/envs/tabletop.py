"""The tabletop environments: pure, jittable and vmappable `reset` / `step`, and the scripted expert.

    env = tapjax.envs.make("tabletop")          # one task an episode
    state = env.reset(key, task="open_drawer")  # a task name or index; random when None
    state = env.step(state, action)             # action (7,) in [-1, 1]; (8,) with action_mode="joint"
    action = env.expert(state, key)

`State` is a pytree (mujoco_playground style): `data` (mjx.Data), `obs` ({"state": (63,),
"instruction": (384,) the instruction's sentence embedding}), `reward`, `done`, `success`, `metrics`,
`info` (info["paraphrase"] indexes `language.paraphrases(split)[task]`).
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

from tapjax.envs import chains, control, language, physics, scene, tasks, wrappers
from tapjax.language import check_encoder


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
    instructions: str = "train"  # the default paraphrase split of `reset`: "train" or "eval" (held out)
    expert_noise: float = 0.05  # std of the Gaussian noise on the expert's motion commands
    waypoint_jitter: float = 0.004  # metres, uniform, per waypoint and episode
    action_mode: str = "ee"  # "ee": 7-D relative end-effector command; "joint": 8-D joint targets + gripper
    physics: str = "auto"  # "mjx", "mujoco" (C MuJoCo through a callback: fast on a CPU) or "auto" (see physics.py)
    encoder: str = "all-MiniLM-L6-v2"  # the sentence encoder of obs["instruction"] (tapjax.language)

    def __post_init__(self):
        if self.max_steps < 1 or self.substeps < 1:
            raise ValueError(f"TabletopConfig: max_steps and substeps must be >= 1, got {self.max_steps}, "
                             f"{self.substeps}")
        if self.instructions not in ("train", "eval"):
            raise ValueError(f"TabletopConfig.instructions: expected 'train' or 'eval', got {self.instructions!r}")
        if self.expert_noise < 0 or self.waypoint_jitter < 0:
            raise ValueError("TabletopConfig: expert_noise and waypoint_jitter must be >= 0")
        if self.action_mode not in ("ee", "joint"):
            raise ValueError(f"TabletopConfig.action_mode: expected 'ee' or 'joint', got {self.action_mode!r}")
        check_encoder(self.encoder)
        if self.physics not in physics.BACKENDS:
            raise ValueError(f"TabletopConfig.physics: expected one of {physics.BACKENDS}, got {self.physics!r}")


class Tabletop:
    """One task an episode; the episode ends on success or after `max_steps` control steps."""

    def __init__(self, config: TabletopConfig = TabletopConfig()):
        self.config = config
        self.mj_model: mujoco.MjModel = scene.mj_model()
        # On this process's device: MJX's default is jax.devices()[0], another process's in a
        # multi-process run (tapjax.distributed), which a jitted step cannot close over.
        self.mjx_model: mjx.Model = mjx.put_model(self.mj_model, device=jax.local_devices()[0], impl="jax")
        self.tasks = tasks.TASKS
        self.max_steps = config.max_steps
        self.action_dim = control.ACTION_DIM if config.action_mode == "ee" else control.JOINT_ACTION_DIM
        self.obs_dim = scene.OBS_DIM
        self.obs_token_sizes = scene.OBS_TOKEN_SIZES
        self.instruction_dim = check_encoder(config.encoder)
        self.dt = self.mj_model.opt.timestep * config.substeps
        self.physics = physics.resolve(config.physics)
        self.advance = physics.make_stepper(self.mj_model, self.mjx_model, config.substeps, self.physics)
        self.kinematics = physics.make_kinematics(self.mj_model, self.mjx_model, self.physics)
        self._programs = jax.tree.map(jnp.asarray, tasks.programs())
        tables = [language.embedding_table(split, config.encoder) for split in language.SPLITS]
        p = max(v.shape[1] for v, _ in tables)
        pad = lambda v: np.concatenate([v, np.repeat(v[:, -1:], p - v.shape[1], 1)], 1)  # noqa: E731
        self._vectors = jnp.asarray(np.stack([pad(v) for v, _ in tables]))  # (split, task, paraphrase, E)
        self._paraphrases = jnp.asarray(np.stack([c for _, c in tables]))  # (split, task)
        self.default_split = language.SPLITS.index(config.instructions)

    # ---- reset ----

    def _task_from(self, key, task):
        """(task index, out-of-range flag): a name or int is checked here; a traced index is clamped
        and flagged (the episode then ends at once, failed)."""
        if task is None:
            return jax.random.randint(key, (), 0, tasks.NUM_TASKS), jnp.bool_(False)
        if isinstance(task, (str, int, np.integer)) and not isinstance(task, bool):
            return jnp.int32(tasks.task_index(task)), jnp.bool_(False)
        _check_index_dtype("task", task)
        t = jnp.asarray(task, jnp.int32)  # a traced index (e.g. under vmap)
        return jnp.clip(t, 0, tasks.NUM_TASKS - 1), (t < 0) | (t >= tasks.NUM_TASKS)

    def instruction_text(self, task: int, paraphrase: int, split: int | None = None) -> str:
        """The instruction of (task, paraphrase) in `split` (0 train, 1 eval; default: the config's)."""
        split = self.default_split if split is None else int(split)
        return language.instruction_text(int(task), language.SPLITS[split], int(paraphrase))

    def _split_from(self, split):
        if split is None:
            return jnp.int32(self.default_split)
        if isinstance(split, str):
            if split not in language.SPLITS:
                raise ValueError(f"split: expected one of {language.SPLITS}, got {split!r}")
            return jnp.int32(language.SPLITS.index(split))
        if isinstance(split, (int, np.integer)) and not isinstance(split, bool):
            if not 0 <= split < len(language.SPLITS):
                raise ValueError(f"split: expected 0 (train) or 1 (eval), got {split}")
            return jnp.int32(split)
        _check_index_dtype("split", split)
        return jnp.clip(jnp.asarray(split, jnp.int32), 0, len(language.SPLITS) - 1)

    def _begin_task(self, key, d, task, led, light, info):
        """Snapshot, instruction and a fresh expert phase machine for `task`."""
        k_tok, k_jit = jax.random.split(key)
        snap = tasks.snapshot(d, led, light)
        j = self.config.waypoint_jitter
        jitter = jax.random.uniform(k_jit, (tasks.MAX_WAYPOINTS, 3), minval=-j, maxval=j).at[:, 2].set(0.0)
        info = dict(info, task=task, steps=jnp.int32(0), snap=snap, phase=jnp.int32(0), hold=jnp.int32(0),
                    jitter=jitter, paraphrase=jax.random.randint(k_tok, (), 0, self._paraphrases[info["split"], task]))
        return info

    def _initial(self, key, task, qpos, led, split, bad_task):
        m = self.mjx_model
        ix = scene.ids()
        d = mjx.make_data(m)
        ctrl = jnp.concatenate([qpos[ix.arm_qpos], jnp.full((2,), scene.FINGER_OPEN)])
        d = d.replace(qpos=qpos, ctrl=ctrl)
        d = self.kinematics(d)  # what the observation, the controller and the predicates read
        light = scene.light_state(d.qpos[ix.switch], jnp.float32(0.0))
        pos, rot = control.grip_pose(m, d)
        info = dict(led=led, light=light, button_down=jnp.bool_(False), nan_action=jnp.bool_(False),
                    nonfinite=jnp.bool_(False), bad_task=bad_task, split=split, target_pos=pos, target_rot=rot)
        info = self._begin_task(key, d, task, led, light, info)
        obs = self._obs(d, info)
        zero = jnp.float32(0.0)
        metrics = dict(completed=jnp.int32(0))
        # A traced task index out of range cannot raise: the episode is flagged and ends at once, failed.
        return State(d, obs, zero, bad_task, jnp.bool_(False), metrics, info)

    def reset(self, key: jax.Array, task: Any = None, split: Any = None) -> State:
        """A random scene where `task` (name, index, or None for a random one) can start, with an
        instruction of `split` ("train" / 0, "eval" / 1; None: the config's `instructions`)."""
        k_task, k_scene, k_rest = jax.random.split(key, 3)
        t, bad = self._task_from(k_task, task)
        qpos, led = tasks.prepare(t, scene.random_qpos(k_scene), scene.random_led(k_scene))
        return self._initial(k_rest, t, qpos, led, self._split_from(split), bad)

    def _obs(self, d, info):
        return {"state": scene.observation(d, info["led"], info["light"]),
                "instruction": self._vectors[info["split"], info["task"], info["paraphrase"]]}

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
        d = self.advance(d)
        # A non-finite physics state (a blown-up solve, NaN injected into qpos / qvel) ends the
        # episode as failed and is flagged; the state is kept finite so NaN never reaches a model.
        bad = ~(jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))) | info["nonfinite"]
        d = jax.tree.map(lambda new, old: jnp.where(bad, old, new) if jnp.issubdtype(new.dtype, jnp.floating) else new,
                         d, state.data)
        d = d.replace(qpos=jnp.nan_to_num(d.qpos), qvel=jnp.nan_to_num(d.qvel))
        down = d.qpos[ix.button] < scene.BUTTON_PRESSED
        led = jnp.where(down & ~info["button_down"], 1.0 - info["led"], info["led"])
        light = scene.light_state(d.qpos[ix.switch], info["light"])
        info = dict(info, led=led, light=light, button_down=down, nan_action=~finite, target_pos=tpos,
                    target_rot=trot, steps=info["steps"] + 1, nonfinite=bad)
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
        """One control step (pure). NaN/inf actions become zero and set info['nan_action']; a
        non-finite physics state ends the episode as failed and sets info['nonfinite']."""
        self.check_action(action)
        d, info = self._physics(state, action)
        info = self._advance_expert(d, info)
        success = tasks.success(info["task"], d, info["snap"], info["led"], info["light"]) & ~info["nonfinite"]
        done = success | (info["steps"] >= self.max_steps) | info["nonfinite"]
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


def _check_index_dtype(name: str, x) -> None:
    """An index array must be integer (a float 2.7 silently meaning 2 is refused)."""
    dtype = getattr(x, "dtype", None)
    if dtype is None or not jnp.issubdtype(dtype, jnp.integer):
        raise ValueError(f"{name}: expected an int, a name or an integer array, got {x!r}")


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
    is complete or failed. `info["subtask"]` is the index of the current subtask. `seed`
    chains.TRAIN_SEED gives the training chains of demonstration collection instead of the
    evaluation set. `tapjax.rollout` holds an environment whose subtask changed until its next
    execution cycle, so each subtask starts with fresh decisions (as the authors' `rollout_hi3`).
    """

    def __init__(self, config: TabletopConfig = TabletopConfig(), num_chains: int = chains.NUM_EVAL_CHAINS,
                 seed: int = chains.SEED):
        super().__init__(config)
        if num_chains < 1:
            raise ValueError(f"num_chains: expected >= 1, got {num_chains}")
        self.chains = chains.evaluation_chains(num_chains, seed)
        self.num_chains = num_chains
        self.seed = seed
        self._chains = jnp.asarray(self.chains)

    def reset(self, key: jax.Array, task: Any = None, split: Any = None) -> State:
        k_idx, k_rest = jax.random.split(key)
        bad = jnp.bool_(False)
        if task is None:
            idx = jax.random.randint(k_idx, (), 0, self.num_chains)
        elif isinstance(task, (int, np.integer)) and not isinstance(task, bool):
            if not 0 <= task < self.num_chains:
                raise ValueError(f"task: chain index {task} out of range [0, {self.num_chains})")
            idx = jnp.int32(task)
        elif isinstance(task, str):
            raise ValueError("task: a chain environment takes a chain index, not a task name")
        else:
            _check_index_dtype("task", task)
            raw = jnp.asarray(task, jnp.int32)
            idx, bad = jnp.clip(raw, 0, self.num_chains - 1), (raw < 0) | (raw >= self.num_chains)
        k_scene = chains.scene_key(idx, self.seed)
        chain = self._chains[idx]
        state = self._initial(k_rest, chain[0], scene.random_qpos(k_scene), scene.random_led(k_scene),
                              self._split_from(split), bad)
        info = dict(state.info, chain=chain, chain_index=idx, subtask=jnp.int32(0), rng=k_rest)
        return state.replace(info=info)

    def step(self, state: State, action: jax.Array) -> State:
        self.check_action(action)
        d, info = self._physics(state, action)
        info = self._advance_expert(d, info)
        success = tasks.success(info["task"], d, info["snap"], info["led"], info["light"]) & ~info["nonfinite"]
        completed = state.metrics["completed"] + success.astype(jnp.int32)
        last = info["subtask"] >= chains.CHAIN_LENGTH - 1
        timeout = info["steps"] >= self.max_steps
        done = (success & last) | (~success & timeout) | info["nonfinite"]
        # On success (and not the last subtask) the next instruction begins from the current scene.
        nxt = jnp.minimum(info["subtask"] + 1, chains.CHAIN_LENGTH - 1)
        begun = self._begin_task(jax.random.fold_in(info["rng"], nxt), d, info["chain"][nxt], info["led"],
                                 info["light"], dict(info, subtask=nxt))
        switch = success & ~last
        info = jax.tree.map(lambda a, b: jnp.where(switch, a, b), begun, info)
        metrics = dict(state.metrics, completed=completed)
        return State(d, self._obs(d, info), success.astype(jnp.float32), done, success, metrics, info)


def check_dart_bursts(on: int, off: int) -> None:
    """DART bursts need steps >= 0 and clean steps after every burst (off > 0 when on > 0)."""
    if on < 0 or off < 0 or (on > 0 and off == 0):
        raise ValueError(f"dart_on, dart_off: expected steps >= 0, and clean steps after every burst (dart_off > 0) "
                         f"when bursts are on, got {on}, {off}")


def dart_perturb(a, noise, scale, phase, t, key, rho: float, on: int, off: int):
    """One step of DART noise: a (B, A) the expert's actions, noise (B, 6) the AR(1) state, scale
    (B, 1), phase (B,) int, t the step. Returns (executed (B, A), perturbed (B,) bool, new noise):
    the first six (motion) dims get the noise, clipped to [-1, 1], on burst steps ((t + phase) mod
    (on + off) < on; every step when on = 0) of environments with scale > 0."""
    noise = rho * noise + jnp.sqrt(1 - rho**2) * scale * jax.random.normal(key, noise.shape)
    burst = (t + phase) % (on + off) < on if on else jnp.ones(a.shape[:1], bool)
    pushed = burst & (scale[:, 0] > 0)
    pad = jnp.zeros((a.shape[0], a.shape[1] - 6), a.dtype)
    noisy = jnp.where(jnp.arange(a.shape[1]) < 6, jnp.clip(a + jnp.concatenate([noise, pad], 1), -1.0, 1.0), a)
    return jnp.where(pushed[:, None], noisy, a), pushed, noise


def expert_rollout(env: Tabletop, keys: jax.Array, task_arg: jax.Array, steps: int, dart: float = 0.0,
                   dart_rho: float = 0.9, dart_on: int = 5, dart_off: int = 20):
    """The scripted expert in B environments for `steps` control steps (not jitted; jit the caller).

    With `dart` > 0 the executed motion is the expert's plus temporally correlated noise (DART:
    the demonstrations visit states off the expert's path, labelled with the expert's correction):
    n_t = rho n_{t-1} + sqrt(1 - rho^2) sigma_e eps_t on the six motion dims, with a scale sigma_e
    drawn uniformly in [0, dart] per episode (so clean and perturbed episodes are mixed); the
    gripper command is never perturbed. The recorded action is the expert's own.

    With `dart_on` > 0 the noise is executed in bursts: `dart_on` noisy steps, then `dart_off` clean
    ones, repeating, from a random phase per environment. A policy that runs its chunks open loop
    needs chunk labels that are the expert's open-loop plan: inside a burst the expert's later
    actions correct pushes that open-loop execution never gets, so chunks that span a burst step
    are not training targets (`traj["perturbed"]`, `Episode.perturbed`); the clean steps after a
    burst start from the off-path states DART is for. dart_on = 0: noise on every step (DART's
    original, for one-step policies).

    Works for a chain environment too: the expert follows each subtask's program in turn.
    Environments that are done stay frozen. Returns (last state, traj), traj a dict of per-step
    arrays taken before each step: "state" obs["state"] (steps, B, O), "action" the expert's
    (steps, B, A), "done" (steps, B), "completed" subtasks done so far (steps, B), "task" and
    "paraphrase" of the current instruction (steps, B), "perturbed" (steps, B) whether noise was
    added to this step's executed motion.
    """
    if (not isinstance(dart, jax.Array) and dart < 0) or not 0 <= dart_rho < 1:  # dart may be traced
        raise ValueError(f"dart: expected a noise scale >= 0 and 0 <= dart_rho < 1, got {dart}, {dart_rho}")
    check_dart_bursts(dart_on, dart_off)
    b = keys.shape[0]
    s0 = jax.vmap(env.reset)(keys, task_arg)
    step = wrappers.batch_step(env)
    scale = dart * jax.random.uniform(jax.random.fold_in(keys[0], 17), (b, 1))
    phase = jax.random.randint(jax.random.fold_in(keys[0], 18), (b,), 0, max(dart_on + dart_off, 1))

    def body(carry, xs):
        (s, noise), (k, t) = carry, xs
        k_exp, k_noise = jax.random.split(k)
        a = jax.vmap(env.expert)(s, jax.random.split(k_exp, b))
        executed, pushed, noise = dart_perturb(a, noise, scale, phase, t, k_noise, dart_rho, dart_on, dart_off)
        rec = dict(state=s.obs["state"], action=a, done=s.done, completed=s.metrics["completed"],
                   task=s.info["task"], paraphrase=s.info["paraphrase"], perturbed=pushed)
        return (step(s, executed), noise), rec

    (last, _), traj = jax.lax.scan(body, (s0, jnp.zeros((b, 6))), (jax.random.split(keys[0], steps), jnp.arange(steps)))
    return last, traj
