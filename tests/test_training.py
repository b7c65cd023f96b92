"""The trainers: loss goes down, the verifier ranks forward above reversed, resume is exact, 1 and 8
devices agree, checkpoints survive a kill mid-save, and bad input is refused before training.

Unit tests use a synthetic LeRobot dataset (a point reaching a goal: the action is a function of
the state), written in milliseconds; the end-to-end test collects real demonstrations.
"""

import dataclasses
import json
import os
import pathlib
import signal
import subprocess
import sys
import textwrap
import time

import jax
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import configs
from tapjax import checkpoint
from tapjax.data import Episode, write_lerobot
from tapjax.data.chunks import check_episodes, chunk_arrays
from tapjax.training import policy, vae, verifier
from tapjax.training.loop import OptimConfig

ROOT = pathlib.Path(__file__).resolve().parents[1]


def synthetic_episodes(n=40, seed=0):
    """A point p heads for a goal g: a_t = clip((g - p_t) / 0.05, -1, 1) (3 dims; rotation dims 0),
    gripper closes halfway. The goal lies 0.5 m away, beyond the 0.3 m an episode covers, so every
    step moves. State (63,): p, g, then zeros. 20 to 30 steps."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        t_len = int(rng.integers(20, 31))
        p = rng.uniform(-0.2, 0.2, 3)
        u = rng.normal(size=3)
        g = p + 0.5 * u / np.linalg.norm(u)
        states, actions = [], []
        for t in range(t_len):
            a = np.zeros(7, np.float32)
            a[:3] = np.clip((g - p) / 0.05, -1, 1)
            a[6] = 1.0 if t < t_len // 2 else -1.0
            s = np.zeros(63, np.float32)
            s[:3], s[3:6] = p, g
            states.append(s)
            actions.append(a)
            p = p + 0.01 * a[:3]
        out.append(Episode(np.stack(actions), np.stack(states), "lift the red block", True, i % 3))
    return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("synthetic") / "demos"
    write_lerobot(path, synthetic_episodes(), fps=50.0)
    return path


QUICK = OptimConfig(steps=200, batch_size=32, lr=2e-3, schedule="cosine", warmup_steps=10, steps_per_call=50,
                    eval_every=100, checkpoint_every=100, ema_decay=None)
VERIFIER_QUICK = dataclasses.replace(QUICK, steps=400, eval_every=200, checkpoint_every=200)


def _cfg(kind, dataset, out, **kw):
    c = configs.training(kind, "tiny")
    return dataclasses.replace(c, data=dataset, out=out, **kw)


def _losses(out):
    return [json.loads(ln)["loss"] for ln in (out / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["policy-flow", "policy-token", "vae", "verifier"])
def test_each_trainer_lowers_its_loss(kind, dataset, tmp_path):
    """From the first 50 steps to the last 50, the mean training loss drops by a third or more;
    the run writes its metrics, a loss plot and a loadable checkpoint. The verifier (400 steps)
    also ranks held-out forward chunks above their reversals and signs their mean scores."""
    trainer = {"policy-flow": policy.train, "policy-token": policy.train, "vae": vae.train, "verifier": verifier.train}
    extra = {"eval_episodes_per_task": 0} if kind.startswith("policy") else {}
    optim = QUICK if kind != "verifier" else VERIFIER_QUICK
    summary = trainer[kind](_cfg(kind, dataset, tmp_path, optim=optim, **extra))
    losses = _losses(tmp_path)
    assert len(losses) == optim.steps // optim.steps_per_call and losses[-1] < 0.67 * losses[0], losses
    assert (tmp_path / "loss.png").stat().st_size > 1000
    model, meta = checkpoint.load_model(tmp_path / "checkpoints")
    assert meta["model_config"]["__type__"] == type(model.config).__name__
    assert summary["steps_per_s"] > 0
    if kind == "verifier":
        assert summary["val_forward_above_reversed"] > 0.9
        assert summary["val_forward_mean"] > 0 > summary["val_reversed_mean"]


@pytest.mark.slow
def test_resume_equals_uninterrupted_training(dataset, tmp_path):
    """200 steps in one run vs 100 steps, stop, --resume to 200: the same parameters and EMA."""
    optim = dataclasses.replace(QUICK, ema_decay=0.9)
    vae.train(_cfg("vae", dataset, tmp_path / "a", optim=optim))
    vae.train(_cfg("vae", dataset, tmp_path / "b", optim=optim, stop_at=100))
    assert checkpoint.latest_step(tmp_path / "b" / "checkpoints") == 100
    vae.train(_cfg("vae", dataset, tmp_path / "b", optim=optim, resume=True))
    a, _ = checkpoint.load_model(tmp_path / "a" / "checkpoints")
    b, _ = checkpoint.load_model(tmp_path / "b" / "checkpoints")
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=1e-6)
    assert [r["step"] for r in map(json.loads, (tmp_path / "b" / "metrics.jsonl").read_text().splitlines())] == \
        [50, 100, 150, 200]


@pytest.mark.slow
def test_resume_refuses_a_checkpoint_of_another_config(dataset, tmp_path):
    vae.train(_cfg("vae", dataset, tmp_path, optim=QUICK, stop_at=100))
    with pytest.raises(ValueError, match=r"another config.*lr"):
        vae.train(_cfg("vae", dataset, tmp_path, optim=dataclasses.replace(QUICK, lr=1e-4), resume=True))
    other = dataclasses.replace(configs.training("vae", "tiny").model, latent_dim=4)
    with pytest.raises(ValueError, match="latent_dim"):
        vae.train(_cfg("vae", dataset, tmp_path, optim=QUICK, model=other, resume=True))


def _run_child(code, env_extra=None):
    env = dict(os.environ, PYTHONPATH=str(ROOT), **(env_extra or {}))
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env, capture_output=True, text=True,
                          timeout=600, cwd=ROOT)


@pytest.mark.slow
def test_one_and_eight_devices_give_the_same_losses(dataset, tmp_path):
    """100 verifier steps on this process's one device and, in a child, on eight host devices (the
    batch split over them): the same losses and validation L1 (longer runs drift apart as float
    sums of another order do)."""
    o = OptimConfig(steps=100, batch_size=32, lr=2e-3, steps_per_call=50, eval_every=50, checkpoint_every=50,
                    ema_decay=None)
    one = verifier.train(_cfg("verifier", dataset, tmp_path / "1", optim=o))
    assert len(jax.devices()) == 1, "the test process must have one device (XLA_FLAGS sets no device count)"
    code = f"""
        import dataclasses, json, jax, configs
        from tapjax.training import verifier
        from tapjax.training.loop import OptimConfig
        c = dataclasses.replace(configs.training("verifier", "tiny"), data="{dataset}", out="{tmp_path}/8",
                                optim=OptimConfig(**{dataclasses.asdict(o)!r}))
        s = verifier.train(c)
        print("RESULT", json.dumps([len(jax.devices()), s["val_l1"]]))
    """
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=8".strip()
    r = _run_child(code, {"XLA_FLAGS": flags})
    assert r.returncode == 0, r.stderr[-3000:]
    ndev, val = json.loads(r.stdout.split("RESULT", 1)[1])
    assert ndev == 8
    np.testing.assert_allclose(_losses(tmp_path / "8"), _losses(tmp_path / "1"), rtol=2e-4)
    np.testing.assert_allclose(val, one["val_l1"], rtol=2e-4)


@pytest.mark.slow
def test_a_kill_during_save_leaves_the_previous_checkpoint_loadable(tmp_path):
    """A child saves step 1, then starts saving a large step 2 and is SIGKILLed while Orbax writes it."""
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
        big = st.replace(ema=jax.tree.map(lambda x: x, st.ema), opt_state=(st.opt_state, jnp.ones((64, 1024, 1024))))
        checkpoint.save("{tmp_path}/ck", 2, big, jax.random.key(0), meta)
        print("SAVED2", flush=True)
    """
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    child = subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.DEVNULL, text=True, cwd=ROOT)
    assert child.stdout.readline().strip() == "SAVED1"
    ck = tmp_path / "ck"
    deadline = time.time() + 120
    while time.time() < deadline and not any("tmp" in p.name for p in ck.iterdir()):
        time.sleep(0.005)
    assert any("tmp" in p.name for p in ck.iterdir()), "the second save never started"
    child.send_signal(signal.SIGKILL)
    child.wait()
    assert checkpoint.latest_step(ck) == 1
    model, meta = checkpoint.load_model(ck)
    assert model.config.latent_dim == 4


