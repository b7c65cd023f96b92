# The TapSampling decision of the main job, piece by piece, on the shipped models (B = 32, N = 4, M = 20).
# Run from the repository root: JAX_PLATFORMS=cpu .venv/bin/python results/main_job_cpu_07de808/decision_probe.py
import time, jax, jax.numpy as jnp, numpy as np
from tapjax import pretrained, vae, policies
import tapjax
m = pretrained.load("tabletop")
pol = m.policies["flow"]; V = m.tap.vae; W = m.tap.verifier
B, N, M = 32, 4, 20
K = N + M
rng = np.random.default_rng(0)
obs = jnp.asarray(rng.normal(size=(B, W.config.obs_dim)).astype(np.float32))
ins = jnp.asarray(rng.normal(size=(B, W.config.instruction_dim)).astype(np.float32))
def bench(name, f, *a):
    f = jax.jit(f); r = f(*a); jax.block_until_ready(r)
    t = time.perf_counter()
    for _ in range(3): r = f(*a)
    jax.block_until_ready(r); dt = (time.perf_counter() - t) / 3
    fl = f.lower(*a).compile().cost_analysis()
    fl = fl[0] if isinstance(fl, list) else fl
    print(f"{name:28s} {dt*1000:8.1f} ms  {fl.get('flops', 0)/1e9:6.2f} GFLOP", flush=True)
chunks = jnp.tanh(jnp.asarray(rng.normal(size=(B, N, 10, 7)).astype(np.float32)))
z = jnp.asarray(rng.normal(size=(B * K, V.config.latent_dim)).astype(np.float32))
bench("policy sample N=4", lambda o, i, k: policies.sample(pol, o, i, k, N), obs, ins, jax.random.key(0))
bench("vae encode B*N", lambda c: vae.encode(V, c.reshape(B * N, 10, 7)), chunks)
bench("vae decode B*M", lambda zz: vae.decode(V, zz[: B * M]), z)
bench("vae decode B*K", lambda zz: vae.decode(V, zz), z)
sc = tapjax.SamplerConfig(num_policy=N, num_samples=M, gripper_dims=(-1,))
bench("sample_and_select (chunks)", lambda o, i, k, c: tapjax.sample_and_select(m.tap, o, i, k, sc, policy_chunks=c), obs, ins, jax.random.key(1), chunks)
