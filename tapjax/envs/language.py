"""Instructions: training paraphrases and held-out evaluation paraphrases per task.

Models read an instruction as its sentence embedding (`tapjax.language`): the vectors of every
instruction here are shipped in the package's table (`python -m tapjax.envs.language
--write-table` regenerates it), so a held-out paraphrase is a new sentence, not unknown words.
"""

from __future__ import annotations

import pathlib

import numpy as np

from tapjax import files
from tapjax.envs.tasks import REGISTRY, TASKS
from tapjax.language import DEFAULT_ENCODER, embed, normalize, table_path

# Each task's training paraphrases (the demonstrations' instructions, drawn uniformly per episode)
# and held-out paraphrase (no demonstration uses it) live in its TaskSpec (tapjax.envs.tasks).
INSTRUCTIONS: dict[str, tuple[list[str], list[str]]] = {n: (list(s.instructions[0]), list(s.instructions[1]))
                                                        for n, s in REGISTRY.items()}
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
    with files.replacing(path) as tmp:
        np.savez_compressed(tmp, texts=np.array(texts), vectors=vectors.astype(np.float32))
    return path


if __name__ == "__main__":
    import sys

    if sys.argv[1:] != ["--write-table"]:
        raise SystemExit("usage: python -m tapjax.envs.language --write-table")
    print(f"wrote {write_table()}")
