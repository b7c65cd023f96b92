"""What one decision and one env step of the main job cost on this CPU (B = 32, the shipped models).

    JAX_PLATFORMS=cpu .venv/bin/python results/cpu_66cf780/main_job_probe.py
    JAX_NUM_CPU_DEVICES=2 JAX_PLATFORMS=cpu .venv/bin/python results/cpu_66cf780/main_job_probe.py  # + sharded
"""
import os, time
os.environ.setdefault("NPROC", "8")
import jax, jax.numpy as jnp, numpy as np
from tapjax import envs, pretrained, rollout as R
from tapjax.config import SamplerConfig
from tapjax.envs import wrappers
m = pretrained.load("tabletop")
pol = m.policies["flow"]
env = envs.TabletopChain(envs.TabletopConfig(instructions="eval"))
b = 32
keys = jax.random.split(jax.random.key(0), b)
reset, act = R._env_pieces(env, R.rollout_config(env, "hi3", chain=True))
s = reset(keys, jnp.arange(b), None)
obs, ins = s.obs["state"], s.obs["instruction"]
def tm(f, *a, n=5):
    out = f(*a); jax.block_until_ready(out)
    t = time.perf_counter()
    for _ in range(n): out = f(*a); jax.block_until_ready(out)
    return (time.perf_counter() - t) / n * 1e3
pd = jax.jit(R.policy_decider(pol.config))
print("policy decide ms", tm(pd, pol, obs, ins, jax.random.key(1)), flush=True)
sampler = SamplerConfig(num_policy=4, num_samples=20, gripper_dims=(-1,))
td = jax.jit(R.tap_decider(sampler, pol.config))
kn = R.knobs_for(b, 0.0, 24)
print("tap decide ms", tm(td, (pol, m.tap), obs, ins, jax.random.key(1), kn), flush=True)
step = jax.jit(wrappers.batch_step(env))
a = jnp.zeros((b, 7))
print("env step ms", tm(step, s, a), flush=True)
mesh = R.env_mesh()
print("devices", len(jax.devices()))
if len(jax.devices()) > 1:
    so, si, sk = R.shard((obs, ins, kn), mesh)
    pp = R.replicate((pol, m.tap), mesh)
    print("sharded policy decide ms", tm(pd, pp[0], so, si, jax.random.key(1)), flush=True)
    print("sharded tap decide ms", tm(td, pp, so, si, jax.random.key(1), sk), flush=True)
print("tap decide GFLOP", td.lower((pol, m.tap), obs, ins, jax.random.key(1), kn).compile().cost_analysis()["flops"] / 1e9)
print("policy decide GFLOP", pd.lower(pol, obs, ins, jax.random.key(1)).compile().cost_analysis()["flops"] / 1e9)
