"""tapjax.files: a file is replaced whole or not at all, whatever happens while it is written."""

import hashlib
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from tapjax import files


def test_write_text_replaces_the_file_whole_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "new" / "result.json"  # the folder is made
    files.write_text(path, "old")
    assert files.write_text(path, "new") == path
    assert path.read_text() == "new"
    assert sorted(p.name for p in path.parent.iterdir()) == ["result.json"]


def test_an_error_mid_write_keeps_the_previous_file_and_removes_the_temporary(tmp_path):
    path = tmp_path / "result.md"
    path.write_text("the previous result\n")
    with pytest.raises(RuntimeError, match="disk full"):
        with files.replacing(path) as tmp:
            tmp.write_text("half of a new res")
            raise RuntimeError("disk full")
    assert path.read_text() == "the previous result\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.md"]


def test_a_process_killed_mid_write_leaves_the_previous_file(tmp_path):
    path = tmp_path / "training.json"
    path.write_text('{"stages": {"vae": 1}}')
    child = textwrap.dedent(f"""
        import os, signal
        from tapjax import files
        with files.replacing({str(path)!r}) as tmp:
            tmp.write_text('{{"stages": {{"va')
            os.kill(os.getpid(), signal.SIGKILL)
    """)
    r = subprocess.run([sys.executable, "-c", child], env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert r.returncode == -9
    assert path.read_text() == '{"stages": {"vae": 1}}'
    left = [p.name for p in tmp_path.iterdir() if p.name != "training.json"]
    assert len(left) == 1 and left[0].startswith(".training.json.") and left[0].endswith(".tmp.json")
    files.write_text(path, "{}")  # the next write of the target removes the dead writer's temporary
    assert sorted(p.name for p in tmp_path.iterdir()) == ["training.json"]


def test_a_write_keeps_the_temporaries_of_writers_still_running(tmp_path):
    path = tmp_path / "log.md"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".log.md.{dead.pid}.1.tmp.md"
    running = tmp_path / f".log.md.{os.getppid()}.1.tmp.md"  # the process that started pytest
    other = tmp_path / f".log.mdx.{dead.pid}.1.tmp.mdx"  # another target's
    for p in (stale, running, other):
        p.write_text("partial")
    files.write_text(path, "done")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([running.name, other.name, "log.md"])


def test_the_temporary_keeps_the_suffix_so_format_picking_writers_write_the_target(tmp_path):
    path = tmp_path / "table.npz"
    name = files.temporary_name(path).name
    assert name.startswith(f".table.npz.{os.getpid()}.") and name.endswith(".tmp.npz")
    with files.replacing(path) as tmp:
        np.savez(tmp, x=np.arange(3))  # np.savez appends ".npz" to any name not ending in it
    with np.load(path) as z:
        np.testing.assert_array_equal(z["x"], [0, 1, 2])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["table.npz"]


def test_plots_and_gifs_written_through_a_temporary_keep_their_format(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tapjax.envs import render

    fig, ax = plt.subplots()
    ax.plot([0, 1])
    with files.replacing(tmp_path / "plot.png") as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    assert (tmp_path / "plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    frames = [np.full((8, 8, 3), v, np.uint8) for v in (0, 255)]
    render.save_video(frames, tmp_path / "clip.gif")
    assert (tmp_path / "clip.gif").read_bytes()[:6] == b"GIF89a"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.gif", "plot.png"]


def test_sha256_is_the_standard_digest_of_the_bytes(tmp_path):
    (tmp_path / "f").write_bytes(b"abc" * (1 << 19))  # 1.5 MiB: more than one 1 MiB block
    assert files.sha256(tmp_path / "f") == hashlib.sha256(b"abc" * (1 << 19)).hexdigest()
    (tmp_path / "g").write_bytes(b"abc")  # the NIST test vector
    assert files.sha256(tmp_path / "g") == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"


def test_a_writer_that_writes_nothing_is_an_error_naming_the_target(tmp_path):
    path = tmp_path / "plot.png"
    path.write_bytes(b"old png")
    with pytest.raises(FileNotFoundError, match="plot.png: the writer left no file"):
        with files.replacing(path):
            pass
    assert path.read_bytes() == b"old png"
