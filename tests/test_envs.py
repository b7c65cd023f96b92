"""The MJX tabletop suite. Few compiled functions (each costs tens of seconds on CPU), shared by tests."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import tapjax.envs as envs
from tapjax.data import Episode, read_lerobot, write_lerobot
from tapjax.envs import chains, scene, tasks


@pytest.fixture(scope="module")
def env():
    return envs.make("tabletop")


@pytest.fixture(scope="module")
def reset(env):
    return jax.jit(env.reset, static_argnums=1)


@pytest.fixture(scope="module")
def chain_env():
    return envs.make("tabletop-chain")


def _rollout_fn(env, steps):
    @jax.jit
    def run(keys, task_arg, act_scale):
        s0 = jax.vmap(env.reset)(keys, task_arg)

        def body(s, k):
            a = jax.vmap(env.expert)(s, jax.random.split(k, keys.shape[0]))
            a = a.at[:, :6].multiply(act_scale)
            s2 = jax.vmap(env.step)(s, a)
            s2 = jax.tree.map(lambda o, n: jnp.where(s.done.reshape((-1,) + (1,) * (n.ndim - 1)), o, n), s, s2)
            return s2, (s2.success, s2.info["subtask"] if "subtask" in s2.info else s2.info["steps"],
                        s2.obs["instruction"], s2.done)

        return jax.lax.scan(body, s0, jax.random.split(keys[0], steps))

    return run


def _closing_hand():
    """The arm closing its hand over resting blocks: (model, qpos, ctrl, C MuJoCo's qpos after each
    of 300 physics steps (0.6 s), float64)."""
    m = scene.mj_model()
    qpos = np.asarray(scene.random_qpos(jax.random.key(0)), np.float64)
    ctrl = np.concatenate([scene.HOME_QPOS + np.array([0.2, 0.1, -0.1, 0.1, 0.0, -0.1, 0.2]), [0.0, 0.0]])
    d = mujoco.MjData(m)
    d.qpos[:], d.ctrl[:] = qpos, ctrl
    mujoco.mj_forward(m, d)
    cpu = []
    for _ in range(300):
        mujoco.mj_step(m, d)
        cpu.append(d.qpos.copy())
    return m, qpos, ctrl, np.stack(cpu)


@pytest.mark.slow
def test_mjx_trajectories_agree_with_cpu_mujoco():
    """300 physics steps (0.6 s) of the arm closing its hand over resting blocks, same controls:
    joint angles agree within 2e-3 rad and block positions within 1 mm (float32 MJX vs float64 C)."""
    m, qpos, ctrl, cpu = _closing_hand()
    ix = scene.ids()
    mx = mjx.put_model(m, impl="jax")
    dx = mjx.make_data(mx).replace(qpos=jnp.asarray(qpos, jnp.float32), ctrl=jnp.asarray(ctrl, jnp.float32))
    run = jax.jit(lambda d: jax.lax.scan(lambda x, _: (mjx.step(mx, x), x.qpos), mjx.forward(mx, d), None, length=300))
    _, traj = run(dx)
    traj = np.asarray(traj)
    np.testing.assert_allclose(traj[-1, ix.arm_qpos], cpu[-2, ix.arm_qpos], atol=2e-3)
    for a in ix.block_qpos:
        np.testing.assert_allclose(traj[-1, a : a + 3], cpu[-2, a : a + 3], atol=1e-3)
    assert abs(traj[-1, ix.arm_qpos[0]] - qpos[ix.arm_qpos[0]]) > 0.1  # the arm really moved


def test_warp_physics_agrees_with_cpu_mujoco():
    """The optional Warp backend through the suite's own stepper (`physics.make_stepper(..., "warp")`,
    one call of 300 substeps) on the case above, within the MJX test's tolerances of C MuJoCo.
    Skipped where warp-lang is absent (the test install leaves the `warp` extra out)."""
    from mujoco.mjx import warp as mjxw

    from tapjax.envs import physics

    if not mjxw.WARP_INSTALLED:
        pytest.skip("warp-lang is not installed (pip install 'tapjax[warp]')")
    m, qpos, ctrl, cpu = _closing_hand()
    ix = scene.ids()
    mx = mjx.put_model(m, impl="jax")
    dx = mjx.forward(mx, mjx.make_data(mx).replace(qpos=jnp.asarray(qpos, jnp.float32),
                                                   ctrl=jnp.asarray(ctrl, jnp.float32)))
    step = physics.make_stepper(m, mx, 300, "warp")
    q = np.asarray(jax.jit(jax.vmap(step))(jax.tree.map(lambda x: x[None], dx)).qpos[0])
    np.testing.assert_allclose(q[ix.arm_qpos], cpu[-1, ix.arm_qpos], atol=2e-3)
    for a in ix.block_qpos:
        np.testing.assert_allclose(q[a : a + 3], cpu[-1, a : a + 3], atol=1e-3)
    assert abs(q[ix.arm_qpos[0]] - qpos[ix.arm_qpos[0]]) > 0.1  # the arm really moved


@pytest.mark.slow
def test_c_kinematics_agree_with_mjx_kinematics():
    """The C path that a CPU reset and step use (`physics.make_kinematics(..., "mujoco")`) gives
    every field that `physics.kinematics` (MJX) sets, within float32 rounding (1e-5), batched and
    not; a free joint's quaternion given unnormalised comes back normalised by both."""
    from tapjax.envs import physics

    m = scene.mj_model()
    mx = mjx.put_model(m, impl="jax")
    qpos = jnp.stack([scene.random_qpos(k) for k in jax.random.split(jax.random.key(3), 3)])
    a = scene.ids().block_qpos[0]
    qpos = qpos.at[0, a + 3 : a + 7].multiply(1.7)  # an unnormalised quaternion
    d = jax.vmap(lambda q: mjx.make_data(mx).replace(qpos=q))(qpos)
    c_kin = physics.make_kinematics(m, mx, "mujoco")
    ours = jax.jit(jax.vmap(c_kin))(d)
    ref = jax.jit(jax.vmap(lambda x: physics.kinematics(mx, x)))(d)
    for f in ("qpos", *physics.KINEMATIC_FIELDS):
        np.testing.assert_allclose(getattr(ours, f), getattr(ref, f), atol=1e-5, err_msg=f)
    np.testing.assert_allclose(ours._impl.cinert, ref._impl.cinert, atol=1e-5)
    np.testing.assert_allclose(jnp.linalg.norm(ours.qpos[0, a + 3 : a + 7]), 1.0, atol=1e-6)
    one = jax.jit(c_kin)(jax.tree.map(lambda x: x[1], d))  # no batch axis
    np.testing.assert_allclose(one.site_xpos, ref.site_xpos[1], atol=1e-5)


