"""Instructions as the vectors the models read: a pretrained sentence encoder, and its shipped table.

    vectors = language.embed(["lift the red block"])     # (1, 384) float32, all-MiniLM-L6-v2
    language.check_encoder("all-MiniLM-L6-v2")            # a model config's `encoder` field

Policies and verifiers are conditioned on a sentence embedding of the instruction (as CALVIN's
baselines are), so a paraphrase never seen in training still lands near its meaning. The vectors of
every instruction of the tabletop suite are computed once by the encoder and shipped with the
package (`all-MiniLM-L6-v2.npz`, made by `python -m tapjax.envs.language --write-table`), so the
suite, the trainers and the shipped models need neither the encoder's weights nor its packages. Any
other instruction (a dataset from elsewhere, a free-form request to the server) is embedded at load
time by `tapjax.language.minilm` when the `language` extra and the weights are installed, and
otherwise refused with an error that names the instruction and says how to install them.
"""

from __future__ import annotations

import functools
import pathlib
from typing import Sequence

import numpy as np

ENCODERS = {"all-MiniLM-L6-v2": 384}  # name -> embedding size
DEFAULT_ENCODER = "all-MiniLM-L6-v2"
_DIR = pathlib.Path(__file__).parent


def check_encoder(name: str) -> int:
    """The embedding size of a known encoder; ValueError naming the known ones otherwise."""
    if name not in ENCODERS:
        raise ValueError(f"encoder: unknown instruction encoder {name!r}; known: {sorted(ENCODERS)}")
    return ENCODERS[name]


def normalize(text: str) -> str:
    """The table's key of an instruction: lower case, single spaces (the encoder is uncased)."""
    return " ".join(str(text).lower().split())


def table_path(encoder: str = DEFAULT_ENCODER) -> pathlib.Path:
    check_encoder(encoder)
    return _DIR / f"{encoder}.npz"


@functools.lru_cache(maxsize=None)
def table(encoder: str = DEFAULT_ENCODER) -> dict[str, np.ndarray]:
    """The shipped {instruction: vector} table of `encoder` (read once)."""
    path = table_path(encoder)
    if not path.exists():
        raise FileNotFoundError(f"{path}: the shipped instruction table is missing; regenerate it with "
                                f"`python -m tapjax.envs.language --write-table` (needs the `language` extra)")
    with np.load(path, allow_pickle=False) as z:
        texts, vectors = z["texts"], z["vectors"]
    if vectors.shape != (len(texts), ENCODERS[encoder]) or not np.all(np.isfinite(vectors)):
        raise ValueError(f"{path}: expected {len(texts)} finite vectors of size {ENCODERS[encoder]}, got "
                         f"{vectors.shape}; regenerate it with `python -m tapjax.envs.language --write-table`")
    return {str(t): v.astype(np.float32) for t, v in zip(texts, vectors)}


def embed(texts: Sequence[str], encoder: str = DEFAULT_ENCODER, *, use_model: bool = True) -> np.ndarray:
    """Instructions -> (n, D) float32 unit vectors: the shipped table first, the encoder for the rest.

    Args:
      texts: the instructions.
      encoder: a name of `ENCODERS` (a model config's `encoder` field).
      use_model: embed instructions the table lacks with the encoder (needs the `language` extra and
        the weights); False refuses them.
    Raises:
      ValueError naming the first instruction that the table lacks when the encoder cannot be used.
    """
    dim = check_encoder(encoder)
    if isinstance(texts, str):
        raise ValueError("texts: expected a sequence of instructions, got one string (wrap it in a list)")
    keys = [normalize(t) for t in texts]
    for t, k in zip(texts, keys):
        if not k:
            raise ValueError(f"texts: every instruction must be a non-empty string, got {t!r}")
    known = table(encoder)
    out = np.zeros((len(keys), dim), np.float32)
    missing = sorted({k for k in keys if k not in known})
    extra: dict[str, np.ndarray] = {}
    if missing:
        if not use_model:
            raise ValueError(f"instruction {missing[0]!r} is not in the shipped {encoder} table "
                             f"({len(missing)} such); embed it with the encoder (use_model=True)")
        try:
            from tapjax.language import minilm

            enc = minilm.default_encoder()
        except (ImportError, FileNotFoundError) as e:
            raise ValueError(f"instruction {missing[0]!r} is not in the shipped {encoder} table ({len(missing)} "
                             f"such) and the encoder is not available: {e}") from e
        extra = dict(zip(missing, enc(missing)))
    for i, k in enumerate(keys):
        out[i] = known[k] if k in known else extra[k]
    return out


__all__ = ["DEFAULT_ENCODER", "ENCODERS", "check_encoder", "embed", "normalize", "table", "table_path"]
