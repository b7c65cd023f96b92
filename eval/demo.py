"""The core end to end on random weights: one `sample_and_select` call for a batch of environments.

    python -m eval.demo                      # defaults: B = 64, N = 4, M = 20, the authors' model sizes
    python -m eval.demo --batch 256 --num-samples 60

Prints the shapes, compile time, per-call latency (median of repeats, after warm-up) of the shared
and per-candidate scoring modes, and how many candidates passed the threshold. Weights are random,
so the scores mean nothing yet: this shows the plumbing and the cost, not the method's benefit.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import tyro

import tapjax


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    batch: int = 64  # B environments
    num_policy: int = 4  # N
    num_samples: int = 20  # M
    repeats: int = 10
    seed: int = 0


def _policy(params, obs, tokens, key):
    """A stand-in stochastic policy: obs-dependent mean, Gaussian noise. (B, O) -> (B, H, A)."""
    mean = jnp.tanh(obs @ params)  # (B, H * A)
    noise = 0.2 * jax.random.normal(key, mean.shape)
    return jnp.clip(mean + noise, -1.0, 1.0).reshape(obs.shape[0], 10, 7)


def _time(fn, repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return compile_s, float(np.median(times)) * 1e3


def main(cfg: DemoConfig) -> None:
    vae_cfg, ver_cfg = tapjax.VAEConfig(), tapjax.VerifierConfig()
    print(f"devices: {jax.devices()}")
    print(f"VAE {vae_cfg}\nverifier {ver_cfg}")
    models = tapjax.TapModels(verifier=tapjax.verifier.init_model(ver_cfg, 1), vae=tapjax.vae.init_model(vae_cfg, 0))
    key = jax.random.key(cfg.seed)
    k_obs, k_pol, k_run = jax.random.split(key, 3)
    obs = jax.random.normal(k_obs, (cfg.batch, ver_cfg.obs_dim))
    tokens = jnp.tile(jnp.array([[5, 17, 42, 9, 0, 0]], jnp.int32), (cfg.batch, 1))
    policy_params = 0.3 * jax.random.normal(k_pol, (ver_cfg.obs_dim, 70))

    print(f"\nB = {cfg.batch}, N = {cfg.num_policy}, M = {cfg.num_samples}, K = {cfg.num_policy + cfg.num_samples}")
    for scoring in ("shared", "per_candidate"):
        sampler = tapjax.SamplerConfig(num_policy=cfg.num_policy, num_samples=cfg.num_samples, scoring=scoring,
                                       gripper_dims=(-1,))
        run = lambda: tapjax.sample_and_select(  # noqa: E731
            models, obs, tokens, k_run, sampler, policy=_policy, policy_params=policy_params, check_values=False)
        compile_s, ms = _time(run, cfg.repeats)
        out = run()
        print(f"[{scoring:>13}] compile {compile_s:6.1f} s   call {ms:8.1f} ms   "
              f"action {tuple(out.action.shape)}  candidates {tuple(out.candidates.shape)}  "
              f"kept/env {float(out.kept.sum(1).mean()):.1f}  valid {int(out.valid.sum())}/{cfg.batch}")
    print("\n(random weights: scores are meaningless until the verifier is trained; see the README)")


if __name__ == "__main__":
    main(tyro.cli(DemoConfig))
