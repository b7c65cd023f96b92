"""The closed-loop rollout: the authors' execution protocol against its hand-written schedule, the
host and device loops against a plain Python loop, the TapSampling decider's knobs, one vs eight
devices."""

import dataclasses
import json
import os
import pathlib
import subprocess
import sys
import textwrap
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import NamedSharding, PartitionSpec

import configs
import tapjax
from tapjax import envs, policies, rollout as R
from tapjax.rollout import host, loop

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_hi3_plans_follow_the_authors_schedule():
    """`rollout_hi3` with chunks of 10 and c_j the j-th decision of a 12-step cycle: step 1 runs
    c0[0], step 2 (c0[1] + c1[0]) / 2, steps 3..10 (c0[t] + c1[t-1] + c2[t-2]) / 3, step 11
    (c1[9] + c2[8]) / 2, step 12 c2[9]. Chunk j holds 100 j + its index, so each mean is checkable."""
    c = R.RolloutConfig("hi3")
    assert (c.cycle, c.decide_at) == (12, (0, 1, 2))
    chunks = jnp.stack([jnp.broadcast_to((100.0 * j + jnp.arange(10.0))[None, :, None], (1, 10, 2)) for j in range(3)])
    made = jnp.ones((3,), bool)
    want = {0: 0.0, 1: (1 + 100) / 2, 2: (2 + 101 + 200) / 3, 9: (9 + 108 + 207) / 3, 10: (109 + 208) / 2,
            11: 209.0}
    for t, v in want.items():
        np.testing.assert_allclose(R.planned_action(chunks, made, t, c.decide_at, ()), [[v, v]], rtol=1e-6)
    # Only the chunks decided so far count: at step 1 before the second decision, c0[1] alone.
    np.testing.assert_allclose(R.planned_action(chunks, jnp.array([True, False, False]), 1, c.decide_at, ()), [[1, 1]])
    # The gripper dims of the executed action are their sign, 0 -> +1.
    g = jnp.stack([jnp.zeros((1, 10, 2)), -jnp.ones((1, 10, 2)), jnp.ones((1, 10, 2))])
    a = R.planned_action(g, made, 5, c.decide_at, (-1,))  # mean 0 on both dims
    np.testing.assert_allclose(a, [[0.0, 1.0]])
    # ... of the mean of the chunks' continuous grippers, not a vote of their signs: 0.9, -0.2, -0.2 -> +1.
    g = jnp.stack([jnp.full((1, 10, 2), v) for v in (0.9, -0.2, -0.2)])
    np.testing.assert_allclose(R.planned_action(g, made, 5, c.decide_at, (-1,)), [[0.5 / 3, 1.0]], rtol=1e-5)
    chunk = R.RolloutConfig("chunk", execute=5)
    assert (chunk.cycle, chunk.decide_at) == (5, (0,))
    with pytest.raises(ValueError, match="protocol"):
        R.RolloutConfig("hi4")


@pytest.fixture(scope="module")
def short_env():
    return envs.make("tabletop-chain", max_steps=4)


@pytest.fixture(scope="module")
def short_reset_step(short_env):
    """One jitted reset and step for the module (each is a compile of tens of seconds on a CPU)."""
    return jax.jit(short_env.reset), jax.jit(short_env.step)


def test_the_decision_piece_compiles_with_the_processs_decision_options(monkeypatch):
    """host.DECISION_COMPILER_OPTIONS reach the decision piece's compile (the suite's conftest sets
    optimisation level 1 there): an option XLA does not know fails that compile, by its name, and
    with none the same piece computes the decider's chunk."""
    mesh = R.env_mesh(jax.devices()[:1])
    obs, instruction = jnp.arange(6.0).reshape(2, 3), jnp.zeros((2, 4))

    def decide(params, obs, instruction, key, knobs):
        return jnp.broadcast_to(obs[:, :1, None], (2, 10, 7)), {}

    monkeypatch.setattr(host, "DECISION_COMPILER_OPTIONS", {"xla_tapjax_no_such_option": 1})
    monkeypatch.setattr(host, "DECIDES", {})
    piece, _ = host.decide_piece(decide, mesh)
    with pytest.raises(Exception, match="xla_tapjax_no_such_option"):
        piece(None, obs, instruction, jax.random.key(0), jnp.int32(0), None)
    monkeypatch.setattr(host, "DECISION_COMPILER_OPTIONS", {})
    monkeypatch.setattr(host, "DECIDES", {})
    piece, _ = host.decide_piece(decide, mesh)
    chunk, aux = piece(None, obs, instruction, jax.random.key(0), jnp.int32(0), None)
    np.testing.assert_array_equal(chunk[:, 3, 2], [0.0, 3.0])
    assert bool(aux["_ok"].all())


