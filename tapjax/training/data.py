"""What the trainers share: loading and checking a dataset, the run directory, and the report line."""

from __future__ import annotations

import json
import pathlib

import numpy as np

from tapjax import files
from tapjax.data import Episode
from tapjax.data.chunks import check_episodes
from tapjax.data.readers import KeyMap, read_episodes


def load_episodes(spec: str | pathlib.Path, horizon: int, max_per_task: int | None = None,
                  keys: KeyMap = KeyMap()) -> list[Episode]:
    """A dataset ('lerobot:PATH', 'hdf5:PATH', 'calvin:PATH' or a path) -> its episodes, checked
    (missing, empty, too short, NaN: clear errors).

    `max_per_task` keeps the first n episodes of every task (fewer demonstrations, a weaker policy).
    """
    episodes = read_episodes(spec, keys)  # a missing path: FileNotFoundError naming it
    if max_per_task is not None:
        if max_per_task < 1:
            raise ValueError(f"max_episodes_per_task: expected None or >= 1, got {max_per_task}")
        seen: dict[int, int] = {}
        kept = []
        for e in episodes:
            seen[e.task_index] = seen.get(e.task_index, 0) + 1
            if seen[e.task_index] <= max_per_task:
                kept.append(e)
        episodes = kept
    check_episodes(episodes, horizon, name=f"data {spec}")
    return episodes


def fingerprint(spec: str | pathlib.Path) -> dict:
    """What identifies a dataset for `--resume`: its spec and every file's relative path, size and
    SHA-256 (files over 256 MiB: size and the first and last MiB)."""
    import hashlib

    s = str(spec)
    path = pathlib.Path(s.split(":", 1)[1] if ":" in s and not pathlib.Path(s).exists() else s)
    paths = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path] if path.is_file() else []
    h = hashlib.sha256()
    for f in paths:
        size = f.stat().st_size
        h.update(f"{f.relative_to(path) if path.is_dir() else f.name}:{size}".encode())
        with open(f, "rb") as fh:
            if size <= 256 << 20:
                h.update(fh.read())
            else:
                h.update(fh.read(1 << 20))
                fh.seek(-(1 << 20), 2)
                h.update(fh.read())
    return {"spec": s, "files": len(paths), "sha256": h.hexdigest()}


def write_summary(out: pathlib.Path, summary: dict) -> None:
    files.write_text(pathlib.Path(out) / "summary.json",
                     json.dumps(summary, indent=2, default=lambda o: float(np.asarray(o))))


def run_dict(cfg) -> dict:
    """The fields of a trainer config that define the run, for the checkpoint's resume check
    (paths, resume, sweeps and the nested model / optimizer configs, saved separately, excluded)."""
    import dataclasses

    skip = {"out", "resume", "overwrite", "stop_at", "model", "optim", "data", "keys", "latent_sweep"}
    d = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg) if f.name not in skip}
    return json.loads(json.dumps(d, default=str))
