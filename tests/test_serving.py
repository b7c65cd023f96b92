"""Policy adapters and the TapSampling server, over real websockets on localhost."""

import socket
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import OBS_SIZES, A, H
from websockets.sync.client import connect
from websockets.sync.server import serve

import tapjax
from tapjax import pretrained, wire
from tapjax.adapters import JaxPolicy, OpenPIClient, PolicyServerError, PrecomputedChunks
from tapjax.serve import RequestKeys, TapServer


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_wire_round_trips_arrays_and_refuses_junk():
    msg = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.int64(3), "c": "text", "d": [1, 2]}
    back = wire.unpackb(wire.packb(msg))
    np.testing.assert_array_equal(back["a"], msg["a"])
    assert back["a"].dtype == np.float32 and back["b"] == 3 and back["c"] == "text"
    with pytest.raises(ValueError, match="malformed"):
        wire.unpackb(b"\xc1\xc1 not msgpack")
    with pytest.raises(ValueError, match="unsupported dtype"):
        wire.packb({"x": np.zeros(2, complex)})


def test_jax_and_precomputed_adapters():
    fn = lambda p, obs, key: p * obs[:1] + jax.random.normal(key, (H, A))  # noqa: E731
    pol = JaxPolicy(fn, jnp.float32(2.0))
    x = np.asarray(pol.sample(jnp.ones(5), 4, jax.random.key(0)))
    assert x.shape == (4, H, A) and np.std(x, axis=0).mean() > 0.5  # split keys: different draws
    np.testing.assert_array_equal(x, np.asarray(pol.sample(jnp.ones(5), 4, jax.random.key(0))))
    chunks = np.random.default_rng(0).normal(size=(3, H, A)).astype(np.float32)
    pre = PrecomputedChunks(chunks)
    np.testing.assert_array_equal(pre.sample(None, 2), chunks[:2])
    with pytest.raises(ValueError, match="4 chunks asked for, 3 were given"):
        pre.sample(None, 4)
    with pytest.raises(ValueError, match=r"expected \(N, H, A\)"):
        PrecomputedChunks(chunks[0])


def test_openpi_client_against_a_server_speaking_the_protocol():
    """A small openpi-protocol server: metadata first, then {"actions": (H, A)} per request, and a
    string reply for a request it cannot serve."""
    calls = []

    def handler(ws):
        ws.send(wire.packb({"policy": "toy"}))
        for msg in ws:
            obs = wire.unpackb(msg)
            calls.append(obs)
            if "state" not in obs:
                ws.send("KeyError: 'state'")
                continue
            ws.send(wire.packb({"actions": np.full((H, A), float(len(calls)), np.float32) + obs["state"][0]}))

    port = _free_port()
    with serve(handler, "127.0.0.1", port) as server:
        threading.Thread(target=server.serve_forever, daemon=True).start()
        with OpenPIClient("127.0.0.1", port) as client:
            assert client.metadata == {"policy": "toy"}
            chunks = client.sample({"state": np.array([0.5], np.float32), "prompt": "open the drawer"}, 3)
            assert chunks.shape == (3, H, A) and chunks.dtype == np.float32
            np.testing.assert_array_equal(chunks[:, 0, 0], [1.5, 2.5, 3.5])  # three requests
            with pytest.raises(PolicyServerError, match="KeyError"):
                client.infer({"prompt": "no state"})
        server.shutdown()
    assert calls[0]["prompt"] == "open the drawer"


@pytest.fixture(scope="module")
def server(models):
    """One TapSampling server on localhost for the module (batch sizes 1, 2, 4; 20 ms window)."""
    sampler = tapjax.SamplerConfig(num_policy=4, num_samples=6, threshold=0.0, rule="greedy", gripper_dims=(-1,))
    srv = TapServer(models, sampler, max_bytes=64 * 1024, batch_window_ms=20.0, batch_sizes=(1, 2, 4),
                    keys=RequestKeys(obs="observation/state", instruction="prompt"))
    port = _free_port()
    ws_server = srv.serve("127.0.0.1", port)
    threading.Thread(target=ws_server.serve_forever, daemon=True).start()
    yield srv, port
    ws_server.shutdown()
    srv.stop()


