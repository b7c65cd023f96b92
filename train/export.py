"""Inference-only copies of trained checkpoints: one `.npz` per model (weights + config + meta).

    python -m train.export runs/default/vae/checkpoints runs/default/verifier/checkpoints --out runs/export

Each source checkpoint directory becomes <out>/<name>.npz, with name the directory above
`checkpoints` (here `vae` and `verifier`); `tapjax.pretrained.load_file` reads it.
"""

from __future__ import annotations

import dataclasses
import pathlib

import tyro

from tapjax import checkpoint, pretrained


def name_of(src: pathlib.Path) -> str:
    src = pathlib.Path(src)
    return src.parent.name if src.name == "checkpoints" else src.name


@dataclasses.dataclass(frozen=True)
class ExportConfig:
    sources: tyro.conf.Positional[tuple[pathlib.Path, ...]]  # checkpoint folders to export, each to <out>/<name>.npz
    out: pathlib.Path = pathlib.Path("runs/export")  # folder of the exported .npz files


def main(cfg: ExportConfig) -> list[pathlib.Path]:
    if not cfg.sources:
        raise SystemExit("export: no source checkpoint directories given; nothing to export")
    names = [name_of(s) for s in cfg.sources]
    if len(set(names)) != len(names):
        raise SystemExit(f"export: two sources share a name {names}; export them to different --out folders")
    out = []
    for src, name in zip(cfg.sources, names):
        if checkpoint.latest_step(src) is None:
            raise SystemExit(f"export: {src} holds no complete checkpoint; train it first (`python -m train.all`)")
        model, meta = checkpoint.load_model(src)
        out.append(pretrained.export(cfg.out / f"{name}.npz", model, meta))
    return out


if __name__ == "__main__":
    from tapjax import cli

    for p in cli.main(main, ExportConfig):
        print(p)
