"""Trains the verifier from a named preset (`configs`), every field overridable on the command line.

    python -m train.verifier default --data runs/demos --out runs/verifier

The library side is `tapjax.training.verifier` (its TrainConfig and `train`).
"""

import tyro

from configs import training_presets
from tapjax import cli
from tapjax.training.verifier import train

if __name__ == "__main__":
    print(cli.main(train, lambda: tyro.extras.overridable_config_cli(training_presets("verifier"))))
