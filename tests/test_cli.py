"""The command lines: every flag of every CLI has help text (tyro takes it from the field's comment)."""

import dataclasses
import os

import tyro

import tapjax
from eval.bench import BenchConfig
from eval.demo import DemoConfig
from eval.env_speed import SpeedConfig
from eval.experiments import ExperimentConfig
from eval.open_loop import OpenLoopConfig
from eval.report import ReportConfig
from eval.serve_load import LoadConfig
from tapjax.config import SamplerConfig
from tapjax.data.readers import KeyMap
from tapjax.envs.demonstrations import CollectConfig
from tapjax.envs.render import RenderConfig
from tapjax.serve import RequestKeys, ServeConfig
from tapjax.training.loop import OptimConfig
from tapjax.training.policy import PolicyTrainConfig
from tapjax.training.sim_labels import SimLabelConfig
from tapjax.training.vae import VAETrainConfig
from tapjax.training.verifier import VerifierTrainConfig
from train.all import AllConfig
from train.export import ExportConfig
from train.ship import ShipConfig

CONFIGS = [
    AllConfig,
    CollectConfig,
    BenchConfig,
    ServeConfig,
    SimLabelConfig,
    VerifierTrainConfig,
    PolicyTrainConfig,
    VAETrainConfig,
    OptimConfig,
    SpeedConfig,
    LoadConfig,
    OpenLoopConfig,
    ReportConfig,
    ExportConfig,
    ShipConfig,
    RenderConfig,
    RequestKeys,
    KeyMap,
    SamplerConfig,
    DemoConfig,
    ExperimentConfig,
]


def _with_nested(classes) -> list:
    """The configs and every config nested in them as a field's default (`--model.width`, ...)."""
    seen, todo = [], list(classes)
    while todo:
        cls = todo.pop()
        if cls in seen:
            continue
        seen.append(cls)
        for f in dataclasses.fields(cls):
            d = f.default if f.default_factory is dataclasses.MISSING else f.default_factory()
            if dataclasses.is_dataclass(d):
                todo.append(type(d))
    return seen


def test_every_cli_flag_has_help_text():
    classes = _with_nested(CONFIGS + [tapjax.VAEConfig, tapjax.VerifierConfig, tapjax.PolicyConfig,
                                      tapjax.StateBackboneConfig, tapjax.QwenBackboneConfig])
    assert tapjax.QwenBackboneConfig in classes and len(classes) > len(CONFIGS) + 3
    missing = [
        f"{cls.__name__}.{field.name}"
        for cls in classes
        for field in dataclasses.fields(cls)
        if not tyro._docstrings.get_field_docstring(cls, field.name, ())
    ]
    assert not missing, f"fields with no help text: {', '.join(missing)}"


def test_help_runs_quietly_and_lists_the_choices():
    """`--help` of a CLI that imports the suite: exit 0, the experiments and presets listed, and no
    message about optional backends the user did not ask for (MJX's Warp import)."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "eval.experiments", "--help"], capture_output=True, text=True,
                       timeout=300, env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert r.returncode == 0, r.stderr[-2000:]
    out = r.stdout + r.stderr
    assert "warp" not in out.lower(), out[:2000]
    assert all(name in r.stdout for name in ("main_table", "label_ranking", "tiny", "default"))
