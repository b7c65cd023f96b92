"""Files written whole (a temporary file beside the target, then one atomic rename), and their digests.

    with replacing("results/main_table.png") as tmp:   # tmp: ".main_table.png.<pid>.<tid>.tmp.png"
        fig.savefig(tmp)                               # any writer that takes a path
    write_text("results/main_table.json", text)        # the common case
    write_figure("results/main_table.png", fig)        # a matplotlib figure, closed after

A reader sees the old file or the new one, never a half-written one: a killed process, a crash or
an exception while writing leaves the previous file as it was (an exception also removes the
temporary file). The temporary file is flushed to disk before the rename and the folder after it,
so a machine that stops just after a write keeps the new file, not an empty one. The temporary
name keeps the target's suffix, so writers that pick a format by extension (`np.savez` appends
`.npz` to any other name; matplotlib's `savefig`; imageio) write the right one. It names the
process and thread, so two writers of one target never share a temporary file (the last rename
wins whole), and a later successful write of the target removes the temporaries that killed
processes left beside it.

Appended logs (a trainer's `metrics.jsonl`, gpu.sh's `log.txt`) and folders replaced as a whole
(`train.ship`'s set, a LeRobot dataset) are written their own way.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import pathlib
import threading
from collections.abc import Iterator


def temporary_name(path: str | os.PathLike) -> pathlib.Path:
    """The temporary file beside `path` that `replacing` writes: `.<name>.<pid>.<tid>.tmp<suffix>`."""
    path = pathlib.Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}.{threading.get_native_id()}.tmp{path.suffix}")


def _fsync(path: pathlib.Path, directory: bool = False) -> None:
    fd = os.open(path, os.O_RDONLY | (os.O_DIRECTORY if directory else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _remove_stale(path: pathlib.Path) -> None:
    """Removes the temporaries of `path` whose writing process no longer runs."""
    for p in path.parent.glob(f".{path.name}.*.tmp{path.suffix}"):
        pid = p.name[len(path.name) + 2:].split(".", 1)[0]
        if pid.isdigit() and not _alive(int(pid)):
            p.unlink(missing_ok=True)


@contextlib.contextmanager
def replacing(path: str | os.PathLike) -> Iterator[pathlib.Path]:
    """Yields a temporary path to write; on leaving the block it is renamed onto `path` (whose folder
    is created). If the block raises, the temporary file is removed and `path` is left untouched."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(path)
    try:
        yield tmp
        if not tmp.is_file():
            raise FileNotFoundError(f"{path}: the writer left no file at {tmp}")
        _fsync(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    try:  # the rename has happened; a file system that cannot sync a folder (EINVAL) loses nothing
        _fsync(path.parent, directory=True)
    except OSError:
        pass
    _remove_stale(path)


def sha256(path: str | os.PathLike) -> str:
    """The file's SHA-256 (hex), read in 1 MiB blocks: the digest that manifests and checkpoint
    integrity records store."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_text(path: str | os.PathLike, text: str) -> pathlib.Path:
    """Writes `text` to `path` whole (see the module docstring); returns the path."""
    path = pathlib.Path(path)
    with replacing(path) as tmp:
        tmp.write_text(text)
    return path


def write_figure(path: str | os.PathLike, fig, dpi: int = 110) -> pathlib.Path:
    """A matplotlib figure written whole as `path` (its format from the suffix), then closed."""
    import matplotlib.pyplot as plt

    try:
        with replacing(path) as tmp:
            fig.savefig(tmp, dpi=dpi)
    finally:
        plt.close(fig)
    return pathlib.Path(path)


def write_npz(path: str | os.PathLike, header: dict, arrays: dict) -> pathlib.Path:
    """Arrays and a JSON header in one .npz (the header under "__header__"), replaced whole."""
    import json

    import numpy as np

    path = pathlib.Path(path)
    with replacing(path) as tmp:
        np.savez(tmp, __header__=np.frombuffer(json.dumps(header).encode(), np.uint8), **arrays)
    return path


def read_npz(path: str | os.PathLike, what: str, missing_hint: str = "") -> tuple[dict, dict]:
    """(header, arrays) of a `write_npz` file; a missing or damaged file (a truncated zip, a missing
    member, bad JSON) is a FileNotFoundError / ValueError that names the path and `what` it is."""
    import json

    import numpy as np

    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such {what}{missing_hint}")
    try:
        with np.load(path, allow_pickle=False) as z:
            header = json.loads(bytes(z["__header__"]).decode())
            arrays = {k: z[k] for k in z.files if k != "__header__"}
    except Exception as e:
        raise ValueError(f"{path}: not a readable {what} ({type(e).__name__}: {e})") from e
    return header, arrays


def read_json(path: str | os.PathLike, kind: type = dict):
    """A JSON file's value; a truncated or invalid file, or a value not of `kind`, is named with its path."""
    path = pathlib.Path(path)
    try:
        value = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as e:  # json.JSONDecodeError is a ValueError
        raise ValueError(f"{path}: not valid JSON (truncated or damaged?): {e}") from e
    if not isinstance(value, kind):
        raise ValueError(f"{path}: expected a JSON {kind.__name__}, got {type(value).__name__}")
    return value


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """The rows of a JSON-lines file (blank lines skipped); a bad row is named with its path and line."""
    path = pathlib.Path(path)
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except ValueError as e:
            raise ValueError(f"{path}, line {i}: not valid JSON (truncated or damaged?): {e}") from e
    return rows