def test_bad_input_is_refused_before_training(dataset, tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        vae.train(_cfg("vae", tmp_path / "nowhere", tmp_path / "o"))
    with pytest.raises(ValueError, match="no episodes"):
        check_episodes([], 10)
    short = [e._replace(actions=e.actions[:5], states=e.states[:5]) for e in synthetic_episodes(3)]
    write_lerobot(tmp_path / "short", short, fps=50.0)
    with pytest.raises(ValueError, match="shorter than one chunk"):
        vae.train(_cfg("vae", tmp_path / "short", tmp_path / "o"))
    # A dataset from elsewhere with a NaN (our writer refuses one): edit the parquet file directly.
    eps = synthetic_episodes(3)
    write_lerobot(tmp_path / "nan", eps, fps=50.0)
    (f,) = (tmp_path / "nan" / "data").glob("chunk-*/file-*.parquet")
    table = pq.read_table(f)
    acts = np.stack(table["action"].to_numpy(zero_copy_only=False)).astype(np.float32)
    acts[len(eps[0].actions) + 4, 2] = np.nan  # episode 1, step 4
    col = pa.FixedSizeListArray.from_arrays(pa.array(acts.ravel()), acts.shape[1])
    pq.write_table(table.set_column(table.column_names.index("action"), "action", col), f)
    with pytest.raises(ValueError, match="episode 1 has a non-finite value in actions at step 4"):
        verifier.train(_cfg("verifier", tmp_path / "nan", tmp_path / "o"))
    with pytest.raises(ValueError, match="OptimConfig.lr"):
        OptimConfig(lr=-1.0)
    with pytest.raises(ValueError, match="multiple of steps_per_call"):
        OptimConfig(steps=120, steps_per_call=50)
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.raises(ValueError, match="cannot write"):
        vae.train(_cfg("vae", dataset, blocker / "out", optim=QUICK))
    with pytest.raises(ValueError, match="action_dim"):
        vae.train(_cfg("vae", dataset, tmp_path / "o",
                       model=dataclasses.replace(configs.get("tiny").vae, action_dim=6)))


def test_chunks_pad_with_hold_still():
    (e,) = synthetic_episodes(1)
    c = chunk_arrays([e], horizon=10)
    n = len(e.actions)
    assert c["actions"].shape == (n, 10, 7) and c["obs"].shape == (n, 63)
    np.testing.assert_array_equal(c["actions"][0], e.actions[:10])
    last = c["actions"][n - 1]
    np.testing.assert_array_equal(last[0], e.actions[-1])
    assert np.all(last[1:, :6] == 0) and np.all(last[1:, 6] == e.actions[-1, 6])
    assert c["valid"][n - 1].sum() == 1
    assert c["open_loop"].all()  # no perturbed steps recorded: every chunk is a target


def test_chunks_spanning_a_perturbed_step_are_not_open_loop_targets():
    """20 steps, H = 4, DART noise executed at step 10: the chunks at t = 8, 9, 10 run through it
    (their actions after step 10 correct the push), t = 7 ends on it (a[7..10]: executed 7, 8, 9
    clean) and t = 11 starts after it (a state off the path, then clean): both targets."""
    from tapjax.data.chunks import open_loop_chunks

    (e,) = synthetic_episodes(1)
    e = e._replace(actions=e.actions[:20], states=e.states[:20], perturbed=np.arange(20) == 10)
    c = chunk_arrays([e], horizon=4)
    assert np.flatnonzero(~c["open_loop"]).tolist() == [8, 9, 10]
    kept = open_loop_chunks([e], 4)
    assert len(kept["obs"]) == 17
    np.testing.assert_array_equal(kept["obs"][8], e.states[11])
    with pytest.raises(ValueError, match="perturbed step"):
        open_loop_chunks([e._replace(perturbed=np.ones(20, bool))], 4)
    with pytest.raises(ValueError, match="perturbed mask of shape"):
        check_episodes([e._replace(perturbed=np.ones(19, bool))], 4)


@pytest.mark.slow
def test_train_all_processes_on_one_root_keep_each_others_stages(tmp_path):
    """Two train.all processes training stages of one root side by side (scripts/gpu.sh does): each
    saves its own stage into what the file holds then, so the later save keeps the earlier one's
    row, its own re-trained stage replaces the file's, and a stale copy of another's stage (read
    when the process began) never overwrites it. (Sequential saves; the next test races the lock.)"""
    from train import all as train_all

    def row(loss):
        return {"train_loss": loss, "wall_s": 10.0, "steps_per_s": 100.0}

    root = tmp_path / "run"
    start = {"preset": "tiny", "device": "cpu", "platform": "cpu", "jax": "0", "stages": {"vae": row(9.0)}}
    train_all.save(root, json.loads(json.dumps(start)), {"vae"})  # an earlier run's file (root made)
    a, b = json.loads(json.dumps(start)), json.loads(json.dumps(start))  # both began from that file
    a["stages"]["vae"] = row(1.0)  # process a re-trained the VAE: its own stage replaces the file's
    train_all.save(root, a, {"vae"})
    assert json.loads((root / "training.json").read_text())["stages"] == {"vae": row(1.0)}
    b["stages"]["verifier"] = row(2.0)  # process b trained the verifier; its "vae" is the stale 9.0
    md = train_all.save(root, b, {"verifier"}, extra=root / "report" / "training.md")
    on_disk = json.loads((root / "training.json").read_text())["stages"]
    assert on_disk == {"vae": row(1.0), "verifier": row(2.0)} and b["stages"] == on_disk
    assert "| vae | 1000 | 1 |" in md and "| verifier | 1000 | 2 |" in md
    assert (root / "report" / "training.md").read_text() == md == (root / "training.md").read_text()
    assert json.loads((root / "report" / "training.json").read_text())["stages"] == on_disk
    assert sorted(p.name for p in root.iterdir()) == [".training.lock", "report", "training.json", "training.md"]


@pytest.mark.slow
def test_train_all_saves_racing_from_four_processes_lose_no_stage(tmp_path):
    """The lock raced: four processes, started together once all have imported, each save their
    own stage 200 times from the row set they began with (as side-by-side trainers do). Each
    read-merge-write holds the lock, so right after its save every process finds its own latest
    row in a whole file, and the file ends with every process's last row. (With the flock made a
    no-op, every one of 4 runs of this test failed.)"""
    root, go = tmp_path / "run", tmp_path / "go"
    child = textwrap.dedent(f"""
        import json, os, pathlib, sys, time
        from train import all as train_all
        name, root, go = sys.argv[1], pathlib.Path({str(root)!r}), pathlib.Path({str(go)!r})
        (go.parent / ("ready-" + name)).touch()
        while not go.exists():
            time.sleep(0.002)
        for n in range(200):
            r = {{"preset": "tiny", "device": "cpu", "platform": "cpu", "jax": "0",
                 "stages": {{name: {{"train_loss": float(n), "wall_s": 1.0, "steps_per_s": 1.0}}}}}}
            train_all.save(root, r, {{name}})
            got = json.loads((root / "training.json").read_text())["stages"].get(name, {{}}).get("train_loss")
            if got is None or got < n:  # another process's stale merge wrote over this one's save
                sys.exit(f"{{name}}: saved row {{n}}, the file holds {{got}}")
    """)
    names = ["policy-flow", "policy-token", "vae", "verifier"]
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(pathlib.Path(__file__).parents[1])}
    procs = [subprocess.Popen([sys.executable, "-c", child, n], env=env, stderr=subprocess.PIPE, text=True)
             for n in names]
    deadline = time.time() + 240
    while not all((tmp_path / f"ready-{n}").exists() for n in names):
        assert time.time() < deadline and all(pr.poll() is None for pr in procs), "a child did not start"
        time.sleep(0.05)
    go.touch()
    for pr in procs:
        err = pr.communicate(timeout=300)[1]
        assert pr.returncode == 0, err
    stages = json.loads((root / "training.json").read_text())["stages"]
    assert {k: v["train_loss"] for k, v in stages.items()} == {n: 199.0 for n in names}