@pytest.mark.slow
def test_the_host_loop_compiles_each_piece_once(short_env):
    """Two protocols, two episode lengths, two batches each: one compiled reset, one act per
    protocol and one decision, whatever the episode length (the pieces' inputs keep one sharding
    from the first call on, and the decision sees one key, not the episode's key array)."""
    env, b = short_env, 4
    keys = jax.random.split(jax.random.key(0), b)
    mesh = host.mesh_of(keys)

    def decide(params, obs, instruction, key, knobs):
        return jnp.zeros((obs.shape[0], 10, 7)) + jax.random.uniform(key, ()), {"u": obs[:, 0]}

    def sizes():
        env_key = (type(env), env.config, mesh)
        acts = {k: f._cache_size() for k, f in host.ACTS.items() if k[:3] == env_key}
        return host.RESETS[env_key]._cache_size() if env_key in host.RESETS else 0, acts

    def everything():
        for protocol, cycles in (("hi3", 1), ("hi3", 2), ("chunk", 2)):
            run = R.make_rollout(env, decide, R.RolloutConfig(protocol, execute=2, num_cycles=cycles, loop="host"))
            for seed in (1, 2):
                _, rec = run(None, keys, jnp.arange(b), jax.random.key(seed))
                assert np.asarray(rec.aux["u"]).shape[1] == b

    # jit caches are shared by every wrapper of one function with the same options, and other tests
    # in this process may have compiled some of these pieces already: count what each pass adds.
    place = jax.jit(loop.place, out_shardings=NamedSharding(mesh, PartitionSpec()))
    resets0, acts0 = sizes()
    places0 = place._cache_size()
    everything()
    decision, _ = host.DECIDES[(decide, mesh)]
    resets1, acts1 = sizes()
    places1 = place._cache_size()
    assert decision._cache_size() == 1  # one decision for both protocols and both episode lengths
    assert places1 - places0 <= 2  # place: at most one per cycle length q (3, 1)
    assert resets1 - resets0 <= 1 and len(acts1) - len(acts0) <= 2
    assert all(n - acts0.get(k, 0) <= 1 for k, n in acts1.items())
    # A second pass, new keys and all, compiles nothing.
    everything()
    assert decision._cache_size() == 1 and place._cache_size() == places1
    assert sizes() == (resets1, acts1)


@pytest.mark.slow
@pytest.mark.parametrize("protocol", ["chunk", "hi3"])
def test_rollout_matches_a_plain_python_loop(short_env, short_reset_step, protocol):
    """4 environments, fixed chunks per decision: the host-loop rollout == env.step in a Python loop
    that executes the protocol's schedule; with "hi3" the one-program device loop gives the same
    record (state, steps, faults, every decision's aux, the trace)."""
    env = short_env
    b = 4
    rc = R.RolloutConfig(protocol, execute=2, num_cycles=2 if protocol == "hi3" else 3, trace=True, loop="host")
    acts = jax.random.uniform(jax.random.key(3), (b, rc.num_decisions, 10, 7), minval=-1, maxval=1)

    def decide(params, obs, instruction, key, knobs):
        chunk = jax.lax.dynamic_index_in_dim(knobs["actions"], knobs["decision"], 1, keepdims=False)
        return chunk, {"first": chunk[:, 0, 0], "decision": jnp.full((obs.shape[0],), knobs["decision"])}

    run = R.make_rollout(env, decide, rc)
    keys = jax.random.split(jax.random.key(0), b)
    last, rec = run(None, keys, jnp.arange(b), jax.random.key(1), {"actions": acts})
    reset, step = short_reset_step
    for i in range(b):
        s = reset(keys[i], i)
        steps = 0
        for n in range(rc.num_cycles):
            sub0 = int(s.info["subtask"])  # a subtask begun mid-cycle waits for the next cycle
            for t in range(rc.cycle):
                made = [n * len(rc.decide_at) + j for j, d in enumerate(rc.decide_at) if d <= t and t - d < 10]
                plan = [np.asarray(acts[i, k, t - rc.decide_at[k - n * len(rc.decide_at)]]) for k in made]
                a = np.mean(plan, axis=0)
                a[-1] = 1.0 if a[-1] >= 0 else -1.0
                if not bool(s.done) and int(s.info["subtask"]) == sub0:
                    s = step(s, jnp.asarray(a))
                    steps += 1
                    np.testing.assert_allclose(rec.trace["qpos"][n * rc.cycle + t, i], s.data.qpos, atol=1e-5)
        np.testing.assert_allclose(last.data.qpos[i], s.data.qpos, atol=1e-5)
        assert int(rec.completed[i]) == int(s.metrics["completed"])
        assert int(rec.steps_at[i].sum()) == steps
    dec = np.asarray(rec.aux["decision"])  # (D, B): decision i's index where it was taken, else 0
    ran = np.all(dec == np.arange(len(dec))[:, None], axis=1)
    assert ran[0] and not ran.all() and np.all(dec[~ran] == 0) and np.all(np.diff(ran.astype(int)) <= 0)
    np.testing.assert_allclose(np.asarray(rec.aux["first"])[ran], np.asarray(acts[:, ran, 0, 0]).T)
    if protocol == "hi3":
        dev_last, dev = R.make_rollout(env, decide, dataclasses.replace(rc, loop="device"))(
            None, keys, jnp.arange(b), jax.random.key(1), {"actions": acts})
        np.testing.assert_allclose(dev_last.data.qpos, last.data.qpos, atol=1e-5)
        for name, a, d in zip(R.Record._fields, rec, dev):
            for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(d)):
                np.testing.assert_allclose(np.asarray(x, float), np.asarray(y, float), atol=1e-5, err_msg=name)


