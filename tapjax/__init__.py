"""tapjax: TapSampling (inference-time sampling with a task-progress verifier) in JAX.

The public API, flat:
  models     ActionVAE (`tapjax.vae`), Verifier (`tapjax.verifier`), base policies (`tapjax.policies`),
             `Model`, `TapModels`; checkpoints (`tapjax.checkpoint`)
  sampling   mixture_posterior_sample, gaussian_sample, sample_policy
  selection  select
  inference  sample_and_select, make_sample_and_select, Knobs (per-environment settings), default_knobs
  language   embed: instructions -> sentence embeddings (the models' instruction input)
  data       progress_samples, ood_variants
  metrics    mmd
"""

from tapjax import backbones, language, policies, vae, verifier
from tapjax.config import (
    PolicyConfig,
    QwenBackboneConfig,
    SamplerConfig,
    StateBackboneConfig,
    VAEConfig,
    VerifierConfig,
)
from tapjax.inference import (
    Knobs,
    SampleSelectOutput,
    TapModels,
    default_knobs,
    make_sample_and_select,
    sample_and_select,
)
from tapjax.metrics import mmd
from tapjax.model import Model
from tapjax.progress import OODChunks, ProgressSamples, ood_variants, progress_samples
from tapjax.sampling import PolicyFn, gaussian_sample, mixture_posterior_sample, sample_policy
from tapjax.selection import Selection, select

__version__ = "0.1.0"

# Heavier parts load on first use, so `import tapjax` stays light (no Optax, Orbax or tqdm;
# tests/test_cli.py checks it): tapjax.pretrained (the shipped models), tapjax.checkpoint (Orbax),
# tapjax.envs (the MJX suite), tapjax.rollout, tapjax.data, tapjax.training, tapjax.serve, and the
# training state (Optax).
_LAZY = ("checkpoint", "pretrained", "envs", "rollout", "data", "training", "serve", "adapters", "wire")
_TRAINING_STATE = ("TrainState", "ema_update", "init_train_state", "make_update")


def __getattr__(name):
    import importlib

    if name in _LAZY:
        return importlib.import_module(f"tapjax.{name}")
    if name in _TRAINING_STATE:
        return getattr(importlib.import_module("tapjax.training.state"), name)
    raise AttributeError(f"module 'tapjax' has no attribute {name!r}")

__all__ = [
    "Knobs",
    "Model",
    "OODChunks",
    "PolicyConfig",
    "PolicyFn",
    "ProgressSamples",
    "QwenBackboneConfig",
    "SampleSelectOutput",
    "SamplerConfig",
    "Selection",
    "StateBackboneConfig",
    "TapModels",
    "TrainState",
    "VAEConfig",
    "VerifierConfig",
    "backbones",
    "checkpoint",
    "default_knobs",
    "ema_update",
    "gaussian_sample",
    "init_train_state",
    "language",
    "make_sample_and_select",
    "make_update",
    "mixture_posterior_sample",
    "mmd",
    "ood_variants",
    "policies",
    "progress_samples",
    "sample_and_select",
    "sample_policy",
    "select",
    "vae",
    "verifier",
]