def test_physics_backend_names_are_checked_and_warp_names_its_extra(monkeypatch):
    from tapjax.envs import physics

    assert physics.resolve("warp") == "warp" and physics.resolve("mujoco") == "mujoco"
    with pytest.raises(ValueError, match="physics: expected one of"):
        physics.resolve("bullet")
    from mujoco.mjx import warp as mjxw

    monkeypatch.setattr(mjxw, "WARP_INSTALLED", False)  # as on a machine without warp-lang
    env = envs.make("tabletop")
    with pytest.raises(ImportError, match=r"tapjax\[warp\]"):
        physics.make_stepper(env.mj_model, env.mjx_model, 2, "warp")


@pytest.mark.slow
def test_each_task_predicate_on_hand_made_states(env):
    ix = scene.ids()
    base = np.array(scene.random_qpos(jax.random.key(1)))
    base[ix.drawer], base[ix.slider], base[ix.switch] = 0.0, 0.0, -scene.SWITCH_ANGLE
    m = env.mjx_model

    @jax.jit
    def judge(qpos, led, light, task):
        d0 = mjx.forward(m, mjx.make_data(m).replace(qpos=jnp.asarray(base)))
        snap = tasks.snapshot(d0, jnp.float32(0.0), jnp.float32(0.0))
        d = mjx.forward(m, mjx.make_data(m).replace(qpos=qpos))
        return tasks.success(task, d, snap, led, light)

    def case(task, edit=lambda q: q, led=0.0, light=0.0):
        q = edit(base.copy())
        return bool(judge(jnp.asarray(q), jnp.float32(led), jnp.float32(light), jnp.int32(tasks.task_index(task))))

    red = ix.block_qpos[0]
    blue = ix.block_qpos[1]

    def lift(q):
        q[red + 2] = 0.12
        return q

    def push_left(q):
        q[red + 1] += 0.07
        return q

    def drawer_open(q):
        q[ix.drawer] = 0.15
        return q

    def slider_left(q):
        q[ix.slider] = 0.11
        return q

    def stacked(q):
        q[red : red + 3] = q[blue : blue + 3] + np.array([0.0, 0.0, 0.05])
        return q

    def in_drawer(q):
        q[ix.drawer] = 0.16
        q[red : red + 3] = [0.56 - 0.16 + 0.08, 0.22, 0.055]
        return q

    assert case("lift_red_block", lift) and not case("lift_red_block") and not case("lift_blue_block", lift)
    assert case("push_red_block_left", push_left) and not case("push_red_block_right", push_left)
    assert not case("push_red_block_left")
    assert case("open_drawer", drawer_open) and not case("open_drawer") and case("close_drawer")
    assert case("move_slider_left", slider_left) and not case("move_slider_left") and case("move_slider_right")
    assert case("turn_on_led", led=1.0) and not case("turn_on_led") and case("turn_off_led")
    assert case("turn_on_light", light=1.0) and not case("turn_on_light") and case("turn_off_light")
    assert case("stack_red_block_on_blue", stacked) and not case("stack_red_block_on_blue")
    assert case("place_red_block_in_drawer", in_drawer) and not case("place_red_block_in_drawer", drawer_open)
    assert not case("place_blue_block_in_drawer", in_drawer)


