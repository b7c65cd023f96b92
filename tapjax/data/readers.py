"""One reader interface over the common demonstration formats: `read_episodes(spec) -> [Episode]`.

    read_episodes("lerobot:/data/my_set")                       # LeRobot v3.0 or v2.1 (from meta/info.json)
    read_episodes("lerobot:/data/pi_set", keys=KeyMap(action="actions", state="state"))   # openpi's names
    read_episodes("hdf5:/data/libero_spatial/demo.hdf5")        # robomimic / LIBERO
    read_episodes("calvin:/data/calvin/training")               # CALVIN (language-annotated windows)
    read_episodes("/data/anything")                             # format detected from the files

Every reader yields `Episode(actions (T, A) float32, states (T, S) float32, instruction)`. pyarrow,
h5py and numpy only. Video / image features are skipped (state-based training), with a note.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import warnings

import numpy as np

from tapjax import files
from tapjax.data.episode import Episode

FORMATS = ("lerobot", "hdf5", "calvin")


@dataclasses.dataclass(frozen=True)
class KeyMap:
    """Which columns / datasets hold the actions and the state.

    LeRobot: column names (`action`, `observation.state`; openpi's converted sets use `actions`,
    `state`). HDF5: `action` is the dataset under data/demo_N (robomimic: `actions`); the state is
    the concatenation of `obs_keys` under data/demo_N/obs (default: every low-dimensional obs key in
    sorted order), or of `states` when there is no obs group.
    """

    action: str | None = None  # the actions' LeRobot column, HDF5 dataset or CALVIN npz key (None: the usual one)
    state: str | None = None  # LeRobot column of the state (None: observation.state, state or observation/state)
    obs_keys: tuple[str, ...] = ()  # HDF5 obs keys concatenated into the state (empty: every low-dim one, sorted)


def split_spec(spec: str | pathlib.Path) -> tuple[str, pathlib.Path]:
    """'fmt:/path' -> (fmt, path); a bare path gets its format detected."""
    s = str(spec)
    fmt, sep, rest = s.partition(":")
    if sep and fmt in FORMATS:
        path = pathlib.Path(rest)
    else:
        fmt, path = None, pathlib.Path(s)
    if not path.exists():
        raise FileNotFoundError(f"data: {path} does not exist")
    return fmt or detect_format(path), path


def detect_format(path: pathlib.Path) -> str:
    if path.is_dir() and (path / "meta" / "info.json").exists():
        return "lerobot"
    if path.is_file() and path.suffix in (".hdf5", ".h5", ".he5"):
        return "hdf5"
    if path.is_dir() and ((path / "ep_start_end_ids.npy").exists() or any(path.glob("episode_*.npz"))):
        return "calvin"
    if path.is_dir() and any(path.glob("*.hdf5")):  # one robomimic file, or a LIBERO suite's several
        return "hdf5"
    raise ValueError(f"data: cannot tell the format of {path}; write it as 'lerobot:PATH', 'hdf5:PATH' or "
                     f"'calvin:PATH' (formats: {', '.join(FORMATS)})")


def read_episodes(spec: str | pathlib.Path, keys: KeyMap = KeyMap()) -> list[Episode]:
    """All episodes of a dataset given as 'fmt:/path' or a path (see the module docstring)."""
    fmt, path = split_spec(spec)
    reader = {"lerobot": read_lerobot_any, "hdf5": read_hdf5, "calvin": read_calvin}[fmt]
    return reader(path, keys)


# ---- LeRobot v3.0 and v2.1 ----

def _frames(tables, keys: KeyMap, where: pathlib.Path):
    import pyarrow as pa

    data = pa.concat_tables(tables)
    a_key = keys.action or ("action" if "action" in data.column_names else "actions")
    s_key = keys.state or next((k for k in ("observation.state", "state", "observation/state")
                                if k in data.column_names), "observation.state")
    for col in (a_key, s_key, "episode_index"):
        if col not in data.column_names:
            raise ValueError(f"{where}: column {col!r} missing; columns are {data.column_names} "
                             f"(set KeyMap(action=..., state=...) for other names)")
    to_np = lambda c: np.stack(data[c].to_numpy(zero_copy_only=False)).astype(np.float32)  # noqa: E731
    task = data["task_index"].to_numpy() if "task_index" in data.column_names else np.zeros(len(data), np.int64)
    frame = data["frame_index"].to_numpy() if "frame_index" in data.column_names else None
    return to_np(a_key), to_np(s_key), data["episode_index"].to_numpy(), task, frame


def _read_parquet(f: pathlib.Path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return pq.read_table(f)
    except (pa.ArrowException, OSError) as e:
        raise ValueError(f"{f}: cannot read this parquet file (truncated or not parquet): {e}") from e


def _jsonl(f: pathlib.Path) -> list[dict]:
    """The rows of a JSON-lines file; none when it does not exist."""
    return files.read_jsonl(f) if f.exists() else []


def _note_videos(info: dict, where: pathlib.Path) -> None:
    videos = [k for k, f in info.get("features", {}).items() if f.get("dtype") in ("video", "image")]
    if videos:
        warnings.warn(f"{where}: skipping image/video features {videos} (state-based training)", stacklevel=3)


def read_info(path: pathlib.Path) -> dict:
    """A LeRobot folder's meta/info.json; a missing, truncated or invalid file is named."""
    info_file = pathlib.Path(path) / "meta" / "info.json"
    if not info_file.exists():
        raise FileNotFoundError(f"{info_file}: missing; not a LeRobot dataset folder")
    return files.read_json(info_file)


