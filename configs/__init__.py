"""Named presets of the core models and sampler.

    from configs import get
    preset = get("tiny")      # CPU: tests and the README's quick start
    preset = get("default")   # the authors' sizes (VAE 7 x 256, latent 24; N = 4, M = 20, threshold 0.08)
"""

from __future__ import annotations

import dataclasses

import tapjax


@dataclasses.dataclass(frozen=True)
class CorePreset:
    vae: tapjax.VAEConfig
    verifier: tapjax.VerifierConfig
    sampler: tapjax.SamplerConfig


_TINY_BACKBONE = tapjax.StateBackboneConfig(
    obs_token_sizes=(4, 3, 3), vocab_size=20, max_instruction_len=6, width=32, mlp_dim=64, num_heads=2, num_layers=2
)

PRESETS: dict[str, CorePreset] = {
    "tiny": CorePreset(
        vae=tapjax.VAEConfig(width=32, mlp_dim=32, num_heads=2, num_layers=3, latent_dim=8, dropout=0.0),
        verifier=tapjax.VerifierConfig(backbone=_TINY_BACKBONE, head_width=32, head_mlp_dim=64, head_heads=2,
                                       head_layers=2, num_queries=2),
        sampler=tapjax.SamplerConfig(num_policy=4, num_samples=6, gripper_dims=(-1,)),
    ),
    "default": CorePreset(
        vae=tapjax.VAEConfig(),
        verifier=tapjax.VerifierConfig(),
        sampler=tapjax.SamplerConfig(gripper_dims=(-1,)),
    ),
}


def get(name: str) -> CorePreset:
    if name not in PRESETS:
        raise ValueError(f"preset: unknown name {name!r}; known: {sorted(PRESETS)}")
    return PRESETS[name]
