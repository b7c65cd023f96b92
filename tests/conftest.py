"""Tiny configs shared by the tests: small enough to compile in seconds on two CPU cores."""

import os

# MJX deadlocks on this 2-core CPU without it (see the project's MJX notes); harmless elsewhere.
os.environ.setdefault("NPROC", "8")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import pytest  # noqa: E402

import configs  # noqa: E402
import tapjax  # noqa: E402
from tapjax.rollout import host as rollout_host  # noqa: E402

# TAPJAX_COMPILE_LOG=<dir>: every XLA compile of this process (tests, not their child processes)
# goes to <dir>/<pid>.tsv as "test id, function, seconds": where a suite's compile time goes
# (a persistent-cache hit is listed too, with the few milliseconds its load took).
_current_test = ["(collection)"]
if os.environ.get("TAPJAX_COMPILE_LOG"):
    import pathlib

    from jax import monitoring

    _log = pathlib.Path(os.environ["TAPJAX_COMPILE_LOG"])
    _log.mkdir(parents=True, exist_ok=True)
    _log = _log / f"{os.getpid()}.tsv"

    def _record(event, seconds, fun_name="?", **_):
        if event == "/jax/core/compile/backend_compile_duration":
            with open(_log, "a") as f:
                f.write(f"{_current_test[0]}\t{fun_name}\t{seconds:.3f}\n")

    monitoring.register_event_duration_secs_listener(_record)


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    _current_test[0] = item.nodeid

# scripts/test.sh runs XLA's CPU backend at optimisation level 0 (compiles dominate the suite); the
# rollouts' decision pieces, which run at every decision of every episode, compile at level 1: about
# the same compile time, code about as fast as the default level's.
rollout_host.DECISION_COMPILER_OPTIONS["xla_backend_optimization_level"] = 1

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
