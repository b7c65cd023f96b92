"""The MJX tabletop suite: a CALVIN-like multi-task scene with language instructions.

    env = tapjax.envs.make("tabletop")         # one task an episode
    env = tapjax.envs.make("tabletop-chain")   # five-task chains from the fixed evaluation set
"""

from __future__ import annotations

import dataclasses

from tapjax.envs.tabletop import State, Tabletop, TabletopChain, TabletopConfig
from tapjax.envs.tasks import TASKS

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
