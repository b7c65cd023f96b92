"""The training library: a pure update step, the shared fit loop, and one trainer per model.

    from tapjax.training import policy
    summary = policy.train(policy.PolicyTrainConfig(data="runs/demos", out="runs/flow"))

  state     TrainState, make_update (Optax step + parameter EMA), ema_update
  loop      OptimConfig, FitSpec, fit: jitted multi-step updates, sharding, Orbax checkpoints, resume
  data      load_episodes (a dataset spec -> checked episodes), run summaries
  policy    PolicyTrainConfig, train (flow matching / autoregressive tokens)
  vae       VAETrainConfig, train (the authors' Action-VAE recipe)
  verifier  VerifierTrainConfig, train (progress labels from the demonstrations)

`train/` holds the command lines over these (`python -m train.policy <preset>`).
"""

from tapjax.training.state import TrainState, ema_update, init_train_state, make_update

# The trainers are submodules, imported by name (`from tapjax.training import policy`), and the fit
# loop (Orbax, tqdm) loads on first use, so that `import tapjax` stays light.
__all__ = ["FitSpec", "OptimConfig", "TrainState", "ema_update", "fit", "init_train_state", "make_update"]


def __getattr__(name):
    if name in ("FitSpec", "OptimConfig", "fit"):
        from tapjax.training import loop

        return getattr(loop, name)
    raise AttributeError(f"module 'tapjax.training' has no attribute {name!r}")