class _Data(NamedTuple):
    qpos: jax.Array


@dataclasses.dataclass(frozen=True)
class _CountingConfig:
    max_steps: int = 30


class _CountingChain:
    """A pure-JAX five-subtask chain (cheap to compile): each step moves x by speed * action[0];
    subtask k succeeds once x >= k + 1, the next begins at once (its step count from 0), as in
    `TabletopChain`. action[1] is the subtask the chunk was decided for: steps that execute a
    chunk planned for another subtask than the current one are counted in metrics["stale"]."""

    config = _CountingConfig()
    max_steps = config.max_steps

    def reset(self, key, task, split=None):
        speed = jnp.asarray([0.25, 0.5, 1 / 3, 0.1])[task]
        info = {"subtask": jnp.int32(0), "steps": jnp.int32(0), "nonfinite": jnp.bool_(False), "speed": speed,
                "led": jnp.float32(0), "light": jnp.float32(0)}
        return self._state(jnp.zeros((1,)), jnp.bool_(False), jnp.bool_(False),
                           {"completed": jnp.int32(0), "stale": jnp.int32(0)}, info)

    def _state(self, x, done, success, metrics, info):
        obs = {"state": jnp.concatenate([x, info["subtask"][None].astype(jnp.float32)]),
               "instruction": jax.nn.one_hot(info["subtask"], 5)}
        return tapjax.envs.tabletop.State(_Data(x), obs, success.astype(jnp.float32), done, success, metrics, info)

    def step(self, s, a):
        sub, steps = s.info["subtask"], s.info["steps"] + 1
        x = s.data.qpos + s.info["speed"] * a[0]
        success = x[0] >= sub + 1 - 1e-4
        last = sub >= 4
        switch = success & ~last
        done = (success & last) | (~success & (steps >= self.max_steps))
        metrics = {"completed": s.metrics["completed"] + success,
                   "stale": s.metrics["stale"] + (jnp.round(a[1]) != sub)}
        info = dict(s.info, subtask=jnp.where(switch, sub + 1, sub), steps=jnp.where(switch, 0, steps))
        return self._state(x, done, success, metrics, info)


