"""Markdown tables, the one way the experiments' report (`eval.report`) and the model card
(`train.ship`) write their result tables.

    lines += tables.table(["arm", "avg len"], [["base", "1.91"], ["+ TapSampling", "1.94"]])
    # ['| arm | avg len |', '|---|---|', '| base | 1.91 |', '| + TapSampling | 1.94 |']
"""

from __future__ import annotations

from typing import Iterable, Sequence


def row(cells: Sequence) -> str:
    """One table row: `| a | b |`."""
    return "| " + " | ".join(str(c) for c in cells) + " |"


def table(header: Sequence, rows: Iterable[Sequence]) -> list[str]:
    """The header, its `|---|` rule and one line per row."""
    return [row(header), "|" + "---|" * len(header)] + [row(r) for r in rows]
