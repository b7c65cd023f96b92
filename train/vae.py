"""Trains the vae from a named preset (`configs`), every field overridable on the command line.

    python -m train.vae default --data runs/demos --out runs/vae --latent-sweep 8 16 24 32

The library side is `tapjax.training.vae` (its TrainConfig and `train`).
"""

import tyro

from configs import training_presets
from tapjax import cli
from tapjax.training.vae import train

if __name__ == "__main__":
    print(cli.main(train, lambda: tyro.extras.overridable_config_cli(training_presets("vae"))))
