"""The held-out demonstrations (the verifier trainer's own split) that the OOD and MMD experiments read."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from eval.experiments.config import ExperimentConfig
from tapjax import progress
from tapjax.data.chunks import episode_arrays, split_episodes
from tapjax.training import data as train_data


def _flat(x):
    """(S, P, ...) -> (S * P, ...)."""
    return x.reshape((-1,) + x.shape[2:])


def held_arrays(cfg: ExperimentConfig, vc):
    eps = train_data.load_episodes(cfg.data, vc.horizon)
    _, val = split_episodes(eps, 0.1, 0)  # the verifier's own split (its trainer's defaults): held out
    return val, jax.tree.map(jnp.asarray, episode_arrays(val, vc.backbone.encoder))


def action_pool(cfg: ExperimentConfig, vc) -> jax.Array:
    """Every held-out action, episode after episode: random chunks are windows of it."""
    val, arr = held_arrays(cfg, vc)
    return jnp.concatenate([arr["actions"][i, :int(arr["length"][i])] for i in range(len(val))])


def ood_chunks(cfg: ExperimentConfig, vc, per: int = 16):
    """(obs (S, O), instruction (S, E), ProgressSamples, OODChunks) on the held-out demonstrations:
    `per` progress samples per episode and their `progress.ood_variants`."""
    val, arr = held_arrays(cfg, vc)

    def one(actions, length, key):
        return progress.progress_samples(actions, key, num_pairs=per, horizon=vc.horizon, length=length)

    s = jax.vmap(one)(arr["actions"], arr["length"], jax.random.split(jax.random.key(cfg.seed), len(val)))
    obs = _flat(jnp.take_along_axis(arr["obs"], s.start[..., None], axis=1))
    s = progress.ProgressSamples(*(_flat(x) for x in s))
    ood = progress.ood_variants(s, jax.random.key(cfg.seed + 1), action_pool(cfg, vc))
    return obs, jnp.repeat(arr["instruction"], per, axis=0), s, ood
