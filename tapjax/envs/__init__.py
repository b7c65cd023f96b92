"""The MJX tabletop suite: a CALVIN-like multi-task scene with language instructions.

    env = tapjax.envs.make("tabletop")         # one task an episode
    env = tapjax.envs.make("tabletop-chain")   # five-task chains from the fixed evaluation set
"""

from __future__ import annotations

import contextlib
import dataclasses
import io

# MJX prints "Failed to import warp" twice on import when the optional Warp backend is absent;
# physics "warp" says so itself when it is asked for (tapjax.envs.physics), so import it quietly.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401

from tapjax.envs.tabletop import State, Tabletop, TabletopChain, TabletopConfig  # noqa: E402
from tapjax.envs.tasks import TASKS  # noqa: E402

ENVS = ("tabletop", "tabletop-chain")


def make(name: str, **overrides):
    """An environment by name; keyword overrides set fields of its config (e.g. max_steps=150)."""
    fields = {f.name for f in dataclasses.fields(TabletopConfig)}
    bad = sorted(set(overrides) - fields)
    if bad:
        raise ValueError(f"make: unknown config field(s) {bad}; known: {sorted(fields)}")
    if name == "tabletop":
        return Tabletop(TabletopConfig(**overrides))
    if name == "tabletop-chain":
        return TabletopChain(TabletopConfig(**overrides))
    raise ValueError(f"make: unknown environment {name!r}; known: {', '.join(ENVS)}")


__all__ = ["ENVS", "State", "TASKS", "Tabletop", "TabletopChain", "TabletopConfig", "make"]
