# Compile and run time under XLA_FLAGS: the tiny sample_and_select, ten batched steps of the chain env,
# the shipped models' sample_and_select at B = 32. From the repository root:
#   XLA_FLAGS=--xla_backend_optimization_level=1 JAX_PLATFORMS=cpu .venv/bin/python results/cpu_b5f5c55/flag_probe.py
import os, sys, time
sys.path[:0] = ["tests", "."]
os.environ.setdefault("NPROC", "8")
import jax, jax.numpy as jnp, numpy as np
import conftest as C
import tapjax
from tapjax import envs, pretrained, timing
from tapjax.envs import wrappers
what = sys.argv[1:] or ["pipe", "env", "big"]
res = []
def timed(name, f, *a):  # XLA compile alone (lower + compile), then tapjax.timing's median of 5 calls
    t = time.perf_counter(); comp = jax.jit(f).lower(*a).compile(); tc = time.perf_counter() - t
    run = timing.time_fn(comp, *a, repeats=5)["median_ms"]
    res.append(f"{name}: compile {tc:.1f} s run {run:.1f} ms")
if "pipe" in what:
    models = tapjax.TapModels(verifier=tapjax.verifier.init_model(C.TINY_VERIFIER, 1), vae=tapjax.vae.init_model(C.TINY_VAE, 0))
    obs = jax.random.normal(jax.random.key(10), (3, sum(C.OBS_SIZES))); instr = jax.random.normal(jax.random.key(12), (3, C.E))
    chunks = jnp.tanh(jax.random.normal(jax.random.key(11), (3, 4, C.H, C.A)))
    CFG = tapjax.SamplerConfig(num_policy=4, num_samples=6, gripper_dims=(-1,))
    timed("tiny pipeline", lambda m, o, i, k, c: tapjax.sample_and_select(m, o, i, k, CFG, policy_chunks=c), models, obs, instr, jax.random.key(0), chunks)
if "env" in what:
    env = envs.make("tabletop-chain", max_steps=4)
    keys = jax.random.split(jax.random.key(0), 8)
    s = jax.jit(jax.vmap(env.reset))(keys, jnp.arange(8))
    step = wrappers.batch_step(env)
    a = jnp.zeros((8, 7))
    def ten(s, a):
        return jax.lax.fori_loop(0, 10, lambda i, s: step(s, a), s)
    timed("env 10 steps B=8", ten, s, a)
if "big" in what:
    m = pretrained.load("tabletop"); W = m.tap.verifier
    B, N, M = 32, 4, 20
    rng = np.random.default_rng(0)
    obs = jnp.asarray(rng.normal(size=(B, W.config.obs_dim)).astype(np.float32))
    ins = jnp.asarray(rng.normal(size=(B, W.config.instruction_dim)).astype(np.float32))
    chunks = jnp.tanh(jnp.asarray(rng.normal(size=(B, N, 10, 7)).astype(np.float32)))
    sc = tapjax.SamplerConfig(num_policy=N, num_samples=M, gripper_dims=(-1,))
    timed("shipped s&s B=32", lambda o, i, k, c: tapjax.sample_and_select(m.tap, o, i, k, sc, policy_chunks=c), obs, ins, jax.random.key(1), chunks)
print(f"XLA_FLAGS={os.environ.get('XLA_FLAGS','')!r}: " + "; ".join(res), flush=True)
