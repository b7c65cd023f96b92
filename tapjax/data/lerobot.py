"""LeRobot v3.0 dataset layout, written and read with pyarrow (no lerobot dependency).

    meta/info.json
    meta/tasks.parquet                         task (str), task_index
    meta/episodes/chunk-000/file-000.parquet   episode_index, tasks, length, success, data/chunk_index,
                                               data/file_index, dataset_from_index, dataset_to_index
    data/chunk-000/file-000.parquet            action, observation.state, timestamp, frame_index,
                                               episode_index, index, task_index

"Tasks" in LeRobot are the language instructions. The writer builds the whole dataset in a temporary
folder beside the target and renames it into place, so a crash never leaves a half-written dataset
and an existing one is replaced only once the new one is complete.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import tempfile
from collections.abc import Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tapjax.data.episode import Episode

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"


def _list_column(arrays: np.ndarray) -> pa.FixedSizeListArray:
    flat = pa.array(arrays.reshape(-1).astype(np.float32))
    return pa.FixedSizeListArray.from_arrays(flat, arrays.shape[1])


def write_lerobot(path: str | os.PathLike, episodes: Sequence[Episode], *, fps: float, robot_type: str = "tapjax",
                  action_names: Sequence[str] | None = None, state_names: Sequence[str] | None = None) -> pathlib.Path:
    """Writes `episodes` as one LeRobot v3.0 dataset at `path` (replacing it atomically)."""
    path = pathlib.Path(path)
    if not episodes:
        raise ValueError("episodes: nothing to write (empty list)")
    a_dim, s_dim = episodes[0].actions.shape[1], episodes[0].states.shape[1]
    for i, e in enumerate(episodes):
        if e.actions.ndim != 2 or e.states.ndim != 2 or e.actions.shape[0] != e.states.shape[0] or e.actions.shape[0] < 1:
            raise ValueError(f"episodes[{i}]: expected actions (T, A) and states (T, S) with T >= 1, got "
                             f"{e.actions.shape} and {e.states.shape}")
        if e.actions.shape[1] != a_dim or e.states.shape[1] != s_dim:
            raise ValueError(f"episodes[{i}]: dims {e.actions.shape[1]}, {e.states.shape[1]} differ from episode 0's "
                             f"{a_dim}, {s_dim}")
        if not (np.isfinite(e.actions).all() and np.isfinite(e.states).all()):
            raise ValueError(f"episodes[{i}]: contains non-finite values")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        instructions = sorted({e.instruction for e in episodes})
        task_of = {t: i for i, t in enumerate(instructions)}
        lengths = np.array([len(e.actions) for e in episodes])
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        actions = np.concatenate([e.actions for e in episodes]).astype(np.float32)
        states = np.concatenate([e.states for e in episodes]).astype(np.float32)
        frame = np.concatenate([np.arange(n) for n in lengths])
        episode = np.repeat(np.arange(len(episodes)), lengths)
        task = np.repeat([task_of[e.instruction] for e in episodes], lengths)
        data = pa.table({
            "action": _list_column(actions),
            "observation.state": _list_column(states),
            "timestamp": pa.array((frame / fps).astype(np.float32)),
            "frame_index": pa.array(frame.astype(np.int64)),
            "episode_index": pa.array(episode.astype(np.int64)),
            "index": pa.array(np.arange(len(frame), dtype=np.int64)),
            "task_index": pa.array(task.astype(np.int64)),
        })
        (tmp / "data/chunk-000").mkdir(parents=True)
        pq.write_table(data, tmp / DATA_PATH.format(chunk_index=0, file_index=0))
        (tmp / "meta/episodes/chunk-000").mkdir(parents=True)
        pq.write_table(pa.table({"task": instructions, "task_index": np.arange(len(instructions), dtype=np.int64)}),
                       tmp / "meta/tasks.parquet")
        pq.write_table(pa.table({
            "episode_index": np.arange(len(episodes), dtype=np.int64),
            "tasks": [[e.instruction] for e in episodes],
            "length": lengths.astype(np.int64),
            "success": [bool(e.success) for e in episodes],
            "suite_task_index": np.array([e.task_index for e in episodes], np.int64),
            "data/chunk_index": np.zeros(len(episodes), np.int64),
            "data/file_index": np.zeros(len(episodes), np.int64),
            "dataset_from_index": starts.astype(np.int64),
            "dataset_to_index": (starts + lengths).astype(np.int64),
        }), tmp / EPISODES_PATH.format(chunk_index=0, file_index=0))
        feature = lambda dim, names: {"dtype": "float32", "shape": [dim], "names": list(names) if names else None}  # noqa: E731
        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "fps": fps,
            "total_episodes": len(episodes), "total_frames": int(lengths.sum()), "total_tasks": len(instructions),
            "chunks_size": 1000, "splits": {"train": f"0:{len(episodes)}"},
            "data_path": DATA_PATH, "video_path": None,
            "features": {
                "action": feature(a_dim, action_names),
                "observation.state": feature(s_dim, state_names),
                "timestamp": {"dtype": "float32", "shape": [1], "names": None},
                "frame_index": {"dtype": "int64", "shape": [1], "names": None},
                "episode_index": {"dtype": "int64", "shape": [1], "names": None},
                "index": {"dtype": "int64", "shape": [1], "names": None},
                "task_index": {"dtype": "int64", "shape": [1], "names": None},
            },
        }
        (tmp / "meta/info.json").write_text(json.dumps(info, indent=2))
        old = None
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            path.rename(old)
        tmp.rename(path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def read_lerobot(path: str | os.PathLike) -> list[Episode]:
    """Reads a LeRobot v3.0 dataset written by `write_lerobot` (or any v3.0 set with these columns)."""
    path = pathlib.Path(path)
    info_file = path / "meta/info.json"
    if not info_file.exists():
        raise FileNotFoundError(f"{info_file}: missing; not a LeRobot dataset folder")
    info = json.loads(info_file.read_text())
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise ValueError(f"{info_file}: codebase_version {info.get('codebase_version')!r}, expected {CODEBASE_VERSION!r}")
    tasks = pq.read_table(path / "meta/tasks.parquet").to_pydict()
    task_text = dict(zip(tasks["task_index"], tasks["task"]))
    eps = pa.concat_tables([pq.read_table(f) for f in sorted((path / "meta/episodes").glob("chunk-*/file-*.parquet"))])
    data = pa.concat_tables([pq.read_table(f) for f in sorted((path / "data").glob("chunk-*/file-*.parquet"))])
    for col in ("action", "observation.state", "episode_index", "task_index"):
        if col not in data.column_names:
            raise ValueError(f"{path / 'data'}: column {col!r} missing; columns are {data.column_names}")
    actions = np.stack(data["action"].to_numpy(zero_copy_only=False)).astype(np.float32)
    states = np.stack(data["observation.state"].to_numpy(zero_copy_only=False)).astype(np.float32)
    ep_index = data["episode_index"].to_numpy()
    task_index = data["task_index"].to_numpy()
    meta = eps.to_pydict()
    out = []
    for k, e in enumerate(meta["episode_index"]):
        rows = np.nonzero(ep_index == e)[0]
        success = bool(meta["success"][k]) if "success" in meta else True
        suite = int(meta["suite_task_index"][k]) if "suite_task_index" in meta else int(task_index[rows[0]])
        out.append(Episode(actions[rows], states[rows], task_text[int(task_index[rows[0]])], success, suite))
    return out
