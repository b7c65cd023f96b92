"""Trains the verifier from a named preset (`configs`), every field overridable on the command line.

    python -m train.verifier default --data runs/demos --out runs/verifier

The library side is `tapjax.training.verifier` (its TrainConfig and `train`).
"""

import tyro

from configs import training_presets
from tapjax.training.verifier import train

if __name__ == "__main__":
    print(train(tyro.extras.overridable_config_cli(training_presets("verifier"))))
