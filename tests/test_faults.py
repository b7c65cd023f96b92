"""Fault injection: damaged checkpoints, kills at several points of a save, runs into used folders,
resume with other data, truncated logs, and the values that used to pass the checks. Each case
asserts that nothing is lost and that the message names what is wrong."""

import dataclasses
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import configs
import tapjax
from tapjax import checkpoint, metrics, pretrained
from tapjax.data import write_lerobot
from tapjax.training import vae
from tapjax.training.loop import OptimConfig

ROOT = pathlib.Path(__file__).resolve().parents[1]
QUICK = OptimConfig(steps=100, batch_size=16, lr=1e-3, steps_per_call=50, eval_every=50, checkpoint_every=50,
                    ema_decay=0.9, keep_checkpoints=2)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from test_training import synthetic_episodes

    path = tmp_path_factory.mktemp("faults") / "demos"
    write_lerobot(path, synthetic_episodes(12), fps=50.0)
    return path


def _cfg(dataset, out, **kw):
    kw.setdefault("optim", QUICK)
    return dataclasses.replace(configs.training("vae", "tiny"), data=str(dataset), out=out, **kw)


@pytest.fixture(scope="module")
def finished_run(dataset, tmp_path_factory):
    """A finished tiny VAE run with steps 50 and 100 (both intact), trained once per module."""
    out = tmp_path_factory.mktemp("finished") / "run"
    vae.train(_cfg(dataset, out))
    assert checkpoint.steps(out / "checkpoints") == [100, 50]
    return out


@pytest.fixture()
def run(finished_run, tmp_path):
    """A fresh copy of the finished run for each test to damage (a run's folder is relocatable:
    the resume check leaves its path out)."""
    shutil.copytree(finished_run, tmp_path / "run")
    ck = tmp_path / "run" / "checkpoints"
    assert checkpoint.steps(ck) == [100, 50] and checkpoint.verify_step(ck, 100) is None
    return ck


def _data_files(ck, step):
    files = [p for p in checkpoint.step_dir(ck,
                                            step).rglob("*") if p.is_file() and "ocdbt" in str(p) and "/d/" in str(p)]
    return sorted(files, key=lambda p: -p.stat().st_size)


def test_overwritten_bytes_keep_the_size_and_are_still_refused(run):
    f = _data_files(run, 100)[0]
    raw = bytearray(f.read_bytes())
    raw[len(raw) // 2: len(raw) // 2 + 64] = b"\xff" * 64
    f.write_bytes(bytes(raw))
    with pytest.raises(checkpoint.CheckpointError, match=r"step 100: .* does not match its SHA-256.*intact step is 50"):
        checkpoint.load_model(run, step=100)
    # Every loader (the server, export, the experiments) falls back as --resume does, and says so.
    with pytest.warns(UserWarning, match=r"step 100: .*trying an older step"):
        model, meta = checkpoint.load_model(run)
    assert meta["loaded_step"] == 50  # the previous step is untouched
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(model.params))


@pytest.mark.slow
@pytest.mark.parametrize("damage", ["truncate", "delete", "manifest", "meta", "integrity"])
def test_other_damage_is_named_and_resume_falls_back(run, dataset, damage):
    d = checkpoint.step_dir(run, 100)
    if damage == "truncate":
        f = _data_files(run, 100)[0]
        f.write_bytes(f.read_bytes()[:10])
    elif damage == "delete":
        _data_files(run, 100)[0].unlink()
    elif damage == "manifest":
        next(d.rglob("manifest.ocdbt")).unlink()
    elif damage == "meta":
        f = next((d / "meta").rglob("metadata"))
        f.write_text(f.read_text()[:5])
    else:
        (d / checkpoint.INTEGRITY).unlink()
    with pytest.raises(checkpoint.CheckpointError, match=r"step 100: .*(missing|bytes|SHA-256|INTEGRITY)"):
        checkpoint.load_model(run, step=100)
    with pytest.warns(UserWarning, match="loading step 50, the newest intact one"):
        assert checkpoint.load_model(run)[1]["loaded_step"] == 50
    # --resume skips the damaged step, says so, trains on from step 50, and leaves two intact steps.
    with pytest.warns(UserWarning, match="step 100"):
        vae.train(_cfg(dataset, run.parent, resume=True))
    assert checkpoint.latest_intact_step(run) == 100 and checkpoint.verify_step(run, 50) is None
    checkpoint.load_model(run)


