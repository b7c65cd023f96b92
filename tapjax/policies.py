"""Two stochastic base policies, the things TapSampling wraps: flow matching and autoregressive tokens.

Both read (observation, instruction) once with a state-token backbone and decode an action chunk
(H, A) with cross-attending blocks (`tapjax.nn.HeadBlock`), so N samples for one observation share
one backbone pass:

  "flow"   x_0 ~ N(0, I) (H, A); x_{t + 1/S} = x_t + v(x_t, t) / S for S = flow_steps Euler steps;
           trained by flow matching: x_t = (1 - t) x_0 + t x_1, v* = x_1 - x_0, t ~ U(0, 1).
  "token"  the chunk as discrete tokens (`tokenize`: a bin per action value, or the chunk's DCT
           coefficients, pi0-FAST's transform), sampled one at a time with temperature and a
           key/value cache; trained by next-token cross-entropy.

    model = policies.init_model(PolicyConfig(kind="flow"), key)
    chunks = policies.sample(model, obs, instruction, key, num_draws=4)      # (B, 4, H, A)
    fn = policies.policy_fn(model.config)   # a tapjax PolicyFn: fn(model, obs, instruction, key) -> (B, H, A)
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from tapjax import _checks
from tapjax.backbones import StateTokenBackbone, check_instruction
from tapjax.config import PolicyConfig
from tapjax.model import Model, abstract_model, fill, model_fns
from tapjax.nn import MLP, HeadBlock


class _Encoder(nnx.Module):
    """Backbone tokens projected to the decoder width: obs (B, O), instruction (B, E) -> (B, T, d), (B, T)."""

    def __init__(self, c: PolicyConfig, rngs: nnx.Rngs):
        self.backbone = StateTokenBackbone(c.backbone, rngs)
        self.proj = nnx.Linear(c.backbone.width, c.width, rngs=rngs)
        self.norm = nnx.LayerNorm(c.width, rngs=rngs)

    def __call__(self, obs, instruction):
        feats, mask = self.backbone(obs, instruction)
        return self.norm(self.proj(feats.astype(jnp.float32))), mask


def _time_embedding(t: jax.Array, dim: int) -> jax.Array:
    """Sinusoidal embedding of t in [0, 1]: (...,) -> (..., dim)."""
    freqs = jnp.exp(-jnp.log(1000.0) * jnp.arange(dim // 2) / (dim // 2))
    ang = 1000.0 * t[..., None] * freqs
    return jnp.concatenate([jnp.sin(ang), jnp.cos(ang)], axis=-1)


class FlowPolicy(nnx.Module):
    def __init__(self, config: PolicyConfig, rngs: nnx.Rngs):
        c = self.config = config
        d = c.width
        self.encoder = _Encoder(c, rngs)
        self.action_in = nnx.Linear(c.action_dim, d, rngs=rngs)
        self.pos = nnx.Param(nnx.initializers.normal(0.02)(rngs.params(), (c.horizon, d)))
        self.time_in = nnx.Linear(d, d, rngs=rngs)
        self.time_mlp = MLP(d, d, rngs=rngs)
        self.blocks = nnx.List([HeadBlock(d, c.mlp_dim, c.num_heads, rngs) for _ in range(c.num_layers)])
        self.out_norm = nnx.LayerNorm(d, rngs=rngs)
        self.out = nnx.Linear(d, c.action_dim, kernel_init=nnx.initializers.zeros_init(), rngs=rngs)

    def velocity(self, mem, mask, x, t):
        """mem (B, T, d), mask (B, T), x (B, K, H, A), t (B, K) -> v (B, K, H, A)."""
        temb = self.time_in(_time_embedding(t, self.config.width))
        temb = temb + self.time_mlp(temb)  # (B, K, d)
        h = self.action_in(x) + self.pos[...] + temb[:, :, None, :]
        h = jnp.concatenate([temb[:, :, None, :], h], axis=-2)  # a time token, then the H action tokens
        for blk in self.blocks:
            h = blk(h, mem, mask)
        return self.out(self.out_norm(h[:, :, 1:]))

    def sample(self, obs, instruction, key, num_draws: int):
        c = self.config
        mem, mask = self.encoder(obs, instruction)
        b = obs.shape[0]
        x = jax.random.normal(key, (b, num_draws, c.horizon, c.action_dim))
        dt = 1.0 / c.flow_steps

        def euler(i, x):
            t = jnp.full((b, num_draws), i * dt)
            return x + dt * self.velocity(mem, mask, x, t)

        if c.flow_unroll:
            for i in range(c.flow_steps):
                x = euler(jnp.int32(i), x)  # an int32, as the loop's counter is: t = i * dt the same
        else:
            x = jax.lax.fori_loop(0, c.flow_steps, euler, x)
        return jnp.clip(x, c.action_low, c.action_high)

    def loss(self, obs, instruction, actions, key):
        k_noise, k_t = jax.random.split(key)
        mem, mask = self.encoder(obs, instruction)
        x1 = actions[:, None]  # (B, 1, H, A)
        x0 = jax.random.normal(k_noise, x1.shape)
        t = jax.random.uniform(k_t, x1.shape[:2])
        xt = (1 - t)[..., None, None] * x0 + t[..., None, None] * x1
        err = self.velocity(mem, mask, xt, t) - (x1 - x0)
        return jnp.mean(jnp.square(err))


def to_bins(actions: jax.Array, c: PolicyConfig) -> jax.Array:
    """Actions (..., H, A) -> bin ids (..., H, A) int32 in [0, num_bins)."""
    u = (actions - c.action_low) / (c.action_high - c.action_low)
    return jnp.clip(jnp.floor(u * c.num_bins), 0, c.num_bins - 1).astype(jnp.int32)


def from_bins(bins: jax.Array, c: PolicyConfig) -> jax.Array:
    """Bin ids -> the bin centres."""
    return c.action_low + (bins.astype(jnp.float32) + 0.5) * (c.action_high - c.action_low) / c.num_bins


def tokenize(actions: jax.Array, c: PolicyConfig) -> jax.Array:
    """Chunks (..., H, A) -> tokens (..., c.num_tokens) int32 in [0, num_bins), as `c.tokenizer` says:
    "bins" step-major bin ids; "dct" the first dct_keep DCT-II coefficients (orthonormal, along
    time) of every action dimension, frequency-major, rounded at 1 / dct_scale and offset by
    num_bins // 2 (the config guarantees that no chunk in the action range is clipped)."""
    if c.tokenizer == "bins":
        return to_bins(actions, c).reshape(actions.shape[:-2] + (c.num_tokens,))
    x = jnp.clip(actions, c.action_low, c.action_high)
    coef = jax.scipy.fft.dct(x, type=2, axis=-2, norm="ortho")[..., : c.num_tokens // c.action_dim, :]
    tok = jnp.round(coef * c.dct_scale).astype(jnp.int32) + c.num_bins // 2
    return jnp.clip(tok, 0, c.num_bins - 1).reshape(actions.shape[:-2] + (c.num_tokens,))


def detokenize(tokens: jax.Array, c: PolicyConfig) -> jax.Array:
    """Tokens (..., c.num_tokens) -> chunks (..., H, A) in [action_low, action_high] (`tokenize`'s inverse
    up to its rounding: half a bin per value, or 1 / (2 dct_scale) per coefficient)."""
    lead = tokens.shape[:-1]
    if c.tokenizer == "bins":
        return from_bins(tokens.reshape(lead + (c.horizon, c.action_dim)), c)
    keep = c.num_tokens // c.action_dim
    coef = (tokens.reshape(lead + (keep, c.action_dim)) - c.num_bins // 2).astype(jnp.float32) / c.dct_scale
    coef = jnp.pad(coef, [(0, 0)] * len(lead) + [(0, c.horizon - keep), (0, 0)])  # the dropped frequencies: zero
    return jnp.clip(jax.scipy.fft.idct(coef, type=2, axis=-2, norm="ortho"), c.action_low, c.action_high)


class TokenPolicy(nnx.Module):
    def __init__(self, config: PolicyConfig, rngs: nnx.Rngs):
        c = self.config = config
        d = c.width
        self.encoder = _Encoder(c, rngs)
        self.embed = nnx.Embed(c.num_bins + 1, d, rngs=rngs)  # id num_bins = begin-of-chunk
        self.pos = nnx.Param(nnx.initializers.normal(0.02)(rngs.params(), (c.num_tokens, d)))
        self.blocks = nnx.List([HeadBlock(d, c.mlp_dim, c.num_heads, rngs) for _ in range(c.num_layers)])
        self.out_norm = nnx.LayerNorm(d, rngs=rngs)
        self.out = nnx.Linear(d, c.num_bins, rngs=rngs)

    def logits(self, mem, mask, inputs):
        """inputs (B, K, S) ids, begin-of-chunk first -> next-token logits (B, K, S, num_bins)."""
        h = self.embed(inputs) + self.pos[...][: inputs.shape[-1]]
        for blk in self.blocks:
            h = blk(h, mem, mask, causal=True)
        return self.out(self.out_norm(h))

    def sample(self, obs, instruction, key, num_draws: int):
        """The chunk's tokens one at a time with a key/value cache per block (one token's work per
        step, not a full pass); the memory's keys and values are computed once."""
        c = self.config
        mem, mask = self.encoder(obs, instruction)
        b, s = obs.shape[0], c.num_tokens
        kv_mem = [blk.memory_kv(mem) for blk in self.blocks]
        nh = c.num_heads
        empty = jnp.zeros((b, num_draws, s, nh, c.width // nh), mem.dtype)
        caches = [(empty, empty) for _ in self.blocks]
        pos = self.pos[...]

        def step(i, carry):
            prev, caches, out = carry  # prev: (B, K) the token before position i (begin-of-chunk at 0)
            h = (self.embed(prev) + jax.lax.dynamic_index_in_dim(pos, i, keepdims=False))[:, :, None, :]
            new = []
            for blk, kv, cache in zip(self.blocks, kv_mem, caches):
                h, cache = blk.decode_step(h, kv, mask, cache, i)
                new.append(cache)
            logit = self.out(self.out_norm(h))[:, :, 0]  # (B, K, num_bins)
            if c.temperature == 0:
                tok = jnp.argmax(logit, axis=-1)
            else:
                tok = jax.random.categorical(jax.random.fold_in(key, i), logit / c.temperature)
            return tok.astype(jnp.int32), new, out.at[:, :, i].set(tok.astype(jnp.int32))

        start = jnp.full((b, num_draws), c.num_bins, jnp.int32)
        out = jnp.zeros((b, num_draws, s), jnp.int32)
        _, _, out = jax.lax.fori_loop(0, s, step, (start, caches, out))
        return detokenize(out, c)

    def sample_full_passes(self, obs, instruction, key, num_draws: int):
        """The same draw without a cache: a full causal pass per token (num_tokens passes; kept as
        the reference the cached sampler is tested and benchmarked against)."""
        c = self.config
        mem, mask = self.encoder(obs, instruction)
        b, s = obs.shape[0], c.num_tokens
        seq = jnp.full((b, num_draws, s + 1), c.num_bins, jnp.int32)

        def step(i, seq):
            logit = self.logits(mem, mask, seq[:, :, :s])[:, :, i]  # (B, K, num_bins)
            if c.temperature == 0:
                tok = jnp.argmax(logit, axis=-1)
            else:
                tok = jax.random.categorical(jax.random.fold_in(key, i), logit / c.temperature)
            return seq.at[:, :, i + 1].set(tok)

        out = jax.lax.fori_loop(0, s, step, seq)[:, :, 1:]
        return detokenize(out, c)

    def loss(self, obs, instruction, actions, key):
        del key
        c = self.config
        mem, mask = self.encoder(obs, instruction)
        target = tokenize(actions, c)[:, None]  # (B, 1, S)
        inputs = jnp.concatenate([jnp.full(target.shape[:2] + (1,), c.num_bins), target[..., :-1]], axis=-1)
        logp = jax.nn.log_softmax(self.logits(mem, mask, inputs), axis=-1)
        return -jnp.mean(jnp.take_along_axis(logp, target[..., None], axis=-1))


def _build(config: PolicyConfig, rngs: nnx.Rngs) -> nnx.Module:
    return (FlowPolicy if config.kind == "flow" else TokenPolicy)(config, rngs)


# init(config, rngs) -> FlowPolicy | TokenPolicy, init_model(config, key) -> Model, check(name, model).
FNS = model_fns(_build, PolicyConfig)
init, init_model, check = FNS


# The config fields `with_setup` may change: how the same weights compute, not which weights there are.
SETUP_FIELDS = ("flow_unroll",)


def with_setup(model: Model, **changes) -> Model:
    """The policy with set-up fields of its config changed (`SETUP_FIELDS`: `flow_unroll`) and the
    same weights. (A `Model`'s module reads its config from the graph definition, so replacing
    `model.config` alone changes nothing it computes.)"""
    check("model", model)
    bad = sorted(set(changes) - set(SETUP_FIELDS))
    if bad:
        raise ValueError(f"with_setup: policy config fields {bad} cannot change with the same weights "
                         f"(changeable: {list(SETUP_FIELDS)})")
    out = abstract_model(init_model, dataclasses.replace(model.config, **changes))
    return out.replace(params=fill(out.params, model.params))


@functools.partial(jax.jit, static_argnames="num_draws")
def _sample(model: Model, obs, instruction, key, num_draws):
    return model.module().sample(obs, instruction, key, num_draws)


def sample(model: Model, obs: jax.Array, instruction: jax.Array, key: jax.Array, num_draws: int = 1) -> jax.Array:
    """`num_draws` chunks per observation, one backbone pass.

    Args:
      model: a policy `Model`.
      obs: (B, O) observations; instruction: (B, E) instruction embeddings (`tapjax.language.embed`).
      key: PRNG key.
    Returns:
      (B, num_draws, H, A) chunks in [action_low, action_high].
    """
    check(name="model", model=model)
    c = model.config
    _checks.check_array("obs", obs, shape=(None, c.obs_dim), finite=True)
    check_instruction(c.backbone, instruction, obs.shape[0])
    _checks.check_int("num_draws", num_draws, minimum=1)
    _checks.check_key("key", key)
    return _sample(model, obs, instruction, key, num_draws)


def policy_fn(config: PolicyConfig) -> Callable:
    """The `tapjax.PolicyFn` of a policy: fn(model, obs (B, O), instruction (B, E), key) -> (B, H, A).

    `sample_policy` vmaps it over keys; the backbone does not depend on the key, so under that vmap
    it still runs once per observation. The function is cached per config (a stable static argument).
    """
    return _policy_fn(config)


@functools.lru_cache(maxsize=None)
def _policy_fn(config: PolicyConfig) -> Callable:
    def fn(model: Model, obs, instruction, key):
        return model.module().sample(obs, instruction, key, 1)[:, 0]

    fn.__name__ = f"{config.kind}_policy"
    return fn


class PolicyBatch(NamedTuple):
    """obs (B, O), instruction (B, E), actions (B, H, A): the chunk that starts at the observation."""

    obs: jax.Array
    instruction: jax.Array
    actions: jax.Array


def make_loss(graphdef: nnx.GraphDef) -> Callable:
    """`loss(params, batch: PolicyBatch, key) -> (loss, loss)`: flow matching MSE or token cross-entropy."""

    def loss(params, batch: PolicyBatch, key):
        value = nnx.merge(graphdef, params).loss(batch.obs, batch.instruction, batch.actions, key)
        return value, value

    return loss
