"""Past one host (`tapjax.distributed`): two processes on localhost train and roll out as one
process with the same devices does; the environment's launch variables are checked."""

import json
import os
import pathlib
import socket
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tapjax import checkpoint, distributed
from tapjax.data import write_lerobot

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_no_variables_no_multi_process_run():
    assert distributed.initialize_from_env({}) is False
    assert distributed.is_primary()


@pytest.mark.parametrize("env, match", [
    ({"JAX_COORDINATOR_ADDRESS": "localhost:1"}, "JAX_NUM_PROCESSES, JAX_PROCESS_ID: not set"),
    ({"JAX_COORDINATOR_ADDRESS": "localhost", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "0"}, "host:port"),
    ({"JAX_COORDINATOR_ADDRESS": "localhost:1", "JAX_NUM_PROCESSES": "two", "JAX_PROCESS_ID": "0"},
     "JAX_NUM_PROCESSES: expected an integer"),
    ({"JAX_COORDINATOR_ADDRESS": "localhost:1", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "2"},
     "JAX_PROCESS_ID: 2 is not below JAX_NUM_PROCESSES=2"),
    ({"JAX_COORDINATOR_ADDRESS": "localhost:1", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "-1"},
     "JAX_PROCESS_ID: expected an integer >= 0"),
    ({"TAPJAX_DISTRIBUTED": "yes"}, "TAPJAX_DISTRIBUTED: expected 'auto'"),
])
def test_bad_launch_variables_are_named(env, match):
    with pytest.raises(ValueError, match=match):
        distributed.initialize_from_env(env)


def test_importing_the_project_starts_no_jax_backend():
    """jax.distributed.initialize must come before any backend: importing tapjax, the configs, the
    trainers' and the experiments' modules starts none (a module-level jnp constant would)."""
    code = f"""
import configs, tapjax, tapjax.rollout, tapjax.serve, train.all, train.policy, eval.experiments.runner
import jax
jax.distributed.initialize("localhost:{_free_port()}", num_processes=1, process_id=0)
print("RESULT", jax.process_count())
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT,
                       env=_env())
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.split("RESULT", 1)[1].strip() == "1"


def test_to_host_of_one_process_arrays():
    tree = {"a": jnp.arange(3), "b": (np.ones(2), 4.0)}
    out = distributed.to_host(tree)
    assert isinstance(out["a"], np.ndarray) and out["a"].tolist() == [0, 1, 2]
    assert out["b"][0].tolist() == [1.0, 1.0] and float(out["b"][1]) == 4.0


# One process of the run: 40 verifier steps (the batch split over the global "data" mesh, two
# checkpoints) and a two-cycle chain rollout of the tiny flow policy over the global "env" mesh.
CHILD = """
    import json, sys, jax, numpy as np
    from tapjax import distributed
    distributed.initialize_from_env()
    sys.path.insert(0, "tests")
    import test_distributed as T
    print("RESULT", json.dumps(dict(T.train_and_roll_out(sys.argv[1], sys.argv[2]), processes=jax.process_count(),
                                    devices=len(jax.devices()))))
    distributed.shutdown()
"""


def train_and_roll_out(data, out) -> dict:
    """The run every process makes (and this test process, on its one device, as the reference)."""
    import dataclasses

    import configs
    from tapjax import envs, policies, rollout as R
    from tapjax.training import verifier
    from tapjax.training.loop import OptimConfig

    o = OptimConfig(steps=40, batch_size=8, lr=2e-3, steps_per_call=20, eval_every=20, checkpoint_every=20,
                    ema_decay=None)
    s = verifier.train(dataclasses.replace(configs.training("verifier", "tiny"), data=str(data), out=str(out),
                                           optim=o))
    env = envs.make("tabletop-chain", max_steps=3)
    pol = policies.init_model(configs.get("tiny").policy["flow"], 0)
    run = R.make_rollout(env, R.policy_decider(pol.config), R.RolloutConfig("chunk", execute=2, num_cycles=2))
    last = []
    rec = R.run_batched(run, pol, np.arange(4), np.arange(4), None, batch=4, last=last)
    return {"val_l1": float(s["val_l1"]), "steps_at": rec.steps_at.tolist(), "completed": rec.completed.tolist(),
            "success": rec.success.tolist(), "obs": distributed.to_host(last[0].obs["state"]).tolist()}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _env(**extra):
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_") or k.startswith("JAX_COMPILATION")
           or k == "JAX_PLATFORMS" or k.startswith("JAX_PERSISTENT")}
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f)
    env.update({"PYTHONPATH": str(ROOT), "XLA_FLAGS": flags, **extra})
    return env


def _losses(out: pathlib.Path) -> list[tuple[int, float]]:
    return [(r["step"], r["loss"]) for r in map(json.loads, (out / "metrics.jsonl").read_text().splitlines())]


@pytest.mark.slow
@pytest.mark.timeout(1200)
def test_two_processes_train_and_roll_out_as_one(tmp_path):
    """Two processes of one CPU device each (jax.distributed on localhost; the batch and the
    environments split over their two devices) against this process on its one device: the same
    losses and validation L1 (within float sums of another order), the same rollout; process 0
    alone writes the run's files, and its checkpoints are intact and load here."""
    from test_training import synthetic_episodes

    assert len(jax.devices()) == 1, "the test process must have one device (XLA_FLAGS sets no device count)"
    data = tmp_path / "demos"
    write_lerobot(data, synthetic_episodes(40), fps=50.0)
    port = _free_port()
    procs = [subprocess.Popen([sys.executable, "-c", textwrap.dedent(CHILD), str(data), str(tmp_path / "two")],
                              cwd=ROOT, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              env=_env(JAX_COORDINATOR_ADDRESS=f"localhost:{port}", JAX_NUM_PROCESSES="2",
                                       JAX_PROCESS_ID=str(i)))
             for i in range(2)]
    ref = train_and_roll_out(data, tmp_path / "one")  # meanwhile, here
    outs = []
    for p in procs:
        try:
            outs.append(p.communicate(timeout=900))
        finally:
            if p.poll() is None:
                p.kill()
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-3000:]
    for stdout, _ in outs:
        got = json.loads(stdout.split("RESULT", 1)[1])
        assert (got["processes"], got["devices"]) == (2, 2)
        np.testing.assert_allclose(got["val_l1"], ref["val_l1"], rtol=2e-4)
        assert (got["steps_at"], got["completed"], got["success"]) == \
            (ref["steps_at"], ref["completed"], ref["success"])
        np.testing.assert_allclose(got["obs"], ref["obs"], rtol=1e-5, atol=1e-6)  # the chains' last states
    # One metrics row per step (process 0 writes them), the same losses, two intact checkpoints.
    two, one = _losses(tmp_path / "two"), _losses(tmp_path / "one")
    assert [s for s, _ in two] == [s for s, _ in one] == [20, 40]
    np.testing.assert_allclose([v for _, v in two], [v for _, v in one], rtol=2e-4)
    ck = tmp_path / "two" / "checkpoints"
    assert checkpoint.steps(ck) == [40, 20] and all(checkpoint.verify_step(ck, s) is None for s in (20, 40))
    model, meta = checkpoint.load_model(ck)  # saved over two processes' devices, loaded on this one
    ref_model, _ = checkpoint.load_model(tmp_path / "one" / "checkpoints")
    assert meta["loaded_step"] == 40 and model.config == ref_model.config
    assert all(x.sharding.device_set == {jax.devices()[0]} and np.all(np.isfinite(x))
               for x in jax.tree.leaves(model.params))
