"""LeRobot v3.0 dataset layout, written and read with pyarrow (no lerobot dependency).

    meta/info.json
    meta/stats.json                            per feature: min, max, mean, std, count, q01 .. q99
    meta/tasks.parquet                         task_index, indexed by task (pandas index "task")
    meta/episodes/chunk-000/file-000.parquet   episode_index, tasks, length, data/chunk_index,
                                               data/file_index, dataset_from_index, dataset_to_index,
                                               meta/episodes/chunk_index, meta/episodes/file_index,
                                               stats/<feature>/<stat>
    meta/tapjax_episodes.parquet               episode_index, success, suite_task_index, [perturbed] (ours)
    data/chunk-000/file-000.parquet            action, observation.state, timestamp, frame_index,
                                               episode_index, index, task_index

"Tasks" in LeRobot are the language instructions. The layout is what lerobot's own
`LeRobotDataset` writes (its tasks table keeps the instruction as the pandas index, its episode
table the per-episode stats), so lerobot reads the instructions back as strings and can append
with `LeRobotDataset.resume`; what lerobot has no column for (success, the suite's task id) lives
in a file of our own beside them. The writer builds the whole dataset in a temporary folder beside
the target and renames it into place, so a crash never leaves a half-written dataset and an
existing one is replaced only once the new one is complete.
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


QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # lerobot's DEFAULT_QUANTILES, stored as q01 .. q99


def _list_column(arrays: np.ndarray) -> pa.FixedSizeListArray:
    flat = pa.array(arrays.reshape(-1).astype(np.float32))
    return pa.FixedSizeListArray.from_arrays(flat, arrays.shape[1])


def feature_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """lerobot's per-feature statistics of frames x (N, D): min, max, mean, std (population),
    count (1,), and the quantiles q01, q10, q50, q90, q99; each (D,)."""
    x = np.asarray(x, np.float64).reshape(len(x), -1)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    for q in QUANTILES:
        out[f"q{int(round(q * 100)):02d}"] = np.quantile(x, q, axis=0) if len(x) > 1 else x.mean(0)
    return out


def aggregate_stats(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Dataset statistics from per-episode ones, as lerobot aggregates them: min / max elementwise,
    count-weighted mean, the parallel variance formula, count-weighted quantiles."""
    n = np.array([p["count"][0] for p in parts], np.float64)
    total = n.sum()
    mean = sum(p["mean"] * c for p, c in zip(parts, n)) / total
    var = sum((p["std"] ** 2 + (p["mean"] - mean) ** 2) * c for p, c in zip(parts, n)) / total
    out = {"min": np.min([p["min"] for p in parts], 0), "max": np.max([p["max"] for p in parts], 0), "mean": mean,
           "std": np.sqrt(np.maximum(var, 0.0)), "count": np.array([int(total)])}
    for q in QUANTILES:
        k = f"q{int(round(q * 100)):02d}"
        out[k] = sum(p[k] * c for p, c in zip(parts, n)) / total
    return out


def _tasks_table(instructions: list[str]) -> pa.Table:
    """The tasks table as pandas writes `DataFrame({"task_index": ...}, index=Index(tasks, name="task"))`:
    lerobot reads the instruction from that index."""
    meta = {"index_columns": ["task"],
            "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                                "metadata": {"encoding": "UTF-8"}}],
            "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                         "numpy_type": "int64",
                         "metadata": None},
                        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                         "metadata": None}],
            "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0"}
    table = pa.table({"task_index": pa.array(np.arange(len(instructions), dtype=np.int64)),
                      "task": pa.array(instructions, pa.string())})
    return table.replace_schema_metadata({b"pandas": json.dumps(meta).encode()})


ROBOT_TYPE = "tapjax"  # the robot type of the suite's own demonstrations (what simulated labels can replay)