def test_rotation_never_deletes_the_newest_intact_step(tmp_path):
    """keep=1: a damaged newest step does not count, so the older intact step survives a prune."""
    cfg = configs.get("tiny").vae
    m = tapjax.vae.init_model(cfg, 0)
    meta = {"model_config": checkpoint.config_to_dict(cfg), "extra": {"has_ema": False}}
    st = tapjax.init_train_state(m.params, __import__("optax").adam(1e-3), ema=False)
    ck = tmp_path / "ck"
    checkpoint.save(ck, 1, st, jax.random.key(0), meta, keep=1)
    checkpoint.save(ck, 2, st, jax.random.key(0), meta, keep=1)
    assert checkpoint.steps(ck) == [2]  # one intact step kept
    (checkpoint.step_dir(ck, 2) / checkpoint.INTEGRITY).unlink()  # step 2 now unverified
    checkpoint.save(ck, 3, st, jax.random.key(0), meta, keep=1)
    assert checkpoint.steps(ck) == [3]
    bad = st.replace(params=jax.tree.map(lambda x: x * jnp.nan, st.params))
    with pytest.raises(FloatingPointError, match="refusing to save step 4"):
        checkpoint.save(ck, 4, bad, jax.random.key(0), meta, keep=1)
    assert checkpoint.steps(ck) == [3] and checkpoint.verify_step(ck, 3) is None


@pytest.mark.slow
@pytest.mark.parametrize("when", [0.0, 0.05, 0.3])
def test_a_kill_at_any_point_of_a_save_loses_nothing(tmp_path, when):
    """A child saves step 1 (small), then a large step 2, and is SIGKILLed `when` s after step 2
    began: step 1 is always loadable, and step 2 is either intact or refused, never loaded damaged."""
    code = f"""
        import jax, jax.numpy as jnp, optax, sys
        from tapjax import checkpoint, vae, VAEConfig
        from tapjax.training.state import init_train_state
        cfg = VAEConfig(width=32, mlp_dim=32, num_heads=2, num_layers=3, latent_dim=4)
        m = vae.init_model(cfg, 0)
        st = init_train_state(m.params, optax.adam(1e-3))
        meta = {{"model_config": checkpoint.config_to_dict(cfg), "extra": {{"has_ema": True}}}}
        checkpoint.save("{tmp_path}/ck", 1, st, jax.random.key(0), meta)
        print("SAVED1", flush=True)
        big = st.replace(opt_state=(st.opt_state, jnp.ones((48, 1024, 1024))))
        checkpoint.save("{tmp_path}/ck", 2, big, jax.random.key(0), meta)
        print("SAVED2", flush=True)
    """
    child = subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], env=dict(os.environ, PYTHONPATH=str(ROOT)),
                             stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=ROOT)
    assert child.stdout.readline().strip() == "SAVED1"
    time.sleep(when)
    child.send_signal(signal.SIGKILL)
    child.wait()
    ck = tmp_path / "ck"
    model, _ = checkpoint.load_model(ck, step=1)
    assert model.config.latent_dim == 4
    for st in checkpoint.steps(ck):
        if checkpoint.verify_step(ck, st) is None:
            checkpoint.load_model(ck, step=st)
        else:
            with pytest.raises(checkpoint.CheckpointError, match=f"step {st}"):
                checkpoint.load_model(ck, step=st)
    assert checkpoint.latest_intact_step(ck, warn=False) in (1, 2)


@pytest.mark.slow
def test_a_fresh_run_into_a_used_folder_is_refused(run, dataset):
    before = (run.parent / "metrics.jsonl").read_text()
    with pytest.raises(ValueError, match=r"already holds a run .*--resume .*--overwrite"):
        vae.train(_cfg(dataset, run.parent))
    assert (run.parent / "metrics.jsonl").read_text() == before and checkpoint.steps(run) == [100, 50]
    vae.train(_cfg(dataset, run.parent, overwrite=True))  # explicit: replaced
    assert checkpoint.steps(run) == [100, 50]


def test_resume_checks_the_data_and_skips_a_truncated_metrics_line(run, dataset, tmp_path):
    from test_training import synthetic_episodes

    other = tmp_path / "other"
    write_lerobot(other, synthetic_episodes(12, seed=5), fps=50.0)
    with pytest.raises(ValueError, match=r"another config or data: data\.sha256"):
        vae.train(_cfg(other, run.parent, resume=True))
    m = run.parent / "metrics.jsonl"
    m.write_text(m.read_text() + '{"step": 10')  # a crash mid-write
    with pytest.warns(UserWarning, match="truncated last line"):
        vae.train(_cfg(dataset, run.parent, resume=True))


