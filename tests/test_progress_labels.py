"""Progress labels measured in simulation (`tapjax.envs.progress_labels`), the label files built from
the base policy's own states (`tapjax.training.sim_labels`), and the verifier trained on them."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import configs
import tapjax
from tapjax import checkpoint, envs, pretrained
from tapjax.data import Episode, write_lerobot
from tapjax.envs import progress_labels as PL, wrappers
from tapjax.training import sim_labels as SL, verifier as verifier_train


def test_a_label_is_the_change_in_remaining_steps_over_the_task_length():
    # T_rem(s) = 30 of a 60-step task: a chunk after which the expert needs 20 gained 10 steps,
    # +10/60; one after which it needs 40 lost 10, -10/60; success during the chunk (0 left), +30/60.
    lab = PL.progress_labels(jnp.array([30]), jnp.array([[20, 40, 0]]), jnp.array([60]))
    np.testing.assert_allclose(lab, [[10 / 60, -10 / 60, 30 / 60]], rtol=1e-6)
    # A task length of 0 (a state already at its goal) divides by 1, not 0.
    assert np.isfinite(PL.progress_labels(jnp.array([0]), jnp.array([[0]]), jnp.array([0]))).all()


@pytest.fixture(scope="module")
def lift_states():
    """lift_red_block from one scene: the reset state, and the noise-free expert's states after 30
    steps (the hand above the block, the grasp to come) and after 55 (the block in hand, 9 steps
    from success)."""
    env = PL.noise_free(envs.make("tabletop"))
    s = jax.jit(jax.vmap(env.reset, in_axes=(0, None)), static_argnums=1)(jax.random.split(jax.random.key(0), 1),
                                                                          "lift_red_block")
    step, expert = jax.jit(wrappers.batch_step(env)), jax.jit(jax.vmap(env.expert))
    out = {0: s}
    for t in range(55):
        s = step(s, expert(s, jax.random.split(jax.random.key(t), 1)))
        if t + 1 in (30, 55):
            out[t + 1] = s
    return env, jax.tree.map(lambda *x: jnp.concatenate(x), out[0], out[30], out[55])


@pytest.mark.slow
def test_the_experts_chunk_earns_h_over_t_and_a_harmful_chunk_scores_below_zero(lift_states):
    env, states = lift_states
    cap = 100
    t_rem, demo = jax.jit(lambda s: PL.remaining_steps(env, s, cap))(states)
    t_task = t_rem[0]  # the reset state is the task's start
    assert 40 <= int(t_task) <= 100 and int(t_rem[1]) == int(t_task) - 30 and int(t_rem[2]) == int(t_task) - 55
    # Candidates: the expert's own next chunk; the same motion reversed (away from the block); a
    # sweep sideways and down with the gripper closed (into the block the expert is about to grasp).
    away = demo.at[..., :6].multiply(-1.0)
    knock = jnp.zeros_like(demo).at[..., 1].set(1.0).at[..., 2].set(-0.5).at[..., -1].set(-1.0)
    cands = jnp.stack([demo, away, knock], axis=1)
    after = jax.jit(lambda s, c: PL.steps_after_chunks(env, s, c, cap))(states, cands)
    lab = np.asarray(PL.progress_labels(t_rem, after, jnp.full((3,), t_task)))
    h = demo.shape[1]
    # The expert's chunk saves exactly its H steps (deterministic expert), so it earns H / T ...
    np.testing.assert_allclose(lab[:2, 0], h / float(t_task), rtol=1e-6)
    # ... except where the task succeeds inside it: all 9 remaining steps are gained, 9 / T.
    assert int(after[2, 0]) == 0 and lab[2, 0] == pytest.approx(9 / float(t_task))
    # Moving away from the block scores below the expert's chunk, by the steps it costs.
    assert (lab[:2, 1] < lab[:2, 0]).all()
    # The sweep above the block knocks it from where the grasp goes: the expert cannot finish (the
    # cap), a large negative label.
    assert int(after[1, 2]) == cap and lab[1, 2] < -0.5


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    """Random-init tiny models as exports and a small demonstration set of the suite."""
    root = tmp_path_factory.mktemp("sim")
    t = configs.get("tiny")
    meta = lambda m: {"model_config": checkpoint.config_to_dict(m.config), "extra": {}}  # noqa: E731
    models = {"policy-flow": tapjax.policies.init_model(t.policy["flow"], 3), "vae": tapjax.vae.init_model(t.vae, 2),
              "verifier": tapjax.verifier.init_model(t.verifier, 1)}
    for name, m in models.items():
        pretrained.export(root / f"{name}.npz", m, meta(m))
    rng = np.random.default_rng(0)
    eps = [Episode(states=rng.normal(size=(30, 63)).astype(np.float32),
                   actions=np.tanh(rng.normal(size=(30, 7))).astype(np.float32),
                   instruction="open the drawer", task_index=i % 3) for i in range(8)]
    write_lerobot(root / "demos", eps, fps=50.0)
    write_lerobot(root / "other", eps, fps=50.0, robot_type="aloha")
    return root


@pytest.mark.slow
def test_a_label_file_from_the_policys_states_trains_the_verifier(tiny_set):
    # Chain states only (one environment's compiles): a chain's later subtask starts where the last one
    # ended, which is the harder case of the subtask's start state.
    cfg = SL.SimLabelConfig(models=str(tiny_set), out=tiny_set / "labels.npz", task_states=0, chain_states=4,
                            batch=4, num_samples=2, max_visit_chain=12, max_steps=12, cap=240)
    out = SL.generate(cfg)
    d = SL.load(cfg.out, obs_dim=63, action_dim=7, encoder="all-MiniLM-L6-v2")
    s, c = d["labels"].shape
    assert c == 4 + 2 + 1 and d["header"]["sources"] == ["policy"] * 4 + ["posterior"] * 2 + ["expert"]
    assert s == out["header"]["states_kept"] and 1 <= s <= 4 and d["from_chain"].all()
    assert d["candidates"].shape == (s, c, 10, 7)
    # Each label is (T_rem(s) - T_rem(s')) / T with the step counts stored beside it.
    want = (d["t_rem"][:, None] - d["t_after"]) / np.maximum(d["t_task"], 1)[:, None]
    np.testing.assert_allclose(d["labels"], want, rtol=1e-5)
    assert ((0 <= d["t_after"]) & (d["t_after"] <= 240)).all() and (d["t_task"] < 240).all()
    # The trainer mixes them with the demonstration pairs and reports the within-state ranking.
    base = configs.training("verifier", "tiny")
    tc = dataclasses.replace(base, data=str(tiny_set / "demos"), out=tiny_set / "verifier-sim", labels="sim",
                             sim_labels=str(cfg.out), sim_val_fraction=0.0,
                             optim=dataclasses.replace(base.optim, steps=50, steps_per_call=50, eval_every=50,
                                                       checkpoint_every=50, warmup_steps=5))
    summary = verifier_train.train(tc)
    assert np.isfinite(summary["val_sim_l1"]) and "val_sim_rank" in summary
    model, meta = checkpoint.load_model(tc.out / "checkpoints")
    assert meta["extra"]["labels"] == "sim" and meta["extra"]["sim_candidates"] == c
    # Bad input, named: an unknown label source; sim labels for a dataset the simulator did not
    # record; a label file of another observation size.
    with pytest.raises(ValueError, match="labels: expected one of"):
        dataclasses.replace(tc, labels="oracle")
    with pytest.raises(ValueError, match="labels 'sim' needs a label file"):
        dataclasses.replace(tc, sim_labels=None)
    with pytest.raises(ValueError, match="not recorded by the simulator"):
        verifier_train.train(dataclasses.replace(tc, data=str(tiny_set / "other"), out=tiny_set / "v2"))
    bad = {f: d[f] for f in SL.FIELDS}
    bad["obs"] = np.zeros((s, 64), np.float32)
    SL.save(tiny_set / "bad.npz", bad, d["header"])
    with pytest.raises(ValueError, match="observation size 64, the verifier's data 63"):
        verifier_train.train(dataclasses.replace(tc, sim_labels=str(tiny_set / "bad.npz"), out=tiny_set / "v3"))
    with pytest.raises(FileNotFoundError, match="no such sim-label file"):
        SL.load(tiny_set / "missing.npz")
