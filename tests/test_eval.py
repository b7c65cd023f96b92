"""The closed-loop evaluation: the rollout against a plain loop, one vs eight devices, the knob
decider against `make_sample_and_select`, the bootstrap, the OOD chunks, and every experiment on
tiny random-weight models (well-formed output)."""

import dataclasses
import json
import os
import pathlib
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import configs
import tapjax
from eval import experiments as X
from eval import report, stats
from eval import rollout as R
from tapjax import checkpoint, envs, policies, progress

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_bootstrap_ci_hand_cases():
    assert stats.bootstrap_ci(np.full(10, 3.0)) == (3.0, 3.0)
    lo, hi = stats.bootstrap_ci(np.array([0.0, 1.0] * 50), num_resamples=4000)
    # Normal approximation: 0.5 +- 1.96 * 0.5 / sqrt(100) = [0.402, 0.598].
    assert abs(lo - 0.402) < 0.03 and abs(hi - 0.598) < 0.03
    with pytest.raises(ValueError, match="NaN"):
        stats.bootstrap_ci(np.array([1.0, np.nan]))
    s = stats.chain_stats(np.array([0, 5, 5, 2]))
    assert s["avg_len"] == 3.0 and s["success_at"] == [0.75, 0.75, 0.5, 0.5, 0.5] and s["episodes"] == 4


def test_rank_corr():
    assert stats.rank_corr([1, 2, 3], [0, 0, 1]) > 0.8
    assert stats.rank_corr([1, 2, 3], [3, 2, 1]) == pytest.approx(-1.0)
    assert np.isnan(stats.rank_corr([1, 2, 3], [1, 1, 1]))


def test_ensemble_action_averages_the_overlapping_plans():
    # q = 3 chunks of H = 4, execute 2: at step j chunk i planned index 2 i + j (valid while < 4).
    buf = jnp.stack([jnp.full((1, 4, 2), v) + jnp.arange(4.0)[None, :, None] for v in (0.0, 10.0, 20.0)])
    filled = jnp.array([True, True, True])
    a0 = R.ensemble_action(buf, filled, 0, 2, ())  # chunk 0 idx 0 (0), chunk 1 idx 2 (12); chunk 2 idx 4 is out
    np.testing.assert_allclose(a0, [[6.0, 6.0]])
    a1 = R.ensemble_action(buf, jnp.array([True, False, False]), 1, 2, ())
    np.testing.assert_allclose(a1, [[1.0, 1.0]])


@pytest.fixture(scope="module")
def short_env():
    return envs.make("tabletop-chain", max_steps=4)


def test_rollout_matches_a_plain_python_loop(short_env):
    """4 environments, 3 decisions of 2 steps with fixed actions: the jitted rollout == env.step in a loop."""
    env = short_env
    b, d, e = 4, 3, 2
    acts = jax.random.uniform(jax.random.key(3), (b, d, 10, 7), minval=-1, maxval=1)

    def decide(params, obs, tokens, key, knobs):
        return jax.lax.dynamic_index_in_dim(knobs["actions"], knobs["decision"], 1, keepdims=False), {}

    run = R.make_rollout(env, decide, R.RolloutConfig(execute=e, num_decisions=d))
    keys = jax.random.split(jax.random.key(0), b)
    last, rec = run(None, keys, jnp.arange(b), jax.random.key(1), {"actions": acts})
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    for i in range(b):
        s = reset(keys[i], i)
        steps = 0
        for j in range(d):
            for t in range(e):
                if not bool(s.done):
                    s = step(s, acts[i, j, t])
                    steps += 1
        np.testing.assert_allclose(last.data.qpos[i], s.data.qpos, atol=1e-5)
        assert int(rec.completed[i]) == int(s.metrics["completed"])
        assert int(rec.steps_at[i].sum()) == steps


def _tiny_policy(kind="flow"):
    c = configs.training(f"policy-{kind}", "tiny").model
    return policies.init_model(c, 0)


def _tiny_tap():
    c = configs.training("verifier", "tiny").model
    return tapjax.TapModels(verifier=tapjax.verifier.init_model(c, 1), vae=tapjax.vae.init_model(configs.get("tiny").vae, 2))


