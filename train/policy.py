"""Trains the policy from a named preset (`configs`), every field overridable on the command line.

    python -m train.policy tiny-flow --data runs/tiny/demos --out runs/tiny/flow

The library side is `tapjax.training.policy` (its TrainConfig and `train`).
"""

import tyro

from configs import training_presets
from tapjax import cli
from tapjax.training.policy import train

if __name__ == "__main__":
    print(cli.main(train, lambda: tyro.extras.overridable_config_cli(training_presets("policy"))))