def _request(rng):
    obs = rng.normal(size=(sum(OBS_SIZES),)).astype(np.float32)
    chunks = np.tanh(rng.normal(size=(4, H, A))).astype(np.float32)
    return obs, chunks


def test_the_tapsampling_server_answers_like_sample_and_select(server, models):
    srv, port = server
    obs, chunks = _request(np.random.default_rng(1))
    emb = tapjax.language.embed(["open the drawer"])[0]
    with connect(f"ws://127.0.0.1:{port}", max_size=None) as ws:
        meta = wire.unpackb(ws.recv())
        assert meta["num_policy"] == 4 and meta["horizon"] == H and meta["keys"]["obs"] == "observation/state"
        # openpi's naming through the key map: flat "observation/state", and "prompt" for the instruction.
        ws.send(wire.packb({"observation/state": obs, "prompt": "open the drawer", "chunks": chunks}))
        reply = wire.unpackb(ws.recv())
        assert reply["action"].shape == (H, A) and reply["scores"].shape == (10,) and reply["server_ms"] > 0
        assert reply["parse_ms"] >= 0
        direct = tapjax.verifier.score(models.verifier, jnp.asarray(obs[None]), jnp.asarray(emb[None]),
                                       jnp.asarray(chunks[None]))
        np.testing.assert_allclose(reply["scores"][:4], np.asarray(direct[0]), rtol=1e-5, atol=1e-6)
        # The same field nested, and as a precomputed embedding.
        ws.send(wire.packb({"observation": {"state": obs}, "embedding": emb, "chunks": chunks}))
        np.testing.assert_allclose(wire.unpackb(ws.recv())["scores"][:4], np.asarray(direct[0]), rtol=1e-5, atol=1e-6)


def test_the_warm_up_compiles_the_encoder_for_every_sentence_up_to_64_tokens(server):
    """The server warmed the sentence encoder at start (the fixture's server): new sentences of 5,
    20 and 50 words (length buckets 16, 32, 64) compile nothing more."""
    from tapjax.language import minilm

    srv, _ = server
    assert srv.metadata["free_text"]
    forward = minilm.default_encoder()._forward
    before = forward._cache_size()
    for words in (5, 20, 50):
        tapjax.language.embed([" ".join(["slowly"] * (words - 1) + ["tidy"])])
    assert forward._cache_size() == before


@pytest.mark.parametrize("make, match", [
    (lambda o, c: b"\xc1 junk", "malformed"),
    (lambda o, c: [1, 2, 3], "expected a map"),
    (lambda o, c: {"prompt": "x", "chunks": c}, "missing 'observation/state'"),
    (lambda o, c: {"observation/state": o, "prompt": "open the drawer", "chunks": c[:3]},
     r"chunks: expected shape \(4,"),
    (lambda o, c: {"observation/state": {"x": o}, "prompt": "open the drawer", "chunks": c}, "got a map"),
    (lambda o, c: {"observation/state": "text", "prompt": "open the drawer", "chunks": c}, "got str"),
    (lambda o, c: {"observation/state": np.zeros((0,), np.float32), "prompt": "a", "chunks": c}, "empty array"),
    (lambda o, c: {"observation/state": o.astype(bool), "prompt": "a", "chunks": c}, "expected numbers"),
    (lambda o, c: {"observation/state": o * np.nan, "prompt": "open the drawer", "chunks": c}, "non-finite"),
    (lambda o, c: {"observation/state": o, "chunks": c}, "needs 'prompt'"),
    (lambda o, c: {"observation/state": o, "prompt": 5, "chunks": c}, "expected a string"),
    (lambda o, c: {"observation/state": o, "embedding": np.zeros((0,), np.float32), "chunks": c}, "empty array"),
    (lambda o, c: {"observation/state": o, "prompt": "open the drawer", "chunks": np.zeros((400, H, A), np.float32)},
     "exceed the server's max_bytes"),
    (lambda o, c: "a text frame", "binary msgpack"),
])
def test_every_malformed_request_gets_a_text_error_and_the_connection_stays(server, make, match):
    srv, port = server
    obs, chunks = _request(np.random.default_rng(2))
    with connect(f"ws://127.0.0.1:{port}", max_size=None) as ws:
        ws.recv()
        bad = make(obs, chunks)
        ws.send(bad if isinstance(bad, (bytes, str)) else wire.packb(bad))
        err = ws.recv()
        assert isinstance(err, str) and __import__("re").search(match, err), err
        ws.send(wire.packb({"observation/state": obs, "prompt": "open the drawer", "chunks": chunks}))
        assert wire.unpackb(ws.recv())["action"].shape == (H, A)  # still served after the error