def test_a_subtask_that_succeeds_mid_cycle_waits_for_fresh_decisions():
    """As the authors' `rollout_hi3` returns on success and the next subtask starts a new cycle, no
    chunk planned for one subtask runs in the next: subtasks of 4, 2, 3 and 10 steps (speeds 1/4,
    1/2, 1/3, 1/10) each start at a cycle of 12 and take exactly their own steps, no stale step
    runs, the environment does not move while it waits, every chain ends after five cycles, and the
    host and device loops give one record (trace included)."""
    env, b = _CountingChain(), 4

    def decide(params, obs, instruction, key, knobs):  # move 1, and say which subtask this is for
        return jnp.broadcast_to(jnp.stack([jnp.ones(obs.shape[0]), obs[:, 1], jnp.ones(obs.shape[0])], -1)[:, None],
                                (obs.shape[0], 10, 3)), {"taken": jnp.ones(obs.shape[0])}

    rc = R.RolloutConfig("hi3", num_cycles=7, trace=True, loop="host")
    args = (None, jax.random.split(jax.random.key(0), b), jnp.arange(b), jax.random.key(1))
    last, rec = R.make_rollout(env, decide, rc)(*args)
    np.testing.assert_array_equal(rec.completed, 5)
    np.testing.assert_array_equal(rec.steps_at, np.repeat([[4], [2], [3], [10]], 5, axis=1))
    np.testing.assert_array_equal(last.metrics["stale"], 0)
    np.testing.assert_allclose(last.data.qpos[:, 0], 5.0, atol=1e-3)
    np.testing.assert_array_equal(np.asarray(rec.aux["taken"]).sum(0), 5 * 3)  # five cycles of three decisions
    x = np.asarray(rec.trace["qpos"])[:12, :, 0]  # cycle 0: subtask 1 reached at step 3 / 1 / 2 / 9, then still
    for i, n in enumerate((4, 2, 3, 10)):
        np.testing.assert_allclose(x[n - 1:, i], 1.0, atol=1e-4)
        assert np.all(x[: n - 1, i] < 1.0 - 1e-3)
    assert np.all(rec.success)
    dev_last, dev = R.make_rollout(env, decide, dataclasses.replace(rc, loop="device"))(*args)
    for name, a, d in zip(R.Record._fields, rec, dev):
        for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(d)):
            np.testing.assert_allclose(np.asarray(u, float), np.asarray(v, float), atol=1e-5, err_msg=name)
    assert R.rollout_config(env, "hi3", chain=True).num_cycles == 5 * 3  # 30 steps a subtask, each from a cycle start


def test_stop_at_leaves_each_environment_where_its_policy_took_it_after_that_many_steps():
    """stop_at (B,) freezes environment i after stop_at[i] control steps (the states a policy
    visits, for labelling): speeds 1/4, 1/2, 1/3, 1/10 and stops 0, 3, 7, 100. Env 0 never moves;
    env 1 finishes subtask 0 on step 2 (x = 1), waits for the next cycle, and its third step gives
    x = 1.5; env 2 reaches x = 1 on step 3 and x = 2 on step 6, and step 7 gives 2 + 1/3; env 3
    (50 steps for the chain) runs to the end. Host and device loops agree."""
    env, b = _CountingChain(), 4

    def decide(params, obs, instruction, key, knobs):
        return jnp.broadcast_to(jnp.stack([jnp.ones(obs.shape[0]), obs[:, 1], jnp.ones(obs.shape[0])], -1)[:, None],
                                (obs.shape[0], 10, 3)), {}

    rc = R.RolloutConfig("hi3", num_cycles=7, loop="host")
    stop = jnp.array([0, 3, 7, 100], jnp.int32)
    args = (None, jax.random.split(jax.random.key(0), b), jnp.arange(b), jax.random.key(1))
    for which in ("host", "device"):
        last, rec = R.make_rollout(env, decide, dataclasses.replace(rc, loop=which))(*args, stop_at=stop)
        np.testing.assert_allclose(last.data.qpos[:, 0], [0.0, 1.5, 2 + 1 / 3, 5.0], atol=1e-4, err_msg=which)
        np.testing.assert_array_equal(rec.steps_at.sum(1), [0, 3, 7, 50])
        np.testing.assert_array_equal(rec.completed, [0, 1, 2, 5])


def test_the_loop_is_a_checked_choice():
    assert R.RolloutConfig().loop == "auto" and R.default_loop() in ("host", "device")
    with pytest.raises(ValueError, match="loop"):
        R.RolloutConfig(loop="python")


def _tiny_policy(kind="flow"):
    return policies.init_model(configs.get("tiny").policy[kind], 0)


def _tiny_tap():
    t = configs.get("tiny")
    return tapjax.TapModels(verifier=tapjax.verifier.init_model(t.verifier, 1), vae=tapjax.vae.init_model(t.vae, 2))


