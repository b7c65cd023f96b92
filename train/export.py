"""Inference-only copies of trained checkpoints (weights + configs, no optimizer state).

    python -m train.export runs/default/vae/checkpoints runs/default/verifier/checkpoints --out runs/export

Each source checkpoint directory becomes <out>/<name>, with name the directory above `checkpoints`
(here `vae` and `verifier`); `tapjax.checkpoint.load_model` reads either kind.
"""

from __future__ import annotations

import dataclasses
import pathlib

import tyro

from tapjax import checkpoint


def export(src: pathlib.Path, dst: pathlib.Path) -> pathlib.Path:
    model, meta = checkpoint.load_model(src)
    checkpoint.export_model(dst, model, meta)
    return dst


def name_of(src: pathlib.Path) -> str:
    src = pathlib.Path(src)
    return src.parent.name if src.name == "checkpoints" else src.name


@dataclasses.dataclass(frozen=True)
class ExportConfig:
    sources: tyro.conf.Positional[tuple[pathlib.Path, ...]]
    out: pathlib.Path = pathlib.Path("runs/export")


def main(cfg: ExportConfig) -> list[pathlib.Path]:
    names = [name_of(s) for s in cfg.sources]
    if len(set(names)) != len(names):
        raise ValueError(f"sources: two sources share a name {names}; export them to different --out folders")
    return [export(s, cfg.out / n) for s, n in zip(cfg.sources, names)]


if __name__ == "__main__":
    for p in main(tyro.cli(ExportConfig)):
        print(p)
