"""LeRobot both ways. The layout that tapjax writes, pinned with the pyarrow / pandas reads that
lerobot itself makes (always run); and a round trip through the real `lerobot` package (open, read
the task strings, append with `LeRobotDataset.resume`, read back with tapjax), run when lerobot is
installed (it pulls torch, so it is no test dependency of CI). Checked with lerobot 0.6.1 on Python
3.12 (torch 2.11): both tests pass; lerobot appends in new files of its own beside ours."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from tapjax.data import Episode, read_episodes, write_lerobot

STATS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
FEATURES = ("action", "observation.state", "timestamp", "frame_index", "episode_index", "index", "task_index")


@pytest.fixture()
def dataset(tmp_path):
    rng = np.random.default_rng(0)
    texts = ["lift the red block", "open the drawer", "lift the red block"]
    eps = [Episode(rng.normal(size=(n, 7)).astype(np.float32), rng.normal(size=(n, 63)).astype(np.float32), t,
                   bool(i % 2), i) for i, (n, t) in enumerate(zip([5, 8, 3], texts))]
    return write_lerobot(tmp_path / "ds", eps, fps=50.0), eps


def test_the_layout_reads_as_lerobot_reads_it(dataset):
    pd = pytest.importorskip("pandas", reason="pandas (the test extra) mirrors lerobot's pd.read_parquet")
    path, eps = dataset
    tasks = pd.read_parquet(path / "meta/tasks.parquet")  # lerobot: load_tasks
    assert tasks.index.name == "task" and all(isinstance(t, str) for t in tasks.index)
    assert int(tasks.loc["open the drawer"].task_index) == 1  # lerobot: get_task_index
    episodes = pd.read_parquet(path / "meta/episodes/chunk-000/file-000.parquet")
    for col in ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
                "dataset_to_index", "meta/episodes/chunk_index", "meta/episodes/file_index"):
        assert col in episodes.columns, col
    stats_columns = {c for c in episodes.columns if c.startswith("stats/")}
    assert stats_columns == {f"stats/{f}/{k}" for f in FEATURES for k in STATS}
    assert list(episodes["dataset_to_index"]) == [5, 13, 16] and list(episodes["tasks"].iloc[1]) == ["open the drawer"]
    stats = json.loads((path / "meta/stats.json").read_text())
    assert set(stats) == set(FEATURES) and all(set(v) == STATS for v in stats.values())
    assert np.asarray(stats["action"]["mean"]).shape == (7,) and stats["timestamp"]["count"] == [16]
    acts = np.concatenate([e.actions for e in eps])
    np.testing.assert_allclose(stats["action"]["mean"], acts.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats["action"]["std"], acts.std(0), rtol=1e-5, atol=1e-6)
    info = json.loads((path / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_frames"] == 16 and info["total_episodes"] == 3
    assert {"data_files_size_in_mb", "video_files_size_in_mb", "chunks_size", "data_path"} <= set(info)
    data = pq.read_table(path / "data/chunk-000/file-000.parquet")
    at = data.schema.field("action").type
    assert isinstance(at, __import__("pyarrow").FixedSizeListType)
    assert at.list_size == 7 and str(at.value_type) == "float"
    assert str(data.schema.field("timestamp").type) == "float" and str(data.schema.field("index").type) == "int64"
    back = read_episodes(f"lerobot:{path}")
    assert [(b.instruction, b.success, b.task_index) for b in back] == [(e.instruction, e.success, e.task_index)
                                                                        for e in eps]


def test_real_lerobot_reads_task_strings_and_appends(dataset):
    lerobot_dataset = pytest.importorskip(
        "lerobot.datasets.lerobot_dataset",
        reason="lerobot is not installed (it pulls torch; lerobot 0.6.1 needs Python >= 3.12 and torch < 2.12): "
               "`pip install 'lerobot[dataset]==0.6.1'` in such an environment to run the interoperability test")
    path, eps = dataset
    ds = lerobot_dataset.LeRobotDataset("local/tapjax", root=path)
    assert len(ds) == 16 and ds[0]["task"] == "lift the red block" and ds[6]["task"] == "open the drawer"
    np.testing.assert_allclose(np.asarray(ds[6]["action"]), eps[1].actions[1], rtol=0, atol=0)
    more = lerobot_dataset.LeRobotDataset.resume("local/tapjax", root=path)
    for t in range(4):
        more.add_frame({"action": np.full(7, t, np.float32), "observation.state": np.zeros(63, np.float32),
                        "task": "close the drawer"})
    more.save_episode()
    more.finalize()
    back = read_episodes(f"lerobot:{path}")
    assert len(back) == 4 and back[-1].instruction == "close the drawer" and len(back[-1].actions) == 4
    again = lerobot_dataset.LeRobotDataset("local/tapjax", root=path)
    assert len(again) == 20 and again[19]["task"] == "close the drawer"
