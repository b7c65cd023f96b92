"""How wide the shipped Action-VAE's posteriors are, against how far apart the policy's chunks encode.

    JAX_PLATFORMS=cpu python results/paper_cpu_15fc372/posterior_width.py   # prints posterior_width.txt
"""
import jax
import jax.numpy as jnp

from tapjax import envs, policies, pretrained

models = pretrained.load("tabletop")
env = envs.make("tabletop")
state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), 32), jnp.arange(32) % 21)
chunks = policies.sample(models.policies["flow"], state.obs["state"], state.obs["instruction"], jax.random.key(1), 8)
mu, logvar = models.tap.vae.module().encode(chunks)  # (32 states, 8 draws, D)
print(f"32 start states of the suite, 8 flow-policy draws each, latent D = {mu.shape[-1]}")
print(f"posterior std per latent dim: median {float(jnp.median(jnp.exp(0.5 * logvar))):.4f}, "
      f"max {float(jnp.exp(0.5 * logvar).max()):.4f}")
print(f"std of the 8 draws' posterior means per latent dim (within a state): "
      f"{float(mu.std(axis=1).mean()):.4f}")
