"""Policy adapters: one interface, `adapter.sample(obs, n, key) -> (n, H, A)`, over any policy.

    JaxPolicy(fn, params)         fn(params, obs (O,), key) -> (H, A): n draws by split keys, vmapped,
                                  inside one compiled call
    PrecomputedChunks(chunks)     (N, H, A) chunks a policy in any framework already produced
    OpenPIClient(host, port)      an openpi policy server over its websocket protocol: n requests

Feed the result to `tapjax.sample_and_select(..., policy_chunks=chunks[None])`.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import numpy as np

from tapjax import wire


class JaxPolicy:
    def __init__(self, fn: Callable, params: Any = None):
        if not callable(fn):
            raise ValueError(f"fn: expected a callable (params, obs, key) -> (H, A), got {fn!r}")
        self.fn, self.params = fn, params
        self._draw = jax.jit(lambda p, obs, keys: jax.vmap(fn, in_axes=(None, None, 0))(p, obs, keys))

    def sample(self, obs, n: int, key: jax.Array) -> jax.Array:
        """(n, H, A): n draws of the policy at one observation (O,), keys split from `key`."""
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"n: expected an int >= 1, got {n!r}")
        return self._draw(self.params, obs, jax.random.split(key, n))


class PrecomputedChunks:
    def __init__(self, chunks):
        chunks = np.asarray(chunks, np.float32)
        if chunks.ndim != 3:
            raise ValueError(f"chunks: expected (N, H, A), got shape {chunks.shape}")
        if not np.all(np.isfinite(chunks)):
            raise ValueError("chunks: contains non-finite values")
        self.chunks = chunks

    def sample(self, obs=None, n: int | None = None, key=None) -> np.ndarray:
        """The first n of the given chunks (all when n is None); obs and key are ignored."""
        n = len(self.chunks) if n is None else n
        if not 1 <= n <= len(self.chunks):
            raise ValueError(f"n: {n} chunks asked for, {len(self.chunks)} were given")
        return self.chunks[:n]


class PolicyServerError(RuntimeError):
    """The policy server answered with an error (a text frame) instead of actions."""


class OpenPIClient:
    """A client of an openpi-protocol policy server: websocket, msgpack + NumPy (`tapjax.wire`);
    the first frame from the server is its metadata; each request is an observation dict and the
    reply a dict with "actions" (H, A), or a string with the server's error.

    It is for drawing TapSampling's N policy chunks from a policy served by openpi (`sample`).
    `tapjax.serve` speaks the same protocol, so `infer` works against it too, but its reply is
    TapSampling's: "action" (the selected chunk), "scores", "kept", "valid", "batch" (the size of
    the batch it was served in), "server_ms" and "parse_ms"."""

    def __init__(self, host: str = "localhost", port: int = 8000, open_timeout: float = 10.0):
        import contextlib

        from websockets.sync.client import connect

        self._stack = contextlib.ExitStack()
        self._ws = self._stack.enter_context(connect(f"ws://{host}:{port}", compression=None, max_size=None,
                                                     open_timeout=open_timeout))
        self.metadata = wire.unpackb(self._ws.recv())

    def infer(self, obs: dict) -> dict:
        self._ws.send(wire.packb(obs))
        reply = self._ws.recv()
        if isinstance(reply, str):
            raise PolicyServerError(f"policy server error: {reply}")
        return wire.unpackb(reply)

    def sample(self, obs: dict, n: int, key=None) -> np.ndarray:
        """(n, H, A): n requests to a policy server (it samples its own noise; `key` is unused)."""
        out = []
        for _ in range(n):
            reply = self.infer(obs)
            if "actions" not in reply:
                raise PolicyServerError(f"the server's reply has no 'actions' (keys {sorted(reply)}): sample() draws "
                                        "chunks from an openpi policy server; a tapjax.serve reply holds the selected "
                                        "chunk under 'action' (use infer())")
            out.append(np.asarray(reply["actions"], np.float32))
        return np.stack(out)

    def close(self) -> None:
        self._stack.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