@pytest.mark.slow
def test_experts_succeed_on_every_task(env):
    """One episode per task (21 episodes, CPU): the full per-task rates (>= 95%) come from
    `python -m eval.env_speed` on a GPU; here every task's expert must succeed at least once."""
    n = len(env.tasks)
    last, _ = _rollout_fn(env, env.max_steps)(jax.random.split(jax.random.key(3), n), jnp.arange(n), 1.0)
    ok = np.asarray(last.success)
    assert ok.all(), [t for t, s in zip(env.tasks, ok) if not s]


@pytest.mark.slow
def test_chain_switches_instruction_on_success_and_stops_on_failure(chain_env):
    run = _rollout_fn(chain_env, chain_env.max_steps)
    keys = jnp.stack([jax.random.key(4), jax.random.key(5)])
    idx = jnp.array([0, 0])
    _, (succ, subtask, tokens, done) = run(keys, idx, jnp.array(1.0))
    succ, subtask, tokens, done = map(np.asarray, (succ, subtask, tokens, done))
    t = int(np.argmax(succ[:, 0]))
    assert succ[t, 0] and subtask[t, 0] == 1 and not done[t, 0]  # the next instruction began
    first, second = chain_env.chains[0][:2]
    assert not np.array_equal(tokens[t - 1, 0], tokens[t, 0]) or first == second
    # Frozen arm (zero motion): the first subtask times out and the chain ends with nothing done.
    last, (succ0, _, _, done0) = run(keys, idx, jnp.array(0.0))
    assert bool(np.asarray(done0)[-1].all()) and int(np.asarray(last.metrics["completed"]).max()) == 0


def test_reset_is_deterministic_per_key(env, reset):
    a, b, c = reset(jax.random.key(6), 3), reset(jax.random.key(6), 3), reset(jax.random.key(7), 3)
    np.testing.assert_array_equal(a.obs["state"], b.obs["state"])
    np.testing.assert_array_equal(a.obs["instruction"], b.obs["instruction"])
    assert not np.allclose(a.obs["state"], c.obs["state"])
    assert a.obs["state"].shape == (scene.OBS_DIM,) and env.obs_token_sizes == (15, 10, 10, 10, 18)
    assert a.obs["instruction"].shape == (384,) and abs(float(jnp.linalg.norm(a.obs["instruction"])) - 1) < 1e-5


def test_nan_action_is_an_error_outside_jit_and_zeroed_inside(env, reset):
    s = reset(jax.random.key(8), 3)
    with pytest.raises(ValueError, match="non-finite"):
        env.step(s, jnp.full((7,), jnp.nan))
    with pytest.raises(ValueError, match=r"action: expected shape \(7,\)"):
        env.step(s, jnp.zeros((6,)))
    s2 = jax.jit(env.step)(s, jnp.full((7,), jnp.nan))
    assert bool(s2.info["nan_action"]) and bool(jnp.all(jnp.isfinite(s2.obs["state"])))


def test_bad_names_and_infeasible_chains_are_named():
    with pytest.raises(ValueError, match="unknown environment"):
        envs.make("kitchen")
    with pytest.raises(ValueError, match="unknown task 'fly'"):
        tasks.task_index("fly")
    with pytest.raises(ValueError, match="unknown config field"):
        envs.make("tabletop", speed=3)
    state = chains.initial_symbolic(np.array(scene.random_qpos(jax.random.key(0))), 0.0)
    state.drawer_open = False
    with pytest.raises(ValueError, match=r"task 2 \(close_drawer\) is not feasible"):
        chains.check_chain([tasks.task_index("open_drawer"), tasks.task_index("close_drawer"),
                            tasks.task_index("close_drawer")], state)


