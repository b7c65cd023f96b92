"""Tiny configs shared by the tests: small enough to compile in seconds on two CPU cores."""

import os

# MJX deadlocks on this 2-core CPU without it (see the project's MJX notes); harmless elsewhere.
os.environ.setdefault("NPROC", "8")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import pytest  # noqa: E402

import configs  # noqa: E402
import tapjax  # noqa: E402

H, A = 10, 7
_TINY = configs.get("tiny")
TINY_VAE = _TINY.vae
TINY_VERIFIER = _TINY.verifier
OBS_SIZES = TINY_VERIFIER.backbone.obs_token_sizes
E = TINY_VERIFIER.backbone.instruction_dim  # the sentence embedding's size
TINY_QWEN = tapjax.QwenBackboneConfig(
    obs_dim=sum(OBS_SIZES), num_obs_tokens=8, vocab_size=20, max_instruction_len=6, width=32, mlp_dim=64,
    num_heads=4, num_kv_heads=2, num_layers=2,
)


@pytest.fixture(scope="session")
def models():
    return tapjax.TapModels(
        verifier=tapjax.verifier.init_model(TINY_VERIFIER, 1), vae=tapjax.vae.init_model(TINY_VAE, 0)
    )


@pytest.fixture(scope="session")
def batch():
    """B = 3 environments: obs (3, 10), instruction embeddings (3, E) of three suite instructions,
    policy chunks (3, 4, 10, 7)."""
    obs = jax.random.normal(jax.random.key(10), (3, sum(OBS_SIZES)))
    instr = jnp.asarray(tapjax.language.embed(["lift the red block", "open the drawer", "turn off the light"]))
    chunks = jnp.tanh(jax.random.normal(jax.random.key(11), (3, 4, H, A)))
    return obs, instr, chunks