def test_arm_decider_equals_make_sample_and_select():
    pol, tap = _tiny_policy(), _tiny_tap()
    b = 3
    obs = jax.random.normal(jax.random.key(0), (b, pol.config.obs_dim))
    tok = jnp.ones((b, 16), jnp.int32)
    key = jax.random.key(5)
    sampler = tapjax.SamplerConfig(num_policy=4, num_samples=6, threshold=0.0, gripper_dims=(-1,))
    ref = tapjax.make_sample_and_select(sampler, policies.policy_fn(pol.config))(tap, obs, tok, key, None, pol)
    dec = R.arm_decider(pol.config, 4, 6)
    act, aux = jax.jit(dec)((pol, tap), obs, tok, key, jax.tree.map(jnp.asarray, R.knobs_for(b, 0.0, 10)))
    np.testing.assert_allclose(act, ref.action, atol=1e-5)
    # Knob n = 1 leaves only the first policy chunk: the base policy's own draw, gripper binarised.
    act1, aux1 = jax.jit(dec)((pol, tap), obs, tok, key, jax.tree.map(jnp.asarray, R.knobs_for(b, R.NEVER, 1)))
    np.testing.assert_allclose(act1, tapjax.selection.binarize(ref.candidates[:, 0], (-1,)), atol=1e-5)
    assert np.all(np.asarray(aux1["num_kept"]) == 0)  # none passes NEVER: the best valid one is returned
    np.testing.assert_allclose(aux1["selected_score"], ref.scores[:, 0], atol=1e-5)
    # sign -1 with no threshold passed: the lowest-scoring candidate.
    actl, _ = jax.jit(dec)((pol, tap), obs, tok, key, jax.tree.map(jnp.asarray, R.knobs_for(b, R.NEVER, 10, sign=-1.0)))
    low = ref.candidates[jnp.arange(b), jnp.argmin(ref.scores, 1)]
    np.testing.assert_allclose(actl, tapjax.selection.binarize(low, (-1,)), atol=1e-5)


@pytest.mark.timeout(1500)  # two child processes, each compiling the rollout
def test_one_and_eight_devices_give_the_same_rollout():
    code = """
        import json, jax, jax.numpy as jnp, numpy as np, configs
        from eval import rollout as R
        from tapjax import envs, policies
        env = envs.make("tabletop-chain", max_steps=3)
        pol = policies.init_model(configs.training("policy-flow", "tiny").model, 0)
        run = R.make_rollout(env, R.policy_decider(pol.config), R.RolloutConfig(execute=2, num_decisions=2))
        rec = R.run_batched(run, pol, np.arange(8), np.zeros(8, int), None, batch=8)
        print("RESULT", json.dumps([len(jax.devices()), rec.steps_at.tolist(), rec.completed.tolist()]))
    """
    out = {}
    for n in (1, 8):
        env = dict(os.environ, PYTHONPATH=str(ROOT), XLA_FLAGS=f"--xla_force_host_platform_device_count={n}")
        r = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env, capture_output=True, text=True,
                           timeout=900, cwd=ROOT)
        assert r.returncode == 0, r.stderr[-3000:]
        ndev, steps, comp = json.loads(r.stdout.split("RESULT", 1)[1])
        assert ndev == n
        out[n] = (steps, comp)
    assert out[1] == out[8]


# ---- the experiments on tiny random-weight models ----

@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory):
    """A training-run-shaped folder: random-init models (exported) and a small synthetic demo set."""
    from tapjax.data import Episode
    from tapjax.data.lerobot import write_lerobot

    root = tmp_path_factory.mktemp("models")
    env = envs.make("tabletop")
    meta = lambda m: {"model_config": checkpoint.config_to_dict(m.config), "extra": {}}  # noqa: E731
    for kind in ("flow", "token"):
        m = _tiny_policy(kind)
        checkpoint.export_model(root / f"policy-{kind}", m, meta(m))
    tap = _tiny_tap()
    checkpoint.export_model(root / "vae", tap.vae, meta(tap.vae))
    checkpoint.export_model(root / "verifier", tap.verifier, meta(tap.verifier))
    rng = np.random.default_rng(0)
    eps = [Episode(states=rng.normal(size=(40, env.obs_dim)).astype(np.float32),
                   actions=np.tanh(rng.normal(size=(40, 7))).astype(np.float32),
                   instruction="open the drawer", task_index=i % 3) for i in range(12)]
    write_lerobot(root / "demos", eps, fps=50.0)
    return root