def write_lerobot(path: str | os.PathLike, episodes: Sequence[Episode], *, fps: float, robot_type: str = ROBOT_TYPE,
                  action_names: Sequence[str] | None = None, state_names: Sequence[str] | None = None) -> pathlib.Path:
    """Writes `episodes` as one LeRobot v3.0 dataset at `path` (replacing it atomically)."""
    path = pathlib.Path(path)
    if not episodes:
        raise ValueError("episodes: nothing to write (empty list)")
    a_dim, s_dim = episodes[0].actions.shape[1], episodes[0].states.shape[1]
    for i, e in enumerate(episodes):
        if (e.actions.ndim != 2 or e.states.ndim != 2 or e.actions.shape[0] != e.states.shape[0]
                or e.actions.shape[0] < 1):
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
        pq.write_table(_tasks_table(instructions), tmp / "meta/tasks.parquet")
        # Per-episode statistics of every feature (the columns lerobot's own episode table has).
        columns = {"action": actions, "observation.state": states, "timestamp": (frame / fps)[:, None],
                   "frame_index": frame[:, None], "episode_index": episode[:, None],
                   "index": np.arange(len(frame))[:, None], "task_index": task[:, None]}
        ints = {"frame_index", "episode_index", "index", "task_index"}
        per_ep = [{f: feature_stats(col[a:a + n]) for f, col in columns.items()} for a, n in zip(starts, lengths)]
        ep_cols = {
            "episode_index": np.arange(len(episodes), dtype=np.int64),
            "tasks": [[e.instruction] for e in episodes],
            "length": lengths.astype(np.int64),
            "data/chunk_index": np.zeros(len(episodes), np.int64),
            "data/file_index": np.zeros(len(episodes), np.int64),
            "dataset_from_index": starts.astype(np.int64),
            "dataset_to_index": (starts + lengths).astype(np.int64),
            "meta/episodes/chunk_index": np.zeros(len(episodes), np.int64),
            "meta/episodes/file_index": np.zeros(len(episodes), np.int64),
        }
        for f in columns:
            for k in per_ep[0][f]:
                vals = [st[f][k] for st in per_ep]
                if k == "count" or (f in ints and k in ("min", "max")):
                    ep_cols[f"stats/{f}/{k}"] = pa.array([v.astype(np.int64).tolist() for v in vals],
                                                         pa.list_(pa.int64()))
                else:
                    ep_cols[f"stats/{f}/{k}"] = pa.array([v.astype(np.float64).tolist() for v in vals],
                                                         pa.list_(pa.float64()))
        pq.write_table(pa.table(ep_cols), tmp / EPISODES_PATH.format(chunk_index=0, file_index=0))
        ours = {"episode_index": np.arange(len(episodes), dtype=np.int64),
                "success": [bool(e.success) for e in episodes],
                "suite_task_index": np.array([e.task_index for e in episodes], np.int64)}
        if any(e.perturbed is not None for e in episodes):  # DART bursts (Episode.perturbed), per step
            ours["perturbed"] = pa.array([(np.zeros(n, bool) if e.perturbed is None else np.asarray(e.perturbed, bool)
                                           ).tolist() for e, n in zip(episodes, lengths)], pa.list_(pa.bool_()))
        pq.write_table(pa.table(ours), tmp / "meta/tapjax_episodes.parquet")
        stats = {f: {k: v.tolist() for k, v in aggregate_stats([st[f] for st in per_ep]).items()} for f in columns}
        (tmp / "meta/stats.json").write_text(json.dumps(stats, indent=1))
        def feature(dim, names):
            return {"dtype": "float32", "shape": [dim], "names": list(names) if names else None}

        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "fps": fps,
            "total_episodes": len(episodes), "total_frames": int(lengths.sum()), "total_tasks": len(instructions),
            "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 500,
            "splits": {"train": f"0:{len(episodes)}"}, "data_path": DATA_PATH, "video_path": None,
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
    """Reads a LeRobot dataset (v3.0, or v2.x) written by `write_lerobot`, lerobot, or anyone else."""
    from tapjax.data.readers import read_lerobot_any

    return read_lerobot_any(pathlib.Path(path))