@pytest.mark.parametrize("env, args, message", [
    ({"PARALLEL": "2"}, ["vae"], "PARALLEL must be 0 or 1, got '2'"),
    ({}, ["collect", "polcy-flow"], "unknown stage polcy-flow"),
    ({}, ["vae", "verifier", "vae"], "a stage named twice in [vae verifier vae]"),
])
def test_gpu_sh_refuses_bad_input_before_it_installs_or_runs_anything(tmp_path, env, args, message):
    repo = pathlib.Path(__file__).parents[1]
    e = {**{k: v for k, v in os.environ.items() if k != "PARALLEL"}, **env,
         "ROOT": str(tmp_path / "root"), "OUT": str(tmp_path / "out"),
         "PATH": f"{tmp_path / 'nobin'}:{os.environ['PATH']}"}
    (tmp_path / "nobin").mkdir()
    for tool in ("python3", "nvidia-smi"):  # either one started would mean work began
        (tmp_path / "nobin" / tool).write_text("#!/bin/sh\necho STARTED >&2; exit 99\n")
        (tmp_path / "nobin" / tool).chmod(0o755)
    r = subprocess.run(["bash", str(repo / "scripts" / "gpu.sh"), *args], env=e, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and message in r.stdout and "STARTED" not in r.stdout + r.stderr
    assert message in (tmp_path / "out" / "log.txt").read_text()
    assert not any((tmp_path / "root").iterdir())


@pytest.mark.slow
@pytest.mark.timeout(1200)  # a collection, four trainers and one closed-loop rollout compiled on a CPU
def test_the_tiny_chain_trains_and_runs_the_main_job(tmp_path):
    """python -m train.all tiny: collect demonstrations in the suite, train both policies, the VAE
    and the verifier; every stage leaves a loadable checkpoint and the report names them all; the
    main job (`eval.demo`, what `--from-scratch` runs after training) runs on the export."""
    from tapjax import pretrained
    from train import all as train_all

    with pytest.raises(ValueError, match="export_dtype"):  # refused before anything is collected
        train_all.run(train_all.AllConfig(preset="tiny", root=tmp_path / "bad", export_dtype="int8"))
    assert not (tmp_path / "bad").exists()
    # The experiments on these models are tested in test_eval.py; the export here.
    r = train_all.run(train_all.AllConfig(preset="tiny", root=tmp_path, episodes_per_task=1, closed_loop=False,
                                          export=tmp_path / "export"))
    assert r["stages"]["collect"]["episodes"] >= 18
    for stage in ("policy-flow", "policy-token", "vae", "verifier"):
        model, _ = checkpoint.load_model(tmp_path / stage / "checkpoints")
        assert np.isfinite(r["stages"][stage]["train_loss"])
        exported, meta = pretrained.load_file(tmp_path / "export" / f"{stage}.npz")
        assert exported.config == model.config
        for a, b in zip(jax.tree.leaves(model.params), jax.tree.leaves(exported.params)):
            np.testing.assert_array_equal(a, b)  # the EMA weights, when the run kept them
    md = (tmp_path / "training.md").read_text()
    assert all(s in md for s in ("policy-flow", "policy-token", "vae", "verifier"))
    from eval import demo

    out = tmp_path / "demo"
    j = demo.run(demo.DemoConfig(models=str(tmp_path / "export"), chains=2, max_steps=4, out=out, video=False,
                                 num_samples=4))
    assert j["chains"] == 2 and j["base"]["episodes"] == j["tapsampling"]["episodes"] == 2
    assert j["gain"]["gain"] == pytest.approx(j["tapsampling"]["avg_len"] - j["base"]["avg_len"])
    assert "Gain (paired: same chains, same reset keys)" in (out / "demo.md").read_text()
    assert (out / "demo.png").stat().st_size > 0 and (out / "demo.json").exists()
