"""Dataset readers: small synthetic datasets in each layout read back exactly, and a trainer runs on one."""

import json
import subprocess
import sys
import warnings

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tapjax.data import Episode, write_lerobot
from tapjax.data.readers import KeyMap, detect_format, read_episodes

RNG = np.random.default_rng(0)
LENGTHS = (12, 15, 11)
TEXTS = ("open the drawer", "lift the red block", "open the drawer")


def _episodes(s_dim=9):
    return [Episode(RNG.normal(size=(n, 7)).astype(np.float32), RNG.normal(size=(n, s_dim)).astype(np.float32), t)
            for n, t in zip(LENGTHS, TEXTS)]


def _same(got, want):
    assert len(got) == len(want)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g.actions, w.actions)
        np.testing.assert_array_equal(g.states, w.states)
        assert g.instruction == w.instruction
        assert g.actions.dtype == np.float32 and g.states.dtype == np.float32


def _vec(x):
    return pa.FixedSizeListArray.from_arrays(pa.array(x.ravel()), x.shape[1])


def test_lerobot_v3_ours_and_with_openpi_column_names(tmp_path):
    eps = _episodes()
    write_lerobot(tmp_path / "ours", eps, fps=10.0)
    _same(read_episodes(f"lerobot:{tmp_path / 'ours'}"), eps)
    _same(read_episodes(tmp_path / "ours"), eps)  # detected
    # openpi-converted: columns `actions` and `state`, two data files, frames out of order in a file.
    root = tmp_path / "pi"
    (root / "meta").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    info = {"codebase_version": "v3.0", "fps": 10, "features": {"image": {"dtype": "video", "shape": [3, 8, 8]}}}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    pq.write_table(pa.table({"task": ["open the drawer", "lift the red block"], "task_index": [0, 1]}),
                   root / "meta" / "tasks.parquet")
    task_of = {"open the drawer": 0, "lift the red block": 1}
    for f, idx in enumerate(([0, 1], [2])):
        rows = [(e, t) for e in idx for t in range(LENGTHS[e])][::-1]
        acts = np.stack([eps[e].actions[t] for e, t in rows])
        sts = np.stack([eps[e].states[t] for e, t in rows])
        pq.write_table(pa.table({"actions": _vec(acts), "state": _vec(sts),
                                 "episode_index": [e for e, _ in rows], "frame_index": [t for _, t in rows],
                                 "task_index": [task_of[TEXTS[e]] for e, _ in rows]}),
                       root / "data" / "chunk-000" / f"file-{f:03d}.parquet")
    with pytest.warns(UserWarning, match="skipping image/video features"):
        got = read_episodes(f"lerobot:{root}", KeyMap(action="actions", state="state"))
    _same(sorted(got, key=lambda e: -len(e.actions)), sorted(eps, key=lambda e: -len(e.actions)))
    with pytest.raises(ValueError, match="column 'action' missing"):
        read_episodes(f"lerobot:{root}", KeyMap(action="action", state="state"))


def test_lerobot_v21_one_file_per_episode(tmp_path):
    eps = _episodes()
    root = tmp_path / "v21"
    (root / "meta").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v2.1", "fps": 10}))
    (root / "meta" / "tasks.jsonl").write_text("\n".join(json.dumps({"task_index": i, "task": t})
                                                         for i,
                                                         t in enumerate(["open the drawer", "lift the red block"])))
    (root / "meta" / "episodes.jsonl").write_text("\n".join(json.dumps({"episode_index": i, "tasks": [t], "length": n})
                                                            for i, (n, t) in enumerate(zip(LENGTHS, TEXTS))))
    for i, e in enumerate(eps):
        n = len(e.actions)
        pq.write_table(pa.table({"action": _vec(e.actions), "observation.state": _vec(e.states),
                                 "episode_index": [i] * n, "frame_index": list(range(n)),
                                 "task_index": [0 if e.instruction == "open the drawer" else 1] * n}),
                       root / "data" / "chunk-000" / f"episode_{i:06d}.parquet")
    _same(read_episodes(f"lerobot:{root}"), eps)
    rows = (root / "meta" / "episodes.jsonl").read_text().splitlines()
    (root / "meta" / "episodes.jsonl").write_text("\n".join(rows[:-1] + [rows[-1][:15]]))  # cut mid-write
    with pytest.raises(ValueError, match=rf"episodes.jsonl, line {len(rows)}: not valid JSON"):
        read_episodes(f"lerobot:{root}")