@pytest.mark.slow
def test_tap_decider_knobs_select_the_base_draw_and_the_lowest():
    pol, tap = _tiny_policy(), _tiny_tap()
    b = 3
    obs = jax.random.normal(jax.random.key(0), (b, pol.config.obs_dim))
    ins = jnp.asarray(tapjax.language.embed(["open the drawer"] * b))
    key = jax.random.key(5)
    sampler = tapjax.SamplerConfig(num_policy=4, num_samples=6, gripper_dims=(-1,))
    dec = R.tap_decider(sampler, pol.config)
    # The decider's own jitted sample_and_select (one compile serves the reference and the decider):
    # every candidate active, so the pool and all its scores come back.
    ref = dec.sample_and_select(tap, obs, ins, key, policy_params=pol, knobs=R.knobs_for(b, R.NEVER, 10))
    assert ref.scores.shape == (b, 10) and bool(jnp.all(jnp.isfinite(ref.scores)))
    # One active candidate and a threshold nothing passes: the base policy's own first draw, its
    # gripper left continuous as `policy_decider` leaves it (the rollout signs after averaging).
    act1, aux1 = dec((pol, tap), obs, ins, key, R.knobs_for(b, R.NEVER, 1))
    np.testing.assert_allclose(act1, ref.candidates[:, 0], atol=1e-5)
    assert not np.all(np.isin(np.asarray(act1[..., -1]), [-1.0, 1.0]))
    assert np.all(np.asarray(aux1["num_kept"]) == 0)
    np.testing.assert_allclose(aux1["selected_score"], ref.scores[:, 0], atol=1e-5)
    # sign -1 with no threshold passed: the lowest-scoring candidate.
    actl, _ = dec((pol, tap), obs, ins, key, R.knobs_for(b, R.NEVER, 10, sign=-1.0))
    low = ref.candidates[jnp.arange(b), jnp.argmin(ref.scores, 1)]
    np.testing.assert_allclose(actl, low, atol=1e-5)
    # Two policies in one decider: environment i keeps policy knobs["policy"][i]'s pool.
    tok = _tiny_policy("token")
    both = jax.jit(R.tap_decider(sampler, (pol.config, tok.config)))
    kn = {**R.knobs_for(b, R.NEVER, 1)._asdict(), "policy": np.array([0, 1, 0], np.int32)}
    act2, _ = both(((pol, tok), tap), obs, ins, key, kn)
    np.testing.assert_allclose(act2[0], act1[0], atol=1e-5)
    np.testing.assert_allclose(act2[2], act1[2], atol=1e-5)
    assert not np.allclose(act2[1], act1[1])


@pytest.mark.slow
@pytest.mark.timeout(1500)  # a child process with eight CPU devices compiling the rollout for two meshes
def test_one_and_eight_devices_give_the_same_rollout():
    """The host loop on one device and the one-program device loop split over eight give one rollout."""
    code = """
        import json, jax, jax.numpy as jnp, numpy as np, configs
        from tapjax import envs, policies, rollout as R
        env = envs.make("tabletop-chain", max_steps=3)
        pol = policies.init_model(configs.get("tiny").policy["flow"], 0)
        out = {}
        for n, loop in ((1, "host"), (8, "device")):
            rc = R.RolloutConfig("chunk", execute=2, num_cycles=2, loop=loop)
            run = R.make_rollout(env, R.policy_decider(pol.config), rc)
            rec = R.run_batched(run, pol, np.arange(8), np.zeros(8, int), None, batch=8,
                                mesh=R.env_mesh(jax.devices()[:n]))
            out[n] = [rec.steps_at.tolist(), rec.completed.tolist()]
        print("RESULT", json.dumps([len(jax.devices()), out]))
    """
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=8".strip()
    env = dict(os.environ, PYTHONPATH=str(ROOT), XLA_FLAGS=flags)
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env, capture_output=True, text=True,
                       timeout=1200, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    ndev, out = json.loads(r.stdout.split("RESULT", 1)[1])
    assert ndev == 8 and out["1"] == out["8"]


def test_batch_size_rounds_up_to_the_mesh_devices():
    one = R.env_mesh(jax.devices()[:1])
    assert [R.batch_size(b, one) for b in (1, 3, 256)] == [1, 3, 256]
    if len(jax.devices()) >= 2:  # CI's host devices: one environment per device at least
        two = R.env_mesh(jax.devices()[:2])
        assert [R.batch_size(b, two) for b in (1, 3, 4)] == [2, 4, 4]
