"""Serving TapSampling: load the Action-VAE and verifier checkpoints once, then answer requests of
(observation, instruction, N policy chunks) with the selected chunk, over openpi's websocket
protocol (msgpack + NumPy, `tapjax.wire`; the first frame is the server's metadata; an error is a
text frame).

    python -m tapjax.serve --vae runs/vae/checkpoints --verifier runs/verifier/checkpoints --port 8000

Request: {"obs": (O,) float, "chunks": (N, H, A) float, and "instruction": str (embedded with the
verifier's encoder, `tapjax.language.embed`) or "embedding": (E,) float}.
Reply: {"action": (H, A), "scores": (K,), "kept": (K,), "valid": bool, "server_ms": float}.
Each request is one compiled `sample_and_select` call (compiled once per request shape). Messages
are bounded (`max_bytes`); a malformed, oversized or ill-shaped request gets a text error, and the
connection stays open for the next one.
"""

from __future__ import annotations

import dataclasses
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from tapjax import checkpoint, wire
from tapjax.config import SamplerConfig
from tapjax.inference import TapModels, sample_and_select

MAX_BYTES = 4 * 2**20


class TapServer:
    def __init__(self, models: TapModels, sampler: SamplerConfig, *, max_bytes: int = MAX_BYTES, seed: int = 0):
        self.models, self.sampler, self.max_bytes = models, sampler, max_bytes
        self._key = jax.random.key(seed)
        self._count = 0
        c = models.verifier.config
        self.metadata = {"server": "tapjax", "obs_dim": c.obs_dim, "horizon": c.horizon, "action_dim": c.action_dim,
                         "num_policy": sampler.num_policy, "num_samples": sampler.num_samples,
                         "encoder": c.backbone.encoder, "instruction_dim": c.instruction_dim, "max_bytes": max_bytes}

    def _instruction(self, req: dict) -> np.ndarray:
        if "embedding" in req:
            return np.asarray(req["embedding"], np.float32)
        if "instruction" in req:
            from tapjax import language

            return language.embed([str(req["instruction"])], self.models.verifier.config.backbone.encoder)[0]
        raise ValueError("request: needs 'instruction' (str) or 'embedding' (E,)")

    def handle(self, req) -> dict:
        """One request dict -> the reply dict; ValueError names what is wrong with the request."""
        if not isinstance(req, dict):
            raise ValueError(f"request: expected a map with 'obs', 'chunks' and 'instruction' or 'embedding', got "
                             f"{type(req).__name__}")
        req = {k.decode() if isinstance(k, bytes) else k: v for k, v in req.items()}
        for k in ("obs", "chunks"):
            if k not in req:
                raise ValueError(f"request: missing {k!r}")
        obs = np.asarray(req["obs"], np.float32)[None]
        chunks = np.asarray(req["chunks"], np.float32)[None]
        instruction = self._instruction(req)[None]
        if not np.all(np.isfinite(chunks)):
            raise ValueError("chunks: contains non-finite values")
        t0 = time.perf_counter()
        self._count += 1
        out = sample_and_select(self.models, jnp.asarray(obs), jnp.asarray(instruction),
                                jax.random.fold_in(self._key, self._count), self.sampler,
                                policy_chunks=jnp.asarray(chunks))
        action = np.asarray(out.action[0])
        return {"action": action, "scores": np.asarray(out.scores[0]), "kept": np.asarray(out.kept[0]),
                "valid": bool(out.valid[0]), "server_ms": 1e3 * (time.perf_counter() - t0)}

    def _connection(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        ws.send(wire.packb(self.metadata))
        while True:
            try:
                msg = ws.recv()
            except ConnectionClosed:
                return
            try:
                if isinstance(msg, str):
                    raise ValueError("request: expected a binary msgpack frame, got text")
                ws.send(wire.packb(self.handle(wire.unpackb(msg))))
            except ValueError as e:
                ws.send(str(e))

    def serve(self, host: str = "0.0.0.0", port: int = 8000):
        """A websockets server (call .serve_forever(), or .shutdown() from another thread)."""
        from websockets.sync.server import serve

        return serve(self._connection, host, port, max_size=self.max_bytes, compression=None)


def load(vae_dir, verifier_dir, sampler: SamplerConfig = SamplerConfig(gripper_dims=(-1,))) -> TapModels:
    vae, _ = checkpoint.load_model(vae_dir)
    verifier, _ = checkpoint.load_model(verifier_dir)
    return TapModels(verifier=verifier, vae=vae)


@dataclasses.dataclass(frozen=True)
class ServeConfig:
    vae: pathlib.Path = pathlib.Path("runs/default/vae/checkpoints")
    verifier: pathlib.Path = pathlib.Path("runs/default/verifier/checkpoints")
    host: str = "0.0.0.0"
    port: int = 8000
    sampler: SamplerConfig = SamplerConfig(gripper_dims=(-1,))
    max_bytes: int = MAX_BYTES


def main(cfg: ServeConfig) -> None:
    server = TapServer(load(cfg.vae, cfg.verifier, cfg.sampler), cfg.sampler, max_bytes=cfg.max_bytes)
    print(f"tapjax.serve on ws://{cfg.host}:{cfg.port} ({server.metadata})", flush=True)
    with server.serve(cfg.host, cfg.port) as s:
        s.serve_forever()


if __name__ == "__main__":
    import tyro

    main(tyro.cli(ServeConfig))