def test_values_that_used_to_pass_the_checks_are_refused():
    with pytest.raises(ValueError, match="gaussian_std_floor"):
        tapjax.SamplerConfig(gaussian_std_floor=float("inf"))
    with pytest.raises(ValueError, match="gripper_dims.*tuple"):
        tapjax.SamplerConfig(gripper_dims=[6])
    with pytest.raises(ValueError, match="sign_gripper.*bool"):
        tapjax.SamplerConfig(sign_gripper=1)
    with pytest.raises(ValueError, match="std_floor"):
        tapjax.gaussian_sample(jax.random.key(0), jnp.zeros((2, 10, 7)), 3, std_floor=float("inf"))
    with pytest.raises(ValueError, match="gamma"):
        metrics.mmd(jnp.zeros((4, 3)), jnp.zeros((4, 3)), float("inf"))
    with pytest.raises(ValueError, match="B >= 1"):
        t = configs.get("tiny")
        models = tapjax.TapModels(tapjax.verifier.init_model(t.verifier, 0), tapjax.vae.init_model(t.vae, 0))
        tapjax.sample_and_select(models, jnp.zeros((0, 63)), jnp.zeros((0, 384)), jax.random.key(0), t.sampler,
                                 policy_chunks=jnp.zeros((0, 4, 10, 7)))
    # A traced negative threshold keeps negative scores, but they weigh 0: a convex combination.
    cands = jnp.stack([jnp.full((10, 7), 0.5), jnp.full((10, 7), -0.5)])[None]
    sel = jax.jit(lambda c, s, t: tapjax.select(c, s, t))(cands, jnp.array([[0.3, -0.29]]), jnp.array([-1.0]))
    assert float(jnp.max(jnp.abs(sel.action))) <= 0.5 + 1e-6
    # vae.encode checks params against the config.
    small = tapjax.vae.init_model(configs.get("tiny").vae, 0)
    wrong = small.replace(config=dataclasses.replace(small.config, latent_dim=16))
    with pytest.raises(ValueError, match="params do not match"):
        tapjax.vae.encode(wrong, jnp.zeros((1, 10, 7)))


@pytest.mark.slow
def test_environment_faults_are_flagged_not_hidden():
    env = tapjax.envs.make("tabletop", max_steps=5)
    with pytest.raises(ValueError, match="task: expected an int"):
        env.reset(jax.random.key(0), 2.7)
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), 2), jnp.array([3, 99]))
    assert not bool(s.done[0]) and bool(s.done[1]) and bool(s.info["bad_task"][1])  # ends at once, failed
    one = jax.jit(env.reset, static_argnums=1)(jax.random.key(1), 3)
    broken = one.replace(data=one.data.replace(qvel=one.data.qvel.at[0].set(jnp.nan)))
    s2 = jax.jit(env.step)(broken, jnp.zeros(7))
    assert bool(s2.done) and not bool(s2.success) and bool(s2.info["nonfinite"])
    assert bool(jnp.all(jnp.isfinite(s2.obs["state"])))


@pytest.mark.slow
def test_small_lies_are_now_errors(tmp_path):
    r = subprocess.run([sys.executable, "-m", "train.export", "--out", str(tmp_path)], capture_output=True, text=True,
                       cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=300)
    assert r.returncode != 0
    r = subprocess.run([sys.executable, "-m", "tapjax.envs.render", "--out", str(tmp_path / "x.gif")],
                       capture_output=True, text=True, cwd=ROOT, timeout=300,
                       env={k: v for k, v in dict(os.environ, PYTHONPATH=str(ROOT)).items() if k != "MUJOCO_GL"})
    assert r.returncode != 0 and "MUJOCO_GL is not set" in r.stderr + r.stdout


def test_pretrained_files_refuse_damage(tmp_path):
    t = configs.get("tiny")
    m = tapjax.vae.init_model(t.vae, 0)
    f = pretrained.export(tmp_path / "vae.npz", m, {"model_config": {}})
    back, _ = pretrained.load_file(f)
    f.write_bytes(f.read_bytes()[:100])
    with pytest.raises(ValueError, match="vae.npz: not a readable tapjax model file"):
        pretrained.load_file(f)
    with pytest.raises(FileNotFoundError, match="no such tapjax model file"):
        pretrained.load_file(tmp_path / "none.npz")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match="non-finite"):
            pretrained.export(tmp_path / "bad.npz", m.replace(params=jax.tree.map(lambda x: x * jnp.nan, m.params)), {})
