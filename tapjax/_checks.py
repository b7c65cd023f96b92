"""Argument checks for the public boundary: each failure is a ValueError naming the argument.

Shape and dtype checks work on tracers too (shapes are static). Value checks (NaN, ranges) run only
on concrete arrays; inside jit the documented NaN rules apply instead.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np


def is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def check_array(
    name: str,
    x,
    *,
    shape: Sequence[int | None] | None = None,
    ndim: int | None = None,
    kind: str = "float",
    finite: bool = False,
) -> None:
    """Checks rank, shape (None matches any size), dtype kind ('float' or 'int') and finiteness.

    Args:
      name: the argument's name, used in the message.
      x: the array.
      shape: the expected shape; None entries are free. Implies ndim.
      ndim: the expected rank when shape is not given.
      kind: "float" (any floating dtype) or "int" (any integer dtype).
      finite: if True and x is concrete, every entry must be finite.
    """
    if not hasattr(x, "shape") or not hasattr(x, "dtype"):
        raise ValueError(f"{name}: expected an array, got {type(x).__name__}")
    if shape is not None:
        ndim = len(shape)
    if ndim is not None and x.ndim != ndim:
        want = ("(" + ", ".join("?" if s is None else str(s) for s in shape) + ")" if shape is not None
                else f"rank {ndim}")
        raise ValueError(f"{name}: expected shape {want} (rank {ndim}), got shape {tuple(x.shape)}")
    if shape is not None:
        for axis, (want, got) in enumerate(zip(shape, x.shape)):
            if want is not None and want != got:
                pretty = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
                raise ValueError(
                    f"{name}: expected shape {pretty}, got {tuple(x.shape)} (axis {axis}: {got} != {want})"
                )
    if kind == "float" and not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(f"{name}: expected a floating dtype, got {x.dtype}")
    if kind == "int" and not jnp.issubdtype(x.dtype, jnp.integer):
        raise ValueError(f"{name}: expected an integer dtype, got {x.dtype}")
    if finite and is_concrete(x):
        bad = ~np.isfinite(np.asarray(x))
        if bad.any():
            first = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(f"{name}: contains {int(bad.sum())} non-finite value(s) (NaN/inf), first at index {first}")


def check_int(name: str, v, *, minimum: int) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {v!r}")


def check_threshold(name: str, v, shape: tuple[int, ...] = ()) -> None:
    """A selection threshold: a scalar or an array of `shape`, finite and >= 0 (values checked when
    concrete)."""
    if not hasattr(v, "shape"):
        v = np.asarray(v)
    if v.ndim and tuple(v.shape) != tuple(shape):
        raise ValueError(f"{name}: expected a scalar or shape {tuple(shape)}, got shape {tuple(v.shape)}")
    if isinstance(v, jax.core.Tracer):
        return
    arr = np.asarray(v)
    if arr.dtype == bool or not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{name}: expected a number, got {v!r}")
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        bad = arr.reshape(-1)[np.argmax(~np.isfinite(arr.reshape(-1)) | (arr.reshape(-1) < 0))]
        raise ValueError(f"{name}: expected finite numbers >= 0, got {float(bad)!r}")


def check_dims(name: str, dims: Sequence[int], size: int) -> tuple[int, ...]:
    """Normalises possibly negative dimension indices into [0, size)."""
    out = []
    for d in dims:
        if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or not -size <= d < size:
            raise ValueError(f"{name}: expected indices in [-{size}, {size}), got {tuple(dims)!r}")
        out.append(int(d) % size)
    return tuple(out)


def check_key(name: str, key, shape: tuple[int, ...] = ()) -> None:
    """A PRNG key: one `jax.random.key(...)` (or a legacy `PRNGKey`, uint32 (2,)) for shape (), or a
    batch of them of `shape` (e.g. (B,) from `jax.random.split`). Works on tracers (shapes only)."""
    want = ("one jax.random.key(...)" if shape == ()
            else f"a batch of {shape[0]} keys (jax.random.split(key, {shape[0]}))")
    dtype = getattr(key, "dtype", None)
    if dtype is None:
        raise ValueError(f"{name}: expected {want}, got {type(key).__name__} {key!r}")
    if jnp.issubdtype(dtype, jax.dtypes.prng_key):
        got = tuple(key.shape)
    elif dtype == jnp.uint32 and key.ndim >= 1 and key.shape[-1] == 2:  # legacy raw keys
        got = tuple(key.shape[:-1])
    else:
        raise ValueError(f"{name}: expected {want}, got an array of dtype {dtype} and shape {tuple(key.shape)}")
    if got != tuple(shape):
        what = "one key" if got == () else f"keys of shape {got}"
        raise ValueError(f"{name}: expected {want}, got {what}")


@functools.lru_cache(maxsize=None)
def device_memory_bytes() -> int | None:
    """The default device's memory: the allocator's limit on an accelerator, the machine's RAM on
    a CPU; None when unknown."""
    dev = jax.devices()[0]
    stats = dev.memory_stats() if hasattr(dev, "memory_stats") else None
    if stats and stats.get("bytes_limit"):
        return int(stats["bytes_limit"])
    try:
        import os

        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(what: str, nbytes: float, sizes: str) -> None:
    """Refuses, before allocating, work whose estimated `nbytes` exceed the device's memory,
    naming the sizes that ask for it (a raw out-of-memory error names neither)."""
    limit = device_memory_bytes()
    if limit is not None and nbytes > limit:
        raise ValueError(f"{what}: {sizes} needs about {nbytes / 2**30:.1f} GiB, more than the device's "
                         f"{limit / 2**30:.1f} GiB; use smaller counts or split the work")


def is_out_of_memory(e: BaseException) -> bool:
    """An XLA allocation failure (the runtime's RESOURCE_EXHAUSTED / "Out of memory")."""
    text = str(e)
    return "RESOURCE_EXHAUSTED" in text or "Out of memory" in text or "out of memory" in text


@contextlib.contextmanager
def sizes_on_out_of_memory(what: str, sizes: str):
    """Re-raises XLA's out-of-memory error inside the block as a MemoryError naming `sizes` (one
    already named passes through unchanged)."""
    try:
        yield
    except Exception as e:
        if is_out_of_memory(e) and not isinstance(e, MemoryError):
            raise out_of_memory(what, sizes, e) from e
        raise


def out_of_memory(what: str, sizes: str, e: BaseException) -> MemoryError:
    """The error to raise (from e) when XLA ran out of memory: it names the sizes that asked for it."""
    return MemoryError(f"{what}: out of device memory with {sizes}; use smaller counts or split the work "
                       f"(XLA: {str(e).splitlines()[0][:200]})")
