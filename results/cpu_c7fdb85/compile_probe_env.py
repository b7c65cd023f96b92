# Compile times of the batched reset and step (C kinematics vs MJX), run: JAX_PLATFORMS=cpu python results/cpu_c7fdb85/compile_probe_env.py
import time, jax, jax.numpy as jnp, numpy as np
from tapjax import envs
from tapjax.envs import physics
env = envs.make("tabletop")
m = env.mjx_model
B = 4
keys = jax.random.split(jax.random.key(0), B)
def tc(name, f, *a):
    t = time.perf_counter(); c = jax.jit(f).lower(*a).compile(); print(f"{name}: compile {time.perf_counter()-t:.1f} s", flush=True); return c
r = tc("reset", jax.vmap(env.reset), keys)
st = r(keys)
# compare to MJX kinematics
d2 = jax.jit(jax.vmap(lambda d: physics.kinematics(m, d)))(st.data)
for f in physics.KINEMATIC_FIELDS + ("qpos",):
    print(f, float(jnp.max(jnp.abs(getattr(st.data, f) - getattr(d2, f)))))
print("cinert", float(jnp.max(jnp.abs(st.data._impl.cinert - d2._impl.cinert))))
s = tc("step", jax.vmap(env.step), st, jnp.zeros((B, 7)))
st2 = s(st, jnp.full((B, 7), 0.3))
d3 = jax.jit(jax.vmap(lambda d: physics.kinematics(m, d)))(st2.data)
print("after step", max(float(jnp.max(jnp.abs(getattr(st2.data, f) - getattr(d3, f)))) for f in physics.KINEMATIC_FIELDS))
t=time.perf_counter(); 
for _ in range(20): st2 = s(st2, jnp.full((B, 7), 0.3))
jax.block_until_ready(st2); print("step ms", (time.perf_counter()-t)/20*1e3)
one = jax.jit(env.reset)(keys[0]); print("unbatched ok", one.obs["state"].shape)