def test_a_frame_over_the_hard_limit_is_closed_with_1009(server):
    srv, port = server
    with connect(f"ws://127.0.0.1:{port}", max_size=None) as ws:
        ws.recv()
        ws.send(b"\x00" * (5 * srv.max_bytes))
        with pytest.raises(Exception, match="1009|too big"):
            ws.recv()


def test_concurrent_requests_are_batched_and_a_vanished_client_disturbs_no_one(server):
    srv, port = server
    obs, chunks = _request(np.random.default_rng(3))
    msg = wire.packb({"observation/state": obs, "prompt": "open the drawer", "chunks": chunks})
    # A client that sends and disconnects at once.
    with connect(f"ws://127.0.0.1:{port}", max_size=None) as ws:
        ws.recv()
        ws.send(msg)
    replies = []

    def client():
        with connect(f"ws://127.0.0.1:{port}", max_size=None) as ws:
            ws.recv()
            ws.send(msg)
            replies.append(wire.unpackb(ws.recv()))

    threads = [threading.Thread(target=client) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert len(replies) == 4 and max(r["batch"] for r in replies) >= 2  # gathered within the 20 ms window
    np.testing.assert_allclose(replies[0]["scores"][:4], replies[1]["scores"][:4], rtol=1e-5, atol=1e-6)  # same chunks


@pytest.mark.slow
def test_the_server_stops_on_sigterm(tmp_path):
    import os
    import signal as sig
    import subprocess
    import sys

    port = _free_port()
    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    code = f"""
import configs, tapjax
from tapjax import serve
t = configs.get("tiny")
models = tapjax.TapModels(tapjax.verifier.init_model(t.verifier, 0), tapjax.vae.init_model(t.vae, 0))
srv = serve.TapServer(models, t.sampler, batch_sizes=(1,))
import signal, threading
with srv.serve("127.0.0.1", {port}) as s:
    signal.signal(signal.SIGTERM, lambda *a: threading.Thread(target=s.shutdown).start())
    print("READY", flush=True)
    s.serve_forever()
print("STOPPED", flush=True)
"""
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=root,
                         env=dict(os.environ, PYTHONPATH=str(root)))
    for line in p.stdout:  # (MuJoCo's MJX import prints two lines of its own first)
        if line.strip() == "READY":
            break
    with connect(f"ws://127.0.0.1:{port}", max_size=None) as ws:
        assert wire.unpackb(ws.recv())["server"] == "tapjax"
    p.send_signal(sig.SIGTERM)
    assert p.wait(timeout=60) == 0 and "STOPPED" in p.stdout.read()


def test_swapped_model_flags_fail_at_start(tmp_path, models):
    from tapjax import serve

    pretrained.export(tmp_path / "vae.npz", models.vae, {})
    pretrained.export(tmp_path / "verifier.npz", models.verifier, {})
    with pytest.raises(ValueError, match="swapped"):
        serve.load(tmp_path / "verifier.npz", tmp_path / "vae.npz")
    assert isinstance(serve.load(tmp_path / "vae.npz", tmp_path / "verifier.npz"), tapjax.TapModels)


def test_the_worked_example_wraps_a_framework_policy():
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "examples" / "wrap_any_policy.py"
    spec = importlib.util.spec_from_file_location("wrap_any_policy", path)
    mod = importlib.util.module_from_spec(spec)
    import sys

    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    out = mod.main(mod.Args(num_policy=3, num_samples=5))
    assert out.candidates.shape == (1, 8, 10, 7) and out.action.shape == (1, 10, 7)


