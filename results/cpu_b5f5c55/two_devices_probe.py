# The main job's decision (shipped models, B = 32, N = 4, M = 20) on one XLA CPU device vs the batch
# split over two host devices. From the repository root, then compare the two actions:
#   for n in 1 2; do JAX_PLATFORMS=cpu NPROC=8 .venv/bin/python results/cpu_b5f5c55/two_devices_probe.py $n; done
import os, sys, tempfile
sys.path[:0] = ["."]
nd = int(sys.argv[1])
os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={nd}"
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P, Mesh
from tapjax import pretrained, policies, timing
import tapjax
m = pretrained.load("tabletop")
pol = m.policies["flow"]; W = m.tap.verifier
B, N, M = 32, 4, 20
rng = np.random.default_rng(0)
mesh = Mesh(np.array(jax.devices()), ("env",))
sh = NamedSharding(mesh, P("env")); rep = NamedSharding(mesh, P())
put = lambda x: jax.device_put(x, sh)
obs = put(jnp.asarray(rng.normal(size=(B, W.config.obs_dim)).astype(np.float32)))
ins = put(jnp.asarray(rng.normal(size=(B, W.config.instruction_dim)).astype(np.float32)))
chunks = put(jnp.tanh(jnp.asarray(rng.normal(size=(B, N, 10, 7)).astype(np.float32))))
tap = jax.device_put(m.tap, rep); pol = jax.device_put(pol, rep)
def bench(name, f, *a):  # tapjax.timing: first call (compile) apart, 2 warm-ups, median of 5
    f = jax.jit(f); t = timing.time_fn(f, *a, repeats=5)
    print(f"devices={nd} {name:28s} {t['median_ms']:8.1f} ms (first call {t['compile_ms'] / 1e3:.1f} s)", flush=True)
    return f(*a)
bench("policy sample N=4", lambda o, i, k: policies.sample(pol, o, i, k, N), obs, ins, jax.random.key(0))
sc = tapjax.SamplerConfig(num_policy=N, num_samples=M, gripper_dims=(-1,))
r = bench("sample_and_select (chunks)", lambda o, i, k, c: tapjax.sample_and_select(tap, o, i, k, sc, policy_chunks=c), obs, ins, jax.random.key(1), chunks)
path = os.path.join(tempfile.gettempdir(), f"two_devices_probe_action{nd}.npy")
np.save(path, np.asarray(r.action))
other = os.path.join(tempfile.gettempdir(), f"two_devices_probe_action{3 - nd}.npy")
if os.path.exists(other):
    print("max |action difference| between the two runs:", float(np.abs(np.load(other) - np.asarray(r.action)).max()))
