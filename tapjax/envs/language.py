"""Instructions: training paraphrases and held-out evaluation paraphrases per task, and a tokenizer.

The vocabulary is every word of every template (both splits), so held-out paraphrases tokenise
without unknown words; id 0 is padding, id 1 an unknown word.
"""

from __future__ import annotations

import functools

import numpy as np

from tapjax.envs.tasks import TASKS

MAX_TOKENS = 16
PAD, UNK = 0, 1

_BLOCK = {
    "lift": (["lift the {c} block", "pick up the {c} block"], ["grasp the {c} block and raise it"]),
    "push_left": (["push the {c} block to the left", "slide the {c} block left"], ["move the {c} block leftwards"]),
    "push_right": (["push the {c} block to the right", "slide the {c} block right"],
                   ["move the {c} block rightwards"]),
    "place": (["put the {c} block in the drawer", "place the {c} block into the drawer"],
              ["store the {c} block inside the drawer"]),
}
_FIXED = {
    "open_drawer": (["open the drawer", "pull the drawer open"], ["slide the drawer out"]),
    "close_drawer": (["close the drawer", "push the drawer shut"], ["slide the drawer in"]),
    "move_slider_left": (["move the slider to the left", "slide the door left"], ["push the sliding door leftwards"]),
    "move_slider_right": (["move the slider to the right", "slide the door right"],
                          ["push the sliding door rightwards"]),
    "turn_on_led": (["turn on the led", "press the button to switch the led on"], ["light up the led"]),
    "turn_off_led": (["turn off the led", "press the button to switch the led off"], ["make the led go dark"]),
    "turn_on_light": (["turn on the light", "flip the switch to turn the light on"], ["switch the lamp on"]),
    "turn_off_light": (["turn off the light", "flip the switch to turn the light off"], ["switch the lamp off"]),
    "stack_red_block_on_blue": (["stack the red block on the blue block", "put the red block on top of the blue one"],
                                ["place the red block onto the blue block"]),
}


def _templates(task: str) -> tuple[list[str], list[str]]:
    if task in _FIXED:
        return _FIXED[task]
    kind, color = task.split("_")[0], task.split("_")[1]
    key = {"lift": "lift", "place": "place"}.get(kind) or ("push_left" if task.endswith("left") else "push_right")
    train, held = _BLOCK[key]
    return [t.format(c=color) for t in train], [t.format(c=color) for t in held]


INSTRUCTIONS: dict[str, tuple[list[str], list[str]]] = {t: _templates(t) for t in TASKS}


@functools.lru_cache(maxsize=1)
def vocabulary() -> dict[str, int]:
    words = sorted({w for tr, ev in INSTRUCTIONS.values() for s in tr + ev for w in s.split()})
    return {"<pad>": PAD, "<unk>": UNK, **{w: i + 2 for i, w in enumerate(words)}}


def tokenize(text: str, max_len: int = MAX_TOKENS) -> np.ndarray:
    """Lower-cased whitespace words -> (max_len,) int32 ids, padded with 0; raises if too long."""
    vocab = vocabulary()
    ids = [vocab.get(w, UNK) for w in text.lower().split()]
    if len(ids) > max_len:
        raise ValueError(f"text: {len(ids)} words exceed max_len={max_len}: {text!r}")
    return np.array(ids + [PAD] * (max_len - len(ids)), np.int32)


def token_table(split: str) -> tuple[np.ndarray, np.ndarray]:
    """All paraphrases of one split as a table: tokens (T, P, MAX_TOKENS) and counts (T,).

    Rows with fewer than P paraphrases repeat their last one.
    """
    if split not in ("train", "eval"):
        raise ValueError(f"split: expected 'train' or 'eval', got {split!r}")
    lists = [INSTRUCTIONS[t][0 if split == "train" else 1] for t in TASKS]
    p = max(len(x) for x in lists)
    table = np.stack([np.stack([tokenize(x[min(i, len(x) - 1)]) for i in range(p)]) for x in lists])
    return table, np.array([len(x) for x in lists], np.int32)
