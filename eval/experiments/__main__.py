"""`python -m eval.experiments ...`: the experiments' command line (see `eval.experiments`)."""

import pathlib
import sys

from eval.experiments.config import ExperimentConfig
from eval.experiments.main import run
from tapjax import cli

# Named as the module this package replaced (<package>.py), so usage and error lines read as before.
cli.main(run, ExperimentConfig, prog=str(pathlib.Path(sys.argv[0]).parent) + ".py")
