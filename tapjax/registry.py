"""The model registry: a model config's type -> its module's init / init_model / check.

    fns = registry.model_fns_of(config)        # tapjax.model.ModelFns, or None for a non-model config
    model = abstract_model(fns.init_model, config)

The loaders (`tapjax.pretrained`, `tapjax.checkpoint`) rebuild a saved model from its config
through this one table.
"""

from __future__ import annotations

from tapjax import policies, vae, verifier
from tapjax.config import PolicyConfig, VAEConfig, VerifierConfig
from tapjax.model import ModelFns

MODELS: dict[type, ModelFns] = {VAEConfig: vae.FNS, VerifierConfig: verifier.FNS, PolicyConfig: policies.FNS}


def model_fns_of(config) -> ModelFns | None:
    """The model functions of `config`'s type (None: not a model config)."""
    return MODELS.get(type(config))