@pytest.mark.timeout(1800)  # a handful of rollout compilations on two CPU cores
def test_every_experiment_writes_well_formed_output(tiny_models, tmp_path):
    cfg = X.ExperimentConfig("tiny", models=tiny_models, out=tmp_path, policies=("flow",), max_steps=3, chains=4, ablation_chains=2,
                             tune_chains=2, soak_chains=4, batch=4, mmd_states=2, mmd_samples=8, diagnosis_states=2,
                             latents=(8,), latent_steps=4, retries=2, sample_counts=(4, 10, 12), step_count_k=2)
    out = X.run(cfg)
    assert set(out) == set(X.EXPERIMENTS)
    for name in X.EXPERIMENTS:
        for ext in ("json", "md", "png"):
            assert (tmp_path / f"{name}.{ext}").stat().st_size > 0
    mt = json.loads((tmp_path / "main_table.json").read_text())
    assert set(mt["arms"]) == {"flow", "flow+tapsampling"}
    for arm in ("flow", "flow+tapsampling"):
        a = mt["arms"][arm]
        assert set(a) >= {"avg_len", "avg_len_ci", "success_at", "episodes"} and a["episodes"] == 4
        assert a["avg_len_ci"][0] <= a["avg_len"] <= a["avg_len_ci"][1] and len(a["success_at"]) == 5
    sa = json.loads((tmp_path / "sampling_ablation.json").read_text())["arms"]
    assert set(sa) == {"none", "gaussian", "posterior", "policy"} and all(v["latency_ms"] > 0 for v in sa.values())
    mmd = json.loads((tmp_path / "mmd.json").read_text())
    assert mmd["gamma"] == [2, 4, 6, 8, 10] and len(mmd["gaussian"]) == len(mmd["posterior"]) == 5
    ood = json.loads((tmp_path / "ood_verification.json").read_text())
    assert set(ood["mean"]) == {"forward", "backward", "half_speed", "random", "corrupted"}
    assert all(abs(sum(h) - 1) < 1e-6 for h in ood["histogram"].values()) and 0 <= ood["filtered_at_threshold"] <= 1
    sc = json.loads((tmp_path / "step_count.json").read_text())
    assert {"mean_steps", "success"} <= set(sc["high"]) and {"mean_steps", "success"} <= set(sc["low"])
    ns = json.loads((tmp_path / "num_samples.json").read_text())
    assert ns["n"] == [4, 10, 12] and len(ns["avg_len"]) == len(ns["avg_len_ci"]) == 3
    ld = json.loads((tmp_path / "latent_dim.json").read_text())
    assert ld["latent"] == [8] and len(ld["val_recon"]) == len(ld["avg_len"]) == 1
    rb = json.loads((tmp_path / "retry_bound.json").read_text())
    assert rb["retries"] == [0, 1, 2] and all(a <= b for a, b in zip(rb["avg_len"], rb["avg_len"][1:]))
    soak = json.loads((tmp_path / "soak.json").read_text())
    assert soak["chains"] == 4 and soak["nonfinite_steps"] == 0
    text = report.gather(report.ReportConfig(results=tmp_path))
    assert "main_table" in text and "![soak](soak.png)" in text


def test_the_ood_chunks_are_the_progress_variants(tiny_models):
    rn_cfg = X.resolved(X.ExperimentConfig("tiny", models=tiny_models))
    env = envs.make("tabletop")
    models = X.load_models(rn_cfg.models, ("flow",), env)
    obs, tok, samples, ood = X.ood_chunks(rn_cfg, models.tap.verifier.config)
    np.testing.assert_array_equal(ood.forward, samples.positive)
    np.testing.assert_array_equal(ood.backward, samples.negative)
    again = progress.ood_variants(samples, jax.random.key(rn_cfg.seed + 1), X._action_pool(rn_cfg, models.tap.verifier.config))
    for name in progress.OODChunks._fields:
        np.testing.assert_array_equal(getattr(ood, name), getattr(again, name))
    assert obs.shape[0] == samples.positive.shape[0] == tok.shape[0]


def test_bad_input_names_what_is_missing(tmp_path, tiny_models):
    with pytest.raises(FileNotFoundError, match="train.all"):
        X.run(X.ExperimentConfig("tiny", models=tmp_path / "nothing", out=tmp_path))
    with pytest.raises(ValueError, match="unknown experiment"):
        X.run(X.ExperimentConfig("tiny", models=tiny_models, only=("main",), out=tmp_path))
    with pytest.raises(ValueError, match="policies"):
        X.run(X.ExperimentConfig("tiny", models=tiny_models, policies=("diffusion",), out=tmp_path))
    joint = envs.make("tabletop", action_mode="joint")
    with pytest.raises(ValueError, match="action space"):
        X.load_models(tiny_models, ("flow",), joint)
    with pytest.raises(FileNotFoundError, match="eval.experiments"):
        report.gather(report.ReportConfig(results=tmp_path / "empty"))
