"""Where a jitted call's device time goes: a `jax.profiler` trace of repeated calls, summarised.

    summary = device_profile.trace_calls(fn, *args, calls=20, log_dir=pathlib.Path("/tmp/prof"))

Method: `fn(*args)` is compiled and warmed up outside the trace, then called `calls` times inside
`jax.profiler.trace`, each followed by `block_until_ready`. The trace's XSpace (`*.xplane.pb`) is read
back with `jax.profiler.ProfileData`:
- on a GPU, the device planes' stream lines hold one event per kernel (the launches) and the line
  "XLA Ops" one event per HLO op executed; "XLA Modules" one per executable run (its device time);
- on a CPU, the XLA client threads' events stand for both (what this machine can check).
Returns, per call: wall ms, device (module) ms, kernel launches, busy ms (the kernels' summed
durations), and the `top` ops (and kernels) with the most time: name, count and ms per call, share.
"""

from __future__ import annotations

import collections
import pathlib
import tempfile
import time
from typing import Callable

import jax

_CPU_SKIP = ("ThreadpoolListener", "end: ", "ThunkExecutor", "SlinkyThreadPool")  # waits, not work


def _events(plane, want: Callable[[str], bool]):
    for line in plane.lines:
        if want(line.name):
            for e in line.events:
                yield e.name, e.duration_ns


def _top(events, calls: int, n: int = 10) -> list[dict]:
    ms, count = collections.Counter(), collections.Counter()
    for name, dur in events:
        ms[name] += dur / 1e6
        count[name] += 1
    total = sum(ms.values()) or 1.0
    return [{"name": k, "count_per_call": count[k] / calls, "ms_per_call": v / calls, "share": v / total}
            for k, v in ms.most_common(n)]


def summarise(xplane: pathlib.Path, calls: int, top: int = 40) -> dict:
    """The summary of a trace file of `calls` calls (see the module docstring)."""
    from jax.profiler import ProfileData

    if not pathlib.Path(xplane).is_file():
        raise FileNotFoundError(f"profile: no trace file at {xplane}")
    if calls < 1:
        raise ValueError(f"profile: calls must be >= 1, got {calls}")
    data = ProfileData.from_file(str(xplane))
    gpus = [p for p in data.planes if p.name.startswith("/device:GPU")]
    if gpus:
        kernels = [e for p in gpus for e in _events(p, lambda n: "Stream" in n)]
        ops = [e for p in gpus for e in _events(p, lambda n: n == "XLA Ops")]
        modules = [e for p in gpus for e in _events(p, lambda n: n == "XLA Modules")]
        platform = "gpu"
        lines = sorted({line.name for p in gpus for line in p.lines})
    else:
        host = [p for p in data.planes if p.name == "/host:CPU"]
        kernels = [e for p in host for e in _events(p, lambda n: n.startswith("tf_XLA"))
                   if not e[0].startswith(_CPU_SKIP)]
        ops, modules, platform = kernels, [], "cpu"
        lines = sorted({line.name for p in host for line in p.lines})
    if not kernels:
        raise ValueError(f"profile: the trace {xplane} holds no device events (a profiler that could not attach?)")
    return {
        "platform": platform,
        "calls": calls,
        "launches_per_call": len(kernels) / calls,
        "busy_ms_per_call": sum(d for _, d in kernels) / 1e6 / calls,
        "module_ms_per_call": sum(d for _, d in modules) / 1e6 / calls if modules else None,
        "ops_per_call": len(ops) / calls if ops else None,  # None: the trace has no "XLA Ops" line
        "top_ops": _top(ops, calls, top),
        "top_kernels": _top(kernels, calls, top),
        "lines": lines,  # the trace's line names on the device planes read
    }


def trace_calls(fn: Callable, *args, calls: int = 20, log_dir: pathlib.Path | None = None, top: int = 40) -> dict:
    """Traces `calls` calls of the jitted `fn(*args)` (after compile + 2 warm-ups) and summarises them;
    "wall_ms_per_call" is the traced calls' wall time (the profiler's own cost included)."""
    for _ in range(3):
        jax.block_until_ready(fn(*args))
    log_dir = pathlib.Path(log_dir or tempfile.mkdtemp(prefix="tapjax-profile-"))
    t0 = time.perf_counter()
    with jax.profiler.trace(str(log_dir)):
        for _ in range(calls):
            jax.block_until_ready(fn(*args))
    wall = (time.perf_counter() - t0) * 1e3 / calls
    found = sorted(log_dir.glob("plugins/profile/*/*.xplane.pb"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise FileNotFoundError(f"profile: jax.profiler wrote no .xplane.pb under {log_dir}")
    out = summarise(found[-1], calls, top)
    out["wall_ms_per_call"] = wall
    out["trace"] = str(found[-1])
    return out