def test_evaluation_chains_are_fixed_and_feasible():
    c = chains.evaluation_chains(50)
    np.testing.assert_array_equal(c, chains.evaluation_chains.__wrapped__(50))
    keys = jax.vmap(chains.scene_key)(jnp.arange(50))
    qpos = np.asarray(jax.vmap(scene.random_qpos)(keys))
    led = np.asarray(jax.vmap(scene.random_led)(keys))
    for i in range(50):
        chains.check_chain(list(c[i]), chains.initial_symbolic(qpos[i], led[i]))
    assert len({tuple(r) for r in c}) > 40  # varied


def test_training_chains_are_not_the_evaluation_chains():
    train, held = chains.evaluation_chains(200, chains.TRAIN_SEED), chains.evaluation_chains(200)
    assert (train != held).any(axis=1).mean() > 0.9  # other task orders ...
    a = np.asarray(scene.random_qpos(chains.scene_key(0, chains.TRAIN_SEED)))
    b = np.asarray(scene.random_qpos(chains.scene_key(0)))
    assert not np.allclose(a, b)  # ... and other scenes
    with pytest.raises(ValueError, match="num_chains"):
        envs.TabletopChain(num_chains=0)


def test_chain_demonstrations_split_into_one_episode_per_subtask():
    """A hand-made record of two chains (8 steps): env 0 did subtasks 0 and 1 and failed subtask 2
    (steps 5-7); env 1 did all of subtask 0 (steps 0-2) and ended there (done at step 3)."""
    from tapjax.envs.demonstrations import segments

    completed_pre = np.array([[0, 0], [0, 0], [0, 0], [1, 1], [1, 1], [2, 1], [2, 1], [2, 1]])
    done_pre = np.zeros((8, 2), bool)
    done_pre[3:, 1] = True
    task = np.array([[4, 9]] * 3 + [[7, 9]] * 2 + [[2, 9]] * 3)
    traj = {"done": done_pre, "completed": completed_pre, "task": task, "paraphrase": task % 3}
    final = np.array([2, 1])
    got = [(list(r), t, p, ok) for r, t, p, ok in segments(traj, final, 0)]
    assert got == [([0, 1, 2], 4, 1, True), ([3, 4], 7, 1, True)]
    got = [(list(r), t, ok) for r, t, _, ok in segments(traj, final, 0, keep_failures=True)]
    assert got[-1] == ([5, 6, 7], 2, False)
    assert [(list(r), t, ok) for r, t, _, ok in segments(traj, final, 1, keep_failures=True)] == [([0, 1, 2], 9, True)]


def test_demonstrations_read_back_exactly(tmp_path):
    rng = np.random.default_rng(0)
    eps = [Episode(rng.normal(size=(n, 7)).astype(np.float32), rng.normal(size=(n, 63)).astype(np.float32),
                   f"open the drawer {i % 2}", bool(i % 3), i, None if i == 1 else rng.random(n) < 0.5)
           for i, n in enumerate([5, 9, 3])]
    path = write_lerobot(tmp_path / "demos", eps, fps=50.0)
    back = read_lerobot(path)
    assert len(back) == 3
    for a, b in zip(eps, back):
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.states, b.states)
        assert (a.instruction, a.success, a.task_index) == (b.instruction, b.success, b.task_index)
        np.testing.assert_array_equal(np.zeros(len(a.actions), bool) if a.perturbed is None else a.perturbed,
                                      b.perturbed)
    write_lerobot(path, eps[:1], fps=50.0)  # replaced as a whole
    assert len(read_lerobot(path)) == 1
    with pytest.raises(ValueError, match="non-finite"):
        write_lerobot(path, [eps[0]._replace(actions=np.full((5, 7), np.nan, np.float32))], fps=50.0)
    assert len(read_lerobot(path)) == 1 and [p.name for p in tmp_path.iterdir()] == ["demos"]
    with pytest.raises(FileNotFoundError, match="info.json"):
        read_lerobot(tmp_path / "missing")


def test_dart_noise_comes_in_bursts_and_is_recorded(env):
    """DART with bursts of 3 noisy steps every 10: each environment's record says exactly that
    pattern (from its own phase); without DART nothing is perturbed."""
    from tapjax.envs.tabletop import expert_rollout

    keys, task_arg = jax.random.split(jax.random.key(5), 3), jnp.array([0, 9, 13])
    run = jax.jit(lambda k, t, dart: expert_rollout(env, k, t, 30, dart, 0.9, 3, 7)[1]["perturbed"])
    pushed = np.asarray(run(keys, task_arg, 0.5))  # (30, 3)
    t = np.arange(30)
    for b in range(3):
        assert any(np.array_equal(pushed[:, b], (t + ph) % 10 < 3) for ph in range(10)), pushed[:, b]
    assert not np.asarray(run(keys, task_arg, 0.0)).any()
    with pytest.raises(ValueError, match="clean steps after every burst"):
        expert_rollout(env, keys, task_arg, 30, 0.5, 0.9, 3, 0)


