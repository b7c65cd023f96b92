"""Policy adapters and the TapSampling server, over real websockets on localhost."""

import socket
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from websockets.sync.client import connect
from websockets.sync.server import serve

import tapjax
from tapjax import wire
from tapjax.adapters import JaxPolicy, OpenPIClient, PolicyServerError, PrecomputedChunks
from tapjax.serve import TapServer

from conftest import H, A, OBS_SIZES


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


def test_the_tapsampling_server_answers_like_sample_and_select(models):
    sampler = tapjax.SamplerConfig(num_policy=4, num_samples=6, threshold=0.0, rule="greedy", gripper_dims=(-1,))
    srv = TapServer(models, sampler, max_bytes=64 * 1024)
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(sum(OBS_SIZES),)).astype(np.float32)
    text = "open the drawer"
    emb = tapjax.language.embed([text])[0]
    chunks = np.tanh(rng.normal(size=(4, H, A))).astype(np.float32)
    port = _free_port()
    with srv.serve("127.0.0.1", port) as server:
        threading.Thread(target=server.serve_forever, daemon=True).start()
        with connect(f"ws://127.0.0.1:{port}", max_size=None) as ws:
            meta = wire.unpackb(ws.recv())
            assert meta["num_policy"] == 4 and meta["horizon"] == H
            ws.send(wire.packb({"obs": obs, "instruction": text, "chunks": chunks}))
            reply = wire.unpackb(ws.recv())
            assert reply["action"].shape == (H, A) and reply["scores"].shape == (10,) and reply["server_ms"] > 0
            # Greedy: the reply's action is the best-scoring candidate, and the N policy chunks are
            # scored exactly as a direct call scores them.
            direct = tapjax.verifier.score(models.verifier, jnp.asarray(obs[None]), jnp.asarray(emb[None]),
                                           jnp.asarray(chunks[None]))
            np.testing.assert_allclose(reply["scores"][:4], np.asarray(direct[0]), rtol=1e-5, atol=1e-6)
            ws.send(b"\xc1 junk")
            assert "malformed" in ws.recv()
            ws.send(wire.packb({"obs": obs, "embedding": emb, "chunks": chunks[:3]}))
            assert "policy_chunks" in ws.recv()  # 3 chunks for N = 4: the sample_and_select check names it
            ws.send(wire.packb({"obs": obs, "chunks": chunks}))
            assert "instruction" in ws.recv()
            ws.send(wire.packb({"obs": obs, "embedding": emb, "chunks": chunks}))  # still served after errors
            assert wire.unpackb(ws.recv())["action"].shape == (H, A)
        with connect(f"ws://127.0.0.1:{port}", max_size=None) as ws:
            ws.recv()
            ws.send(wire.packb({"obs": obs, "embedding": emb, "chunks": np.zeros((4000, H, A), np.float32)}))
            with pytest.raises(Exception, match="1009|too big"):
                ws.recv()
        server.shutdown()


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
