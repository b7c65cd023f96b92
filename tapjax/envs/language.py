"""Instructions: training paraphrases and held-out evaluation paraphrases per task.

Models read an instruction as its sentence embedding (`tapjax.language`): the vectors of every
instruction here are shipped in the package's table (`python -m tapjax.envs.language
--write-table` regenerates it), so a held-out paraphrase is a new sentence, not unknown words.
"""

from __future__ import annotations

import pathlib

import numpy as np

from tapjax.envs.tasks import TASKS
from tapjax.language import DEFAULT_ENCODER, embed, normalize, table_path

# Per task: training paraphrases (the demonstrations' instructions, drawn uniformly per episode)
# and one held-out paraphrase that no demonstration uses (the evaluation chains' instructions).
# Eight varied training phrasings per task, as CALVIN has many annotations per task, so that a
# policy conditioned on sentence embeddings learns what the instruction means, not one sentence.
_BLOCK = {
    "lift": (["lift the {c} block", "pick up the {c} block", "raise the {c} block", "pick the {c} block up",
              "grab the {c} block and lift it", "take the {c} block off the table", "lift up the {c} cube",
              "hold the {c} block up in the air"],
             ["grasp the {c} block and raise it"]),
    "push_left": (["push the {c} block to the left", "slide the {c} block left", "shove the {c} block to the left",
                   "nudge the {c} block left", "move the {c} block to the left", "push the {c} cube over to the left",
                   "slide the {c} block to the left side", "move the {c} block left"],
                  ["move the {c} block leftwards"]),
    "push_right": (["push the {c} block to the right", "slide the {c} block right", "shove the {c} block to the right",
                    "nudge the {c} block right", "move the {c} block to the right",
                    "push the {c} cube over to the right", "slide the {c} block to the right side",
                    "move the {c} block right"],
                   ["move the {c} block rightwards"]),
    "place": (["put the {c} block in the drawer", "place the {c} block into the drawer", "drop the {c} block in the drawer",
               "put the {c} cube into the drawer", "move the {c} block into the drawer",
               "place the {c} block in the open drawer", "pick up the {c} block and put it in the drawer",
               "set the {c} block down in the drawer"],
              ["store the {c} block inside the drawer"]),
}
_FIXED = {
    "open_drawer": (["open the drawer", "pull the drawer open", "pull out the drawer", "open the drawer up",
                     "pull the drawer towards you", "grab the handle and open the drawer", "draw the drawer out",
                     "pull on the drawer handle"],
                    ["slide the drawer out"]),
    "close_drawer": (["close the drawer", "push the drawer shut", "push the drawer closed", "shut the drawer tight",
                      "push the drawer back", "close the drawer up", "grab the handle and close the drawer",
                      "push on the drawer handle"],
                     ["slide the drawer in"]),
    "move_slider_left": (["move the slider to the left", "slide the door left", "push the slider to the left",
                          "slide the sliding door to the left", "move the door to the left side",
                          "open the sliding door to the left", "shift the slider left", "pull the slider to the left"],
                         ["push the sliding door leftwards"]),
    "move_slider_right": (["move the slider to the right", "slide the door right", "push the slider to the right",
                           "slide the sliding door to the right", "move the door to the right side",
                           "close the sliding door to the right", "shift the slider right",
                           "pull the slider to the right"],
                          ["push the sliding door rightwards"]),
    "turn_on_led": (["turn on the led", "press the button to switch the led on", "switch on the led",
                     "press the button to turn the led on", "activate the led", "turn the led on",
                     "push the button so the led comes on", "power on the led"],
                    ["light up the led"]),
    "turn_off_led": (["turn off the led", "press the button to switch the led off", "switch off the led",
                      "press the button to turn the led off", "deactivate the led", "turn the led off",
                      "push the button so the led goes out", "power off the led"],
                     ["make the led go dark"]),
    "turn_on_light": (["turn on the light", "flip the switch to turn the light on", "switch on the light",
                       "push the lever to turn on the light", "turn the light on", "flip the lever to switch the light on",
                       "move the switch to light the bulb", "power on the light"],
                      ["switch the lamp on"]),
    "turn_off_light": (["turn off the light", "flip the switch to turn the light off", "switch off the light",
                        "push the lever to turn off the light", "turn the light off",
                        "flip the lever to switch the light off", "move the switch to put out the bulb",
                        "power off the light"],
                       ["switch the lamp off"]),
    "stack_red_block_on_blue": (["stack the red block on the blue block", "put the red block on top of the blue one",
                                 "place the red cube on the blue cube", "stack red on blue",
                                 "set the red block on top of the blue block", "pick up the red block and stack it on the blue one",
                                 "lay the red block on the blue block", "build a tower with the red block on the blue block"],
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
SPLITS = ("train", "eval")
MAX_PARAPHRASES = max(len(x) for tr, ev in INSTRUCTIONS.values() for x in (tr, ev))


def all_instructions() -> list[str]:
    """Every instruction of the suite, both splits, task by task."""
    return [t for tr, ev in INSTRUCTIONS.values() for t in tr + ev]


def paraphrases(split: str) -> list[list[str]]:
    """The instructions of one split, per task (in task order)."""
    if split not in SPLITS:
        raise ValueError(f"split: expected 'train' or 'eval', got {split!r}")
    return [INSTRUCTIONS[t][SPLITS.index(split)] for t in TASKS]


def instruction_text(task: int, split: str, paraphrase: int) -> str:
    return paraphrases(split)[task][paraphrase]


def embedding_table(split: str, encoder: str = DEFAULT_ENCODER) -> tuple[np.ndarray, np.ndarray]:
    """All paraphrases of one split, embedded: vectors (T, P, E) and counts (T,), from the shipped table.

    Rows with fewer than P paraphrases repeat their last one.
    """
    lists = paraphrases(split)
    p = max(len(x) for x in lists)
    flat = [x[min(i, len(x) - 1)] for x in lists for i in range(p)]
    vectors = embed(flat, encoder, use_model=False).reshape(len(lists), p, -1)
    return vectors, np.array([len(x) for x in lists], np.int32)


def write_table(encoder: str = DEFAULT_ENCODER) -> pathlib.Path:
    """Embeds every suite instruction with the encoder and writes the shipped table (atomically)."""
    from tapjax.language import minilm

    texts = sorted({normalize(t) for t in all_instructions()})
    vectors = minilm.default_encoder()(texts)
    path = table_path(encoder)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, texts=np.array(texts), vectors=vectors.astype(np.float32))
    tmp.replace(path)
    return path


if __name__ == "__main__":
    import sys

    if sys.argv[1:] != ["--write-table"]:
        raise SystemExit("usage: python -m tapjax.envs.language --write-table")
    print(f"wrote {write_table()}")
