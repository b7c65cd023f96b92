# Compile time of the tiny TapSampling decider and the flow policy, run: [XLA_FLAGS=--xla_backend_optimization_level=0] JAX_PLATFORMS=cpu python results/cpu_c7fdb85/compile_probe_decider.py
import time, sys, jax, jax.numpy as jnp, numpy as np
sys.path.insert(0, "tests")
import configs, tapjax
from tapjax import policies, rollout
from tapjax.inference import SamplerConfig
t = configs.get("tiny")
pm = policies.init_model(t.policy["flow"], 0)
tap = tapjax.TapModels(verifier=tapjax.verifier.init_model(t.verifier, 1), vae=tapjax.vae.init_model(t.vae, 2))
B = 4
obs = jnp.zeros((B, 63)); ins = jnp.zeros((B, t.verifier.backbone.instruction_dim if hasattr(t.verifier.backbone, "instruction_dim") else 384))
def tc(name, f, *a):
    t0 = time.perf_counter(); c = jax.jit(f).lower(*a).compile(); print(f"{name}: compile {time.perf_counter()-t0:.1f} s", flush=True); return c
for strategies in ["posterior"]:
    sampler = __import__("dataclasses").replace(t.sampler, strategy=strategies)
    dec = rollout.tap_decider(sampler, t.policy["flow"])
    kn = rollout.knobs_for(B, 0.08, sampler.num_candidates)
    try:
        tc(f"tap {strategies}", lambda p, o, i, k, kn: dec(p, o, i, k, kn), (pm, tap), obs, ins, jax.random.key(0), kn)
    except Exception as e:
        print("err", type(e).__name__, str(e)[:300])
pd = rollout.policy_decider(t.policy["flow"])
tc("policy flow", lambda p, o, i, k: pd(p, o, i, k), pm, obs, ins, jax.random.key(0))
fn = policies.policy_fn(t.policy["flow"])
from tapjax.sampling import sample_policy
tc("sample_policy N=4", lambda p, o, i, k: sample_policy(fn, p, o, i, k, 4), pm, obs, ins, jax.random.key(0))
