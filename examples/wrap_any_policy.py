"""Wrap a policy from any framework with TapSampling, through the precomputed-chunk path.

Your policy runs where it always runs (PyTorch, a robot PC, a server); you hand its N chunks for one
observation to `sample_and_select`, which adds M posterior samples, scores all N + M with the
verifier and returns the chunk to execute.

    python examples/wrap_any_policy.py                                     # random weights, to see it run
    python examples/wrap_any_policy.py --vae runs/tiny/vae/checkpoints --verifier runs/tiny/verifier/checkpoints

The "PyTorch-style" policy below is a stand-in with the usual shape of such code (an nn.Module-like
object called on a batch of observations); swap in your own, e.g. `policy(torch.from_numpy(obs))`
followed by `.detach().cpu().numpy()`.
"""

from __future__ import annotations

import dataclasses
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

import tapjax
from tapjax.adapters import PrecomputedChunks


class TorchStylePolicy:
    """Stand-in for a torch.nn.Module: __call__(obs (N, O)) -> chunks (N, H, A), stochastic."""

    def __init__(self, obs_dim: int, horizon: int = 10, action_dim: int = 7, seed: int = 0):
        self.rng = np.random.default_rng(seed)
        self.w = self.rng.normal(size=(obs_dim, horizon * action_dim)).astype(np.float32) / np.sqrt(obs_dim)
        self.horizon, self.action_dim = horizon, action_dim

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        noise = 0.3 * self.rng.normal(size=(obs.shape[0], self.horizon * self.action_dim))
        return np.tanh(obs @ self.w + noise).reshape(-1, self.horizon, self.action_dim).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class Args:
    vae: pathlib.Path | None = None
    verifier: pathlib.Path | None = None
    instruction: str = "open the drawer"
    num_policy: int = 4
    num_samples: int = 20


def main(args: Args) -> tapjax.SampleSelectOutput:
    if args.vae and args.verifier:
        vae, _ = tapjax.checkpoint.load_model(args.vae)
        verifier, _ = tapjax.checkpoint.load_model(args.verifier)
    else:  # random weights with the suite's observation size
        vae = tapjax.vae.init_model(tapjax.VAEConfig(width=32, mlp_dim=32, num_heads=2, num_layers=3, latent_dim=8), 0)
        verifier = tapjax.verifier.init_model(tapjax.VerifierConfig(
            backbone=tapjax.StateBackboneConfig(width=32, mlp_dim=64, num_heads=2, num_layers=1),
            head_width=32, head_mlp_dim=64, head_heads=2, head_layers=1, num_queries=2), 1)
    models = tapjax.TapModels(verifier=verifier, vae=vae)
    obs = np.random.default_rng(1).normal(size=(verifier.config.obs_dim,)).astype(np.float32)

    policy = TorchStylePolicy(verifier.config.obs_dim)
    chunks = PrecomputedChunks(policy(np.repeat(obs[None], args.num_policy, axis=0))).sample()  # (N, H, A)

    instruction = tapjax.language.embed([args.instruction], verifier.config.backbone.encoder)  # (1, E)
    config = tapjax.SamplerConfig(num_policy=args.num_policy, num_samples=args.num_samples, gripper_dims=(-1,))
    out = tapjax.sample_and_select(models, jnp.asarray(obs[None]), jnp.asarray(instruction), jax.random.key(0),
                                   config, policy_chunks=jnp.asarray(chunks[None]))
    print(f"{args.num_policy} policy chunks + {args.num_samples} posterior samples scored; "
          f"{int(out.kept[0].sum())} above the threshold; executing a chunk of shape {tuple(out.action[0].shape)}")
    return out


if __name__ == "__main__":
    import tyro

    main(tyro.cli(Args))
