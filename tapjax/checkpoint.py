"""Orbax checkpoints of a training run, and frozen configs to and from JSON.

A checkpoint directory holds one sub-directory per saved step (Orbax's CheckpointManager, which
writes each step to a temporary directory and renames it when complete, so a crash mid-save leaves
the previous step loadable). Each step holds:
  state  the TrainState (params, optimizer state, EMA, step) and the RNG key data
  meta   JSON: {"model_config": {...}, "train_config": {...}, "extra": {...}}

    save(directory, step, state, key, meta)
    state, key, meta = restore(directory, like_state)        # the latest step
    model, meta = load_model(directory)                       # EMA weights if present, for inference

Inference-only single-file models (what ships) are `tapjax.pretrained`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from tapjax import config as config_lib

CONFIG_TYPES = {c.__name__: c for c in (config_lib.VAEConfig, config_lib.StateBackboneConfig,
                                        config_lib.QwenBackboneConfig, config_lib.VerifierConfig,
                                        config_lib.PolicyConfig, config_lib.SamplerConfig)}


def config_to_dict(cfg) -> dict:
    """A frozen dataclass config -> a JSON-able dict with its type name under "__type__"."""
    def enc(v):
        if dataclasses.is_dataclass(v):
            return config_to_dict(v)
        if isinstance(v, (tuple, list)):
            return [enc(x) for x in v]
        if isinstance(v, os.PathLike):
            return str(v)
        return v
    return {"__type__": type(cfg).__name__, **{f.name: enc(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}}


def config_from_dict(d: dict, types: dict[str, type] | None = None):
    """The inverse of `config_to_dict` for the model configs (or the given `types`)."""
    types = CONFIG_TYPES if types is None else types
    name = d.get("__type__")
    if name not in types:
        raise ValueError(f"config: unknown config type {name!r}; known: {sorted(types)}")

    def dec(v):
        if isinstance(v, dict) and "__type__" in v:
            return config_from_dict(v, types)
        if isinstance(v, list):
            return tuple(dec(x) for x in v)
        return v
    return types[name](**{k: dec(v) for k, v in d.items() if k != "__type__"})


def config_diff(saved: dict, current: dict, prefix: str = "") -> list[str]:
    """Field paths where two config dicts differ, e.g. ['model_config.latent_dim: 24 != 16']."""
    out = []
    for k in sorted(set(saved) | set(current)):
        a, b = saved.get(k, "<missing>"), current.get(k, "<missing>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_diff(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: saved {a!r} != now {b!r}")
    return out


def _manager(directory: str | os.PathLike, keep: int = 2, create: bool = True) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=create)
    return ocp.CheckpointManager(pathlib.Path(directory).absolute(), options=options)


def jsonable(meta: dict) -> dict:
    return json.loads(json.dumps(meta, default=lambda o: o.item() if isinstance(o, np.generic) else str(o)))


def save(directory, step: int, state, key: jax.Array, meta: dict, keep: int = 2) -> None:
    """Writes step `step` (blocking until it is on disk) and keeps the `keep` newest steps."""
    with _manager(directory, keep) as mngr:
        tree = {"train_state": state, "key": jax.random.key_data(key)}
        mngr.save(int(step), args=ocp.args.Composite(state=ocp.args.StandardSave(tree),
                                                     meta=ocp.args.JsonSave(jsonable(meta))))
        mngr.wait_until_finished()


def latest_step(directory) -> int | None:
    if not pathlib.Path(directory).is_dir():
        return None
    with _manager(directory, create=False) as mngr:
        return mngr.latest_step()


def read_meta(directory, step: int | None = None) -> dict:
    step = _step(directory, step)
    with _manager(directory, create=False) as mngr:
        return dict(mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"])


def _step(directory, step):
    if step is None:
        step = latest_step(directory)
    if step is None:
        raise FileNotFoundError(f"checkpoint: no complete checkpoint under {directory}")
    return step


def restore(directory, like_state, step: int | None = None):
    """(train_state, key, meta) of `step` (default: the latest), shaped like `like_state`."""
    step = _step(directory, step)
    abstract = {"train_state": jax.tree.map(ocp.utils.to_shape_dtype_struct, like_state),
                "key": jax.ShapeDtypeStruct((2,), np.uint32)}
    with _manager(directory, create=False) as mngr:
        out = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract),
                                                         meta=ocp.args.JsonRestore()))
    tree = out["state"]
    return tree["train_state"], jax.random.wrap_key_data(tree["key"]), dict(out["meta"])


def load_model(directory, step: int | None = None, use_ema: bool = True) -> tuple[Any, dict]:
    """The trained model of a checkpoint as a `tapjax.Model` (EMA weights when saved), and its meta.

    The model type follows the saved config: VAEConfig -> Action-VAE, VerifierConfig -> verifier,
    PolicyConfig -> policy.
    """
    from tapjax import policies, vae, verifier  # the model modules import this one's config only

    meta = read_meta(directory, step)
    cfg = config_from_dict(meta["model_config"])
    init = {config_lib.VAEConfig: vae.init_model, config_lib.VerifierConfig: verifier.init_model,
            config_lib.PolicyConfig: policies.init_model}.get(type(cfg))
    if init is None:
        raise ValueError(f"checkpoint: {directory} holds a {type(cfg).__name__}, not a model config")
    model = jax.eval_shape(lambda: init(cfg, 0))
    has_ema = meta.get("extra", {}).get("has_ema", False)
    # Restore the raw tree (no optimizer template needed): only params or the EMA are kept.
    with _manager(directory, create=False) as mngr:
        raw = mngr.restore(_step(directory, step), args=ocp.args.Composite(state=ocp.args.StandardRestore()))
    ts = raw["state"]["train_state"]
    tree = ts["ema"] if (use_ema and has_ema and ts.get("ema") is not None) else ts["params"]
    params = model.params
    try:
        nnx.replace_by_pure_dict(params, _unwrap_values(tree))
    except (KeyError, ValueError, TypeError) as e:
        raise ValueError(f"checkpoint: saved params in {directory} do not match the saved config: {e}") from e
    check = {config_lib.VAEConfig: vae.check, config_lib.VerifierConfig: verifier.check,
             config_lib.PolicyConfig: policies.check}[type(cfg)]
    model = model.replace(params=jax.tree.map(jax.numpy.asarray, params))
    check(f"checkpoint {directory}", model)
    return model, meta


def _unwrap_values(tree):
    """Orbax keeps an nnx.Variable's `value` as a dict level; a pure dict has the array itself."""
    if isinstance(tree, dict):
        if set(tree) == {"value"} and not isinstance(tree["value"], dict):
            return tree["value"]
        return {k: _unwrap_values(v) for k, v in tree.items()}
    return tree
