"""Files written whole (a temporary file beside the target, then one atomic rename), and their digests.

    with replacing("results/main_table.png") as tmp:   # tmp: ".main_table.png.<pid>.tmp.png"
        fig.savefig(tmp)                               # any writer that takes a path
    write_text("results/main_table.json", text)        # the common case

A reader sees the old file or the new one, never a half-written one: a crash, a kill or an
exception while writing leaves the previous file as it was (and, on an exception, no temporary
file). The temporary file keeps the target's suffix, so writers that pick a format by extension
(`np.savez` appends `.npz` to any other name; matplotlib's `savefig`) write the right one; it is
named after the process, so two processes writing one target do not share a temporary file, and
the last rename wins whole.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import pathlib
from collections.abc import Iterator


def temporary_name(path: str | os.PathLike) -> pathlib.Path:
    """The temporary file beside `path` that `replacing` writes: `.<name>.<pid>.tmp<suffix>`."""
    path = pathlib.Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}.tmp{path.suffix}")


@contextlib.contextmanager
def replacing(path: str | os.PathLike) -> Iterator[pathlib.Path]:
    """Yields a temporary path to write; on leaving the block it is renamed onto `path` (whose folder
    is created). If the block raises, the temporary file is removed and `path` is left untouched."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(path)
    try:
        yield tmp
        if not tmp.exists():
            raise FileNotFoundError(f"{path}: the writer left no file at {tmp}")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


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
