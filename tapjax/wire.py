"""msgpack with NumPy arrays, in openpi's wire format, for the policy client and the TapSampling server.

An array travels as {b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str, b"shape": shape};
a NumPy scalar as {b"__npgeneric__": True, b"data": value, b"dtype": dtype.str}. Object, void and
complex dtypes are refused.
"""

from __future__ import annotations

import functools
from typing import Any

import msgpack
import numpy as np


def _pack(obj):
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in ("V", "O", "c"):
        raise ValueError(f"wire: unsupported dtype {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    if hasattr(obj, "__array__"):  # jax arrays
        return _pack(np.asarray(obj))
    return obj


def _unpack(obj):
    if b"__ndarray__" in obj:
        return np.frombuffer(obj[b"data"], dtype=np.dtype(obj[b"dtype"])).reshape(obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


packb = functools.partial(msgpack.packb, default=_pack)


def unpackb(data: bytes) -> Any:
    """Bytes -> the message; raises ValueError for anything that is not such a msgpack message."""
    try:
        return msgpack.unpackb(data, object_hook=_unpack)
    except (msgpack.UnpackException, ValueError, TypeError, KeyError) as e:
        raise ValueError(f"wire: malformed message ({type(e).__name__}: {e})") from e
