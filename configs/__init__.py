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


# ---- training presets: `python -m train.<x> <preset> [--overrides]` and `python -m train.all <preset>` ----

_STATE_TINY = tapjax.StateBackboneConfig(width=32, mlp_dim=64, num_heads=2, num_layers=1)
_STATE_DEFAULT = tapjax.StateBackboneConfig(width=128, mlp_dim=256, num_heads=4, num_layers=2)


def _training(kind: str, preset: str):
    import pathlib

    from train.loop import OptimConfig
    from train.policy import PolicyTrainConfig
    from train.vae import VAETrainConfig
    from train.verifier import VerifierTrainConfig

    root = pathlib.Path("runs") / preset
    data = str(root / "demos")
    tiny = preset == "tiny"
    quick = OptimConfig(steps=200, batch_size=32, lr=1e-3, schedule="cosine", warmup_steps=20, steps_per_call=50,
                        eval_every=100, checkpoint_every=100, ema_decay=0.99)
    if kind == "policy-flow" or kind == "policy-token":
        pk = kind.split("-")[1]
        if tiny:
            model = tapjax.PolicyConfig(kind=pk, backbone=_STATE_TINY, width=32, mlp_dim=64, num_heads=2, num_layers=2,
                                        num_bins=64)
            return PolicyTrainConfig(data=data, out=root / kind, model=model, optim=quick, eval_episodes_per_task=1)
        model = tapjax.PolicyConfig(kind=pk, backbone=_STATE_DEFAULT, width=128, mlp_dim=256, num_heads=4,
                                    num_layers=3)
        optim = OptimConfig(steps=8000, batch_size=256, lr=3e-4, schedule="cosine", warmup_steps=500,
                            steps_per_call=100, eval_every=2000, checkpoint_every=4000, ema_decay=0.999)
        return PolicyTrainConfig(data=data, out=root / kind, model=model, optim=optim, max_episodes_per_task=40,
                                 eval_episodes_per_task=16, eval_chains=128)
    if kind == "vae":
        if tiny:
            return VAETrainConfig(data=data, out=root / "vae", model=PRESETS["tiny"].vae, optim=quick)
        optim = OptimConfig(steps=8000, batch_size=64, lr=1e-4, schedule="linear", grad_clip=1.0, ema_decay=0.999,
                            steps_per_call=100, eval_every=2000, checkpoint_every=4000)
        return VAETrainConfig(data=data, out=root / "vae", model=tapjax.VAEConfig(), optim=optim)
    if kind == "verifier":
        if tiny:
            model = tapjax.VerifierConfig(backbone=_STATE_TINY, head_width=32, head_mlp_dim=64, head_heads=2,
                                          head_layers=1, num_queries=2)
            return VerifierTrainConfig(data=data, out=root / "verifier", model=model,
                                       optim=dataclasses.replace(quick, ema_decay=None))
        model = tapjax.VerifierConfig(backbone=_STATE_DEFAULT, head_width=128, head_mlp_dim=256, head_heads=4,
                                      head_layers=2, num_queries=4)
        optim = OptimConfig(steps=8000, batch_size=256, lr=3e-4, schedule="cosine", warmup_steps=500,
                            steps_per_call=100, eval_every=2000, checkpoint_every=4000, ema_decay=None)
        return VerifierTrainConfig(data=data, out=root / "verifier", model=model, optim=optim)
    raise ValueError(f"kind: unknown trainer {kind!r}")


TRAINING_PRESETS = ("tiny", "default")


def training_presets(kind: str) -> dict:
    """{name: (description, config)} for tyro's overridable_config_cli. kind: "policy", "vae", "verifier"."""
    desc = {"tiny": "CPU, seconds to minutes: tests and the quick start", "default": "GPU: the reported numbers"}
    if kind == "policy":
        return {f"{p}-{k}": (f"{desc[p]} ({k} policy)", _training(f"policy-{k}", p))
                for p in TRAINING_PRESETS for k in ("flow", "token")}
    return {p: (desc[p], _training(kind, p)) for p in TRAINING_PRESETS}


def training(kind: str, preset: str):
    """One training config: kind in {"policy-flow", "policy-token", "vae", "verifier"}, preset in TRAINING_PRESETS."""
    if preset not in TRAINING_PRESETS:
        raise ValueError(f"preset: unknown name {preset!r}; known: {list(TRAINING_PRESETS)}")
    return _training(kind, preset)
