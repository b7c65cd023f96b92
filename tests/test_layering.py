"""The layers' imports as the README states them: `import tapjax` stays light, and the main job
(`eval.demo`) loads nothing of `train`. (`lint-imports` in `.ci/run` checks the whole graph.)"""

import json
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _modules_after(statement: str) -> set[str]:
    code = f"import json, sys\n{statement}\nprint(json.dumps(sorted(sys.modules)))"
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, cwd=ROOT,
                         timeout=300, check=True)
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


def _top_level(modules: set[str]) -> set[str]:
    return {m.split(".")[0] for m in modules}


def test_import_tapjax_loads_no_training_or_checkpoint_stack():
    """No Orbax, tqdm or tapjax.training (the trainers' Optax state); Optax only as Flax NNX's own
    import (`flax.nnx` imports its optimizer module, and with it Optax, whoever imports it)."""
    modules = _modules_after("import tapjax")
    loaded = _top_level(modules)
    assert not loaded & {"orbax", "tqdm"}, sorted(loaded & {"orbax", "tqdm"})
    assert not [m for m in modules if m.startswith("tapjax.training")]
    if "optax" in loaded:
        assert "optax" in _top_level(_modules_after("from flax import nnx"))


def test_the_demo_imports_nothing_of_train():
    loaded = _modules_after("import eval.demo")
    assert not {m for m in loaded if m == "train" or m.startswith("train.")}
