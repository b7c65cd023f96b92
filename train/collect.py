"""Collects scripted-expert demonstrations in the tabletop suite as a LeRobot v3.0 dataset.

    python -m train.collect --out runs/demos --episodes-per-task 8                   # small, CPU
    python -m train.collect --out runs/demos --episodes-per-task 200 --batch 4096 --dart 0.5   # GPU

`--dart` noise is executed in bursts (`--dart-on` steps every `--dart-on` + `--dart-off`); chunks that
span a burst are recorded as perturbed and skipped by the chunk trainers (`tapjax.data.Episode.perturbed`).

The library side is `tapjax.envs.demonstrations` (`CollectConfig`, `collect`, `write`).
"""


from tapjax import cli
from tapjax.envs.demonstrations import CollectConfig, write

if __name__ == "__main__":
    cli.main(write, CollectConfig)