@pytest.mark.slow
def test_a_batch_split_over_two_devices_answers_as_one_device_does():
    """With two CPU devices a batch of 4 runs as 2 + 2 on both (each holding the models) and a
    single request on one; the replies equal those of a one-device server with the same seed."""
    import os
    import subprocess
    import sys

    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    code = """
import jax
jax.config.update("jax_num_cpu_devices", 2)
import numpy as np
import configs, tapjax
from tapjax import serve
t = configs.get("tiny")
models = tapjax.TapModels(tapjax.verifier.init_model(t.verifier, 0), tapjax.vae.init_model(t.vae, 0))
c = models.verifier.config
rng = np.random.default_rng(0)
obs = rng.normal(size=(4, c.obs_dim)).astype(np.float32)
emb = rng.normal(size=(4, c.instruction_dim)).astype(np.float32)
chunks = np.tanh(rng.normal(size=(4, t.sampler.num_policy, c.horizon, c.action_dim))).astype(np.float32)
one = serve.TapServer(models, t.sampler, batch_sizes=(1, 4), warmup=False, devices=jax.devices()[:1])
two = serve.TapServer(models, t.sampler, batch_sizes=(1, 4), warmup=False)
assert two.metadata["devices"] == 2 and [two.placement(b)[0] for b in (1, 2, 3, 4)] == [1, 2, 1, 2]
a, b = one._run(obs, emb, chunks), two._run(obs, emb, chunks)
assert len(jax.tree.leaves(two._placed[2][0])[0].devices()) == 2  # a copy of the models on each
for x, y in zip(a, b):  # float32 sums in another order (2 rows per device, not 4): a few ulps apart
    np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5)
np.testing.assert_array_equal(a.kept, b.kept)
s1, s2 = one._run(obs[:1], emb[:1], chunks[:1]), two._run(obs[:1], emb[:1], chunks[:1])
np.testing.assert_allclose(s1.scores, s2.scores, rtol=1e-4, atol=1e-5)
try:
    serve.TapServer(models, t.sampler, warmup=False, devices=[])
except ValueError as e:
    assert "devices" in str(e)
else:
    raise AssertionError("an empty device list was accepted")
print("SAME")
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=root, timeout=600,
                       env=dict(os.environ, PYTHONPATH=str(root), JAX_PLATFORMS="cpu"))
    assert r.returncode == 0 and "SAME" in r.stdout, r.stderr[-3000:]


def test_the_load_tests_compute_bound_counts_the_served_work(tmp_path, models):
    """eval.serve_load's bound: GFLOP per request of the served computation (the same per request
    at every batch size: batching adds no work and removes none) and a positive matmul rate."""
    from eval import serve_load

    pretrained.export(tmp_path / "vae.npz", models.vae, {})
    pretrained.export(tmp_path / "verifier.npz", models.verifier, {})
    cfg = serve_load.LoadConfig(models=None, vae=tmp_path / "vae.npz", verifier=tmp_path / "verifier.npz")
    cb = serve_load.compute_bound(cfg, sizes=(1, 4))
    g = cb["gflop_per_request"]
    assert set(g) == {"1", "4"} and g["1"] > 0 and g["4"] == pytest.approx(g["1"], rel=0.05)
    assert cb["matmul_gflop_per_s"] > 0
    assert cb["max_requests_per_s"] == pytest.approx(cb["matmul_gflop_per_s"] / max(g.values()))
    run = {"clients": 16, "requests": 10, "requests_per_s": 5.0, "p50_ms": 1.0, "p99_ms": 2.0, "errors": 0}
    mode = {"batch_window_ms": 1.0, "runs": [run], "rss_mib_after_warmup": 1.0, "rss_mib_after_load": 1.0,
            "startup_s": 1.0, "sigterm_exit_code": 0, "metadata": {"num_policy": 4, "horizon": 10, "action_dim": 7}}
    md = serve_load.markdown({"config": {"models": "x", "requests": 10}, "cpu": 2, "modes": {"batched": mode},
                              "batched_over_unbatched": {},
                              "compute_bound": {**cb, "max_over_unbatched": {"16": cb["max_requests_per_s"] / 5.0}}})
    assert "Compute bound: a request is" in md and "the unbatched server at 16 clients" in md