def robot_type(spec: str | pathlib.Path) -> str | None:
    """The robot type a dataset records (LeRobot's info.json "robot_type"); None for formats that
    name none (HDF5, CALVIN)."""
    fmt, path = split_spec(spec)
    return read_info(path).get("robot_type") if fmt == "lerobot" else None


def read_lerobot_any(path: pathlib.Path, keys: KeyMap = KeyMap()) -> list[Episode]:
    info = read_info(path)
    version = str(info.get("codebase_version", ""))
    _note_videos(info, path)
    if version.startswith("v3"):
        tasks = _read_parquet(path / "meta" / "tasks.parquet").to_pydict()
        text_col = next((c for c in ("task", "__index_level_0__") if c in tasks), None)  # lerobot: the pandas index
        if text_col is None:
            raise ValueError(f"{path / 'meta' / 'tasks.parquet'}: no task strings; columns are {sorted(tasks)}")
        task_text = dict(zip(tasks["task_index"], tasks[text_col]))
        files = sorted((path / "data").glob("chunk-*/file-*.parquet"))
        meta_files = sorted((path / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        meta = {}
        if meta_files:
            import pyarrow as pa

            tables = [_read_parquet(f) for f in meta_files]
            cols = ("episode_index", "tasks", "success", "suite_task_index")
            # Files of one dataset may differ in their stats columns (lerobot appends its own).
            m = pa.concat_tables([t.select([c for c in cols if c in t.column_names]) for t in tables],
                                 promote_options="permissive").to_pydict()
            meta = {e: {k: m[k][i] for k in m} for i, e in enumerate(m["episode_index"])}
        ours = path / "meta" / "tapjax_episodes.parquet"  # what lerobot has no column for (tapjax.data.lerobot)
        if ours.exists():
            x = _read_parquet(ours).to_pydict()
            for i, e in enumerate(x["episode_index"]):
                meta.setdefault(e, {}).update(success=x["success"][i], suite_task_index=x["suite_task_index"][i])
                if "perturbed" in x:
                    meta[e]["perturbed"] = np.asarray(x["perturbed"][i], bool)
    elif version.startswith("v2"):
        task_text = {r["task_index"]: r["task"] for r in _jsonl(path / "meta" / "tasks.jsonl")}
        files = sorted((path / "data").glob("chunk-*/episode_*.parquet"))
        meta = {r["episode_index"]: r for r in _jsonl(path / "meta" / "episodes.jsonl")}
    else:
        raise ValueError(f"{path / 'meta' / 'info.json'}: codebase_version {version!r}; supported: v2.x, v3.x")
    if not files:
        raise ValueError(f"{path / 'data'}: no parquet files (an empty dataset)")
    actions, states, ep_index, task_index, frame = _frames([_read_parquet(f) for f in files], keys, path)
    out = []
    for e in dict.fromkeys(ep_index.tolist()):
        rows = np.nonzero(ep_index == e)[0]
        if frame is not None:
            rows = rows[np.argsort(frame[rows], kind="stable")]
        m = meta.get(e, {})
        text = task_text.get(int(task_index[rows[0]]))
        if text is None:
            text = (m.get("tasks") or [""])[0]
        pushed = m.get("perturbed")
        if pushed is not None and len(pushed) != len(rows):
            raise ValueError(f"{path / 'meta' / 'tapjax_episodes.parquet'}: episode {e} has {len(pushed)} perturbed "
                             f"flags but {len(rows)} frames")
        out.append(Episode(actions[rows], states[rows], str(text), bool(m.get("success", True)),
                           int(m.get("suite_task_index", task_index[rows[0]])), pushed))
    return out


# ---- robomimic / LIBERO HDF5 ----

def instruction_from_libero_name(name: str) -> str:
    """LIBERO's file names carry the instruction: "KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5" ->
    "turn on the stove" (the upper-case scene prefix and the "_demo" suffix dropped)."""
    stem = pathlib.Path(name).name.removesuffix(".hdf5").removesuffix("_demo")
    words = stem.split("_")
    while words and (words[0].isupper() or any(ch.isdigit() for ch in words[0])):
        words = words[1:]
    return " ".join(words)


def read_hdf5(path: pathlib.Path, keys: KeyMap = KeyMap()) -> list[Episode]:
    """A robomimic / LIBERO HDF5 file, or a folder of them (a LIBERO suite: one instruction per
    file, each file's episodes get that file's index as their task index)."""
    if path.is_dir():
        files = sorted(path.glob("*.hdf5"))
        if not files:
            raise ValueError(f"{path}: a folder without .hdf5 files")
        out = []
        for i, f in enumerate(files):
            out += [e._replace(task_index=i, instruction=e.instruction or instruction_from_libero_name(f.name))
                    for e in _read_hdf5_file(f, keys)]
        return out
    return _read_hdf5_file(path, keys)


def _read_hdf5_file(path: pathlib.Path, keys: KeyMap) -> list[Episode]:
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise ValueError(f"{path}: cannot read this HDF5 file (truncated or not HDF5): {e}") from e
    with f:
        if "data" not in f:
            raise ValueError(f"{path}: no 'data' group (robomimic / LIBERO layout: data/demo_N/...)")
        data = f["data"]
        instruction = ""
        if "problem_info" in data.attrs:
            instruction = json.loads(data.attrs["problem_info"]).get("language_instruction", "")
        demos = sorted(data.keys(), key=lambda k: int(k.split("_")[-1]) if k.split("_")[-1].isdigit() else k)
        if not demos:
            raise ValueError(f"{path}: data/ holds no demonstrations")
        out, skipped = [], set()
        for name in demos:
            g = data[name]
            a_key = keys.action or ("actions" if "actions" in g else "action")
            if a_key not in g:
                want = repr(a_key) if keys.action else "'actions' or 'action'"
                raise ValueError(f"{path}: data/{name} has no {want} dataset; it has {sorted(g.keys())} "
                                 f"(set KeyMap(action=...))")
            actions = np.asarray(g[a_key], np.float32)
            if "obs" in g:
                obs = g["obs"]
                names = list(keys.obs_keys) or sorted(k for k in obs.keys() if obs[k].ndim <= 2)
                skipped |= {k for k in obs.keys() if obs[k].ndim > 2}
                missing = [k for k in names if k not in obs]
                if missing:
                    raise ValueError(f"{path}: data/{name}/obs lacks {missing}; it has {sorted(obs.keys())}")
                parts = [np.asarray(obs[k], np.float32).reshape(len(actions), -1) for k in names]
                states = np.concatenate(parts, axis=1)
            elif "states" in g:
                states = np.asarray(g["states"], np.float32)
            else:
                raise ValueError(f"{path}: data/{name} has neither obs/ nor states")
            text = instruction or str(g.attrs.get("instruction", ""))
            out.append(Episode(actions, states, text))
        if skipped:
            warnings.warn(f"{path}: skipping image observations {sorted(skipped)} (state-based training)", stacklevel=2)
    return out


# ---- CALVIN ----

def read_calvin(path: pathlib.Path, keys: KeyMap = KeyMap()) -> list[Episode]:
    """Language-annotated windows (lang_annotations/auto_lang_ann.npy) when present, else the
    episodes of ep_start_end_ids.npy without instructions. Actions: `rel_actions` (7); state:
    robot_obs (15) + scene_obs (24)."""
    a_key = keys.action or "rel_actions"
    ann_file = path / "lang_annotations" / "auto_lang_ann.npy"
    if ann_file.exists():
        ann = np.load(ann_file, allow_pickle=True).item()
        windows = [(int(s), int(e), str(t)) for (s, e), t in zip(ann["info"]["indx"], ann["language"]["ann"])]
    elif (path / "ep_start_end_ids.npy").exists():
        windows = [(int(s), int(e), "") for s, e in np.load(path / "ep_start_end_ids.npy")]
    else:
        raise ValueError(f"{path}: neither lang_annotations/auto_lang_ann.npy nor ep_start_end_ids.npy (not CALVIN)")
    out = []
    for start, end, text in windows:
        acts, states = [], []
        for i in range(start, end + 1):  # CALVIN's end index is inclusive
            f = path / f"episode_{i:07d}.npz"
            if not f.exists():
                raise FileNotFoundError(f"{f}: frame {i} of the window [{start}, {end}] is missing")
            try:
                frame = np.load(f)
                missing = [k for k in (a_key, "robot_obs", "scene_obs") if k not in frame.files]
            except (OSError, ValueError, EOFError) as e:
                raise ValueError(f"{f}: cannot read this npz frame (truncated?): {e}") from e
            if missing:
                raise ValueError(f"{f}: missing {missing}; the frame has {sorted(frame.files)}")
            acts.append(np.asarray(frame[a_key], np.float32))
            states.append(np.concatenate([frame["robot_obs"], frame["scene_obs"]]).astype(np.float32))
        out.append(Episode(np.stack(acts), np.stack(states), text))
    return out