def test_robomimic_and_libero_hdf5(tmp_path):
    eps = _episodes(s_dim=7)
    f = tmp_path / "libero.hdf5"
    with h5py.File(f, "w") as h:
        data = h.create_group("data")
        data.attrs["problem_info"] = json.dumps({"language_instruction": "put the bowl on the plate"})
        for i, e in enumerate(eps):
            g = data.create_group(f"demo_{i}")
            g["actions"] = e.actions
            g["obs/ee_pos"] = e.states[:, :3]
            g["obs/joint_states"] = e.states[:, 3:]
            g["obs/agentview_rgb"] = np.zeros((len(e.actions), 4, 4, 3), np.uint8)
            g["states"] = np.zeros((len(e.actions), 30))
    want = [e._replace(instruction="put the bowl on the plate") for e in eps]
    assert detect_format(f) == "hdf5"
    with pytest.warns(UserWarning, match="agentview_rgb"):
        _same(read_episodes(f"hdf5:{f}"), want)
    got = read_episodes(f, KeyMap(obs_keys=("joint_states",)))
    np.testing.assert_array_equal(got[1].states, eps[1].states[:, 3:])


def test_a_libero_suite_folder_reads_as_one_dataset(tmp_path):
    """LIBERO ships a suite as a folder of *_demo.hdf5 files, one task each: the instruction comes
    from each file's problem_info (or, without one, from its name), the task index from the file."""
    eps = _episodes(s_dim=7)
    suite = tmp_path / "libero_10"
    suite.mkdir()
    names = ["KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5", "LIVING_ROOM_SCENE2_put_the_soup_in_the_basket_demo.hdf5"]
    for j, name in enumerate(names):
        with h5py.File(suite / name, "w") as h:
            data = h.create_group("data")
            if j == 0:
                data.attrs["problem_info"] = json.dumps({"language_instruction": "turn on the stove"})
            for i, e in enumerate(eps):
                g = data.create_group(f"demo_{i}")
                g["actions"] = e.actions
                g["obs/joint_states"] = e.states
    got = read_episodes(f"hdf5:{suite}")
    assert detect_format(suite) == "hdf5" and len(read_episodes(suite)) == len(got)  # no prefix needed
    assert len(got) == 2 * len(eps)
    assert {e.instruction for e in got[: len(eps)]} == {"turn on the stove"}
    assert {e.instruction for e in got[len(eps):]} == {"put the soup in the basket"}  # from the file name
    assert [e.task_index for e in got] == [0] * len(eps) + [1] * len(eps)
    np.testing.assert_array_equal(got[len(eps)].actions, eps[0].actions)


def test_calvin_frames_and_language_windows(tmp_path):
    root = tmp_path / "calvin"
    root.mkdir()
    n = 30
    rel = RNG.normal(size=(n, 7)).astype(np.float32)
    robot, scene = RNG.normal(size=(n, 15)), RNG.normal(size=(n, 24))
    for i in range(n):
        np.savez(root / f"episode_{100 + i:07d}.npz", rel_actions=rel[i], actions=rel[i] * 2, robot_obs=robot[i],
                 scene_obs=scene[i], rgb_static=np.zeros((4, 4, 3), np.uint8))
    np.save(root / "ep_start_end_ids.npy", np.array([[100, 114], [115, 129]]))
    assert detect_format(root) == "calvin"
    plain = read_episodes(f"calvin:{root}")
    assert [len(e.actions) for e in plain] == [15, 15] and plain[0].instruction == ""
    (root / "lang_annotations").mkdir()
    ann = {"info": {"indx": [(102, 111), (118, 129)]}, "language": {"ann": ["open the drawer", "lift the red block"],
                                                                    "task": ["open_drawer", "lift_red_block"]}}
    np.save(root / "lang_annotations" / "auto_lang_ann.npy", ann, allow_pickle=True)
    got = read_episodes(root)
    want = [Episode(rel[2:12], np.concatenate([robot, scene], 1)[2:12].astype(np.float32), "open the drawer"),
            Episode(rel[18:30], np.concatenate([robot, scene], 1)[18:30].astype(np.float32), "lift the red block")]
    _same(got, want)