def test_joint_action_mode_maps_actions_to_joint_targets():
    """action_mode="joint": 8-D actions, a[:7] spanning each arm joint's range, a[7] the gripper."""
    from tapjax.envs import control

    env = envs.make("tabletop", action_mode="joint")
    assert env.action_dim == 8
    ix = scene.ids()
    lo, hi = ix.arm_range[:, 0], ix.arm_range[:, 1]
    ctrl = np.asarray(control.joint_action_to_ctrl(jnp.array([-1, 1, 0, 0, 0, 0, 0, 1.0])))
    np.testing.assert_allclose(ctrl[:2], [lo[0], hi[1]], rtol=1e-6)
    np.testing.assert_allclose(ctrl[2:7], (lo[2:] + hi[2:]) / 2, atol=1e-6)
    assert ctrl[7] == ctrl[8] == scene.FINGER_OPEN
    home = np.concatenate([scene.HOME_QPOS, [scene.FINGER_SQUEEZE] * 2])
    back = np.asarray(control.joint_action_to_ctrl(control.ctrl_to_joint_action(jnp.asarray(home), -1.0)))
    np.testing.assert_allclose(back, home, atol=1e-6)
    with pytest.raises(ValueError, match=r"action: expected shape \(8,\)"):
        env.check_action(jnp.zeros((7,)))
    with pytest.raises(ValueError, match="action_mode"):
        envs.make("tabletop", action_mode="torque")


def test_episodes_render_to_gif_and_mp4(tmp_path):
    """The video writer (frames from MuJoCo's renderer, checked by eye elsewhere): GIF and MP4 read back."""
    import imageio.v3 as iio

    from tapjax.envs.render import save_video

    frames = [np.full((48, 64, 3), 20 * i, np.uint8) for i in range(6)]
    for name in ("ep.gif", "ep.mp4"):
        back = iio.imread(save_video(frames, tmp_path / name))
        assert back.shape[0] == 6 and back.shape[1:3] == (48, 64)


def test_annotated_frames_put_the_latest_decisions_panel_beside_each_scene(monkeypatch):
    """A trace of 8 steps, decisions at steps 0 and 4, rendered every 2 steps: 4 frames (H, 2W, 3),
    the scene on the left, and on the right a panel that changes at the second decision only."""
    from tapjax.envs import render

    def scene(q, led, light, **kw):
        return [np.full((60, 80, 3), 10 * t, np.uint8) for t in range(0, len(q), kw["every"])]

    monkeypatch.setattr(render, "render_frames", scene)  # no OpenGL needed: the scene is a stand-in
    trace = {"qpos": np.zeros((8, 3)), "led": np.zeros(8), "light": np.zeros(8), "subtask": np.zeros(8, int),
             "decision_steps": np.array([0, 4]), "scores": np.array([[0.1, -0.2, 0.3], [-0.3, 0.2, 0.0]]),
             "kept": np.array([[1, 0, 1], [0, 1, 0]], bool), "texts": np.array(["open the drawer"] * 5),
             "threshold": np.float32(0.0)}
    frames = render.annotated_frames(trace, every=2)
    assert len(frames) == 4 and all(f.shape == (60, 160, 3) and f.dtype == np.uint8 for f in frames)
    for f, t in zip(frames, range(0, 8, 2)):
        assert np.all(f[:, :80] == 10 * t)  # the scene, unchanged
    panels = [f[:, 80:] for f in frames]
    assert np.array_equal(panels[0], panels[1]) and np.array_equal(panels[2], panels[3])  # steps 0, 2 | 4, 6
    assert not np.array_equal(panels[1], panels[2])


def test_every_task_is_one_registered_spec():
    """Each task is one TaskSpec in the registry (program, success, precondition, effect, setup,
    instructions); the names, the instruction table and the task index all come from it."""
    from tapjax.envs import language

    assert tasks.TASKS == tuple(tasks.REGISTRY) and len(tasks.TASKS) == 21
    for name, spec in tasks.REGISTRY.items():
        assert spec.name == name and len(spec.program) >= tasks.SETUP_PHASES
        assert language.INSTRUCTIONS[name] == (list(spec.instructions[0]), list(spec.instructions[1]))
    with pytest.raises(ValueError, match="registered twice"):
        tasks.register(tasks.REGISTRY["open_drawer"])