def test_unknown_and_missing_datasets_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        read_episodes(f"lerobot:{tmp_path / 'nope'}")
    (tmp_path / "junk").mkdir()
    with pytest.raises(ValueError, match="cannot tell the format"):
        read_episodes(tmp_path / "junk")


@pytest.mark.slow
def test_the_vae_trainer_runs_on_a_lerobot_spec(tmp_path):
    """python -m train.vae tiny --data lerobot:PATH on a dataset from elsewhere (openpi column names)."""
    eps = [Episode(np.tanh(RNG.normal(size=(20, 7))).astype(np.float32), RNG.normal(size=(20, 5)).astype(np.float32),
                   "do something") for _ in range(6)]
    write_lerobot(tmp_path / "d", eps, fps=10.0)
    cmd = [sys.executable, "-m", "train.vae", "tiny", "--data", f"lerobot:{tmp_path / 'd'}", "--out",
           str(tmp_path / "vae"), "--optim.steps", "50", "--optim.eval-every", "50", "--optim.checkpoint-every", "50",
           "--optim.warmup-steps", "0"]
    with warnings.catch_warnings():
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads((tmp_path / "vae" / "summary.json").read_text())
    assert summary["train_chunks"] > 0 and np.isfinite(summary["val_recon_mse"])


def test_bad_datasets_name_the_file_and_field(tmp_path):
    eps = _episodes()
    write_lerobot(tmp_path / "v", eps, fps=10.0)
    info = json.loads((tmp_path / "v" / "meta" / "info.json").read_text())
    (tmp_path / "v" / "meta" / "info.json").write_text(json.dumps(dict(info, codebase_version="v1.6")))
    with pytest.raises(ValueError, match=r"codebase_version 'v1.6'"):
        read_episodes(f"lerobot:{tmp_path / 'v'}")
    (tmp_path / "v" / "meta" / "info.json").write_text(json.dumps(info)[:40])  # truncated mid-write
    with pytest.raises(ValueError, match=r"v/meta/info.json: not valid JSON"):
        read_episodes(f"lerobot:{tmp_path / 'v'}")
    write_lerobot(tmp_path / "t", eps, fps=10.0)
    (f,) = (tmp_path / "t" / "data").glob("chunk-*/file-*.parquet")
    f.write_bytes(f.read_bytes()[: len(f.read_bytes()) // 2])
    with pytest.raises(ValueError, match=r"file-000.parquet: cannot read this parquet file"):
        read_episodes(tmp_path / "t")
    h = tmp_path / "cut.hdf5"
    with h5py.File(h, "w") as g:
        g["data/demo_0/actions"] = np.zeros((50, 7))
        g["data/demo_0/obs/x"] = np.zeros((50, 3))
    h.write_bytes(h.read_bytes()[:300])
    with pytest.raises(ValueError, match="cut.hdf5: cannot read this HDF5 file"):
        read_episodes(h)
    with h5py.File(tmp_path / "nokey.hdf5", "w") as g:
        g["data/demo_0/act"] = np.zeros((5, 7))
        g["data/demo_0/obs/x"] = np.zeros((5, 3))
    with pytest.raises(ValueError, match=r"no 'actions' or 'action' dataset; it has \['act', 'obs'\]"):
        read_episodes(tmp_path / "nokey.hdf5")
    c = tmp_path / "calvin"
    c.mkdir()
    np.savez(c / "episode_0000000.npz", actions=np.zeros(7), robot_obs=np.zeros(15), scene_obs=np.zeros(24))
    np.save(c / "ep_start_end_ids.npy", np.array([[0, 0]]))
    with pytest.raises(ValueError, match=r"missing \['rel_actions'\]; the frame has"):
        read_episodes(f"calvin:{c}")
