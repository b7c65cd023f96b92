"""From episodes to training arrays: checks, episode splits, action chunks and statistics.

    check_episodes(episodes, horizon)           # clear errors for empty / short / NaN / ragged data
    train, val = split_episodes(episodes, 0.1, seed=0)
    chunks = chunk_arrays(train, horizon=10)     # per frame: obs (N, O), actions (N, H, A), episode (N,),
                                                 # open_loop (N,)
    chunks = open_loop_chunks(train, 10)          # the same, only the chunks no DART push runs through
    padded = episode_arrays(train)               # obs (E, T, O), actions (E, T, A), length (E,), instruction (E, D)
    ids, vectors = instruction_vectors(train)    # per episode an index into the (U, D) unique instruction vectors
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from tapjax.data.episode import Episode
from tapjax.language import DEFAULT_ENCODER, embed, normalize


def check_episodes(episodes: Sequence[Episode], horizon: int, name: str = "data") -> None:
    """Raises ValueError naming the first problem: no episodes, mismatched dims, an episode shorter
    than one chunk, or a non-finite action / state."""
    if len(episodes) == 0:
        raise ValueError(f"{name}: no episodes (empty dataset)")
    a_dim, s_dim = episodes[0].actions.shape[-1], episodes[0].states.shape[-1]
    for i, e in enumerate(episodes):
        a, s = np.asarray(e.actions), np.asarray(e.states)
        if a.ndim != 2 or s.ndim != 2 or a.shape[1] != a_dim or s.shape[1] != s_dim:
            raise ValueError(f"{name}: episode {i} has actions {a.shape} and states {s.shape}; expected "
                             f"(T, {a_dim}) and (T, {s_dim}) like episode 0")
        if a.shape[0] != s.shape[0]:
            raise ValueError(f"{name}: episode {i} has {a.shape[0]} actions but {s.shape[0]} states")
        if a.shape[0] < horizon:
            raise ValueError(f"{name}: episode {i} has {a.shape[0]} steps, shorter than one chunk (horizon={horizon})")
        if e.perturbed is not None and np.shape(e.perturbed) != (a.shape[0],):
            raise ValueError(f"{name}: episode {i} has a perturbed mask of shape {np.shape(e.perturbed)}; expected "
                             f"({a.shape[0]},), one flag per step")
        for what, x in (("actions", a), ("states", s)):
            if not np.all(np.isfinite(x)):
                row = int(np.argwhere(~np.isfinite(x))[0, 0])
                raise ValueError(f"{name}: episode {i} has a non-finite value in {what} at step {row}")


def split_episodes(episodes: Sequence[Episode], val_fraction: float, seed: int = 0):
    """A seeded split by episode (never within one); at least one validation episode when 0 < fraction."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction: expected a fraction in [0, 1), got {val_fraction!r}")
    order = np.random.default_rng(seed).permutation(len(episodes))
    n_val = 0 if val_fraction == 0 else max(1, int(round(val_fraction * len(episodes))))
    if n_val >= len(episodes):
        raise ValueError(f"val_fraction: {len(episodes)} episode(s) cannot give both a train and a validation split")
    val = [episodes[i] for i in sorted(order[:n_val])]
    train = [episodes[i] for i in sorted(order[n_val:])]
    return train, val


def instruction_vectors(episodes: Sequence[Episode], encoder: str = DEFAULT_ENCODER) -> tuple[np.ndarray, np.ndarray]:
    """Each episode's instruction as an index (E,) int32 into the sentence embeddings (U, D) of
    the U distinct instructions (`tapjax.language.embed`: the shipped table, else the encoder)."""
    keys = [normalize(e.instruction) for e in episodes]
    unique = sorted(set(keys))
    where = {k: i for i, k in enumerate(unique)}
    return np.array([where[k] for k in keys], np.int32), embed(unique, encoder)


def chunk_arrays(episodes: Sequence[Episode], horizon: int,
                 gripper_dims: Sequence[int] = (-1,)) -> dict[str, np.ndarray]:
    """One sample per frame t: the state at t and the chunk a[t : t + H].

    Chunks that run past the episode's end are padded with "hold still": zero for the motion dims
    and the last gripper command for `gripper_dims` (the episode ends at success, so this is what a
    policy should do there). `valid` (N, H) marks the real steps; `episode` (N,) is each frame's
    episode index (into `episodes`, e.g. for `instruction_vectors`). `open_loop` (N,) bool is False
    where the chunk spans a perturbed step (`Episode.perturbed`: DART noise executed at one of steps
    t .. t + H - 2, so a[t + 1 :] corrects pushes that open-loop execution never gets); trainers of
    open-loop chunks keep only the True rows (`open_loop_chunks`).
    """
    obs, ep, act, valid, open_loop = [], [], [], [], []
    for i, e in enumerate(episodes):
        a = np.asarray(e.actions, np.float32)
        n, a_dim = a.shape
        pad = np.zeros((horizon - 1, a_dim), np.float32)
        g = [d % a_dim for d in gripper_dims]
        pad[:, g] = a[-1, g]
        ap = np.concatenate([a, pad])
        idx = np.arange(n)[:, None] + np.arange(horizon)[None, :]
        act.append(ap[idx])
        valid.append(idx < n)
        pushed = np.zeros(n + horizon, bool)
        if e.perturbed is not None:
            pushed[:n] = np.asarray(e.perturbed, bool)
        open_loop.append(~pushed[idx[:, :-1]].any(axis=1) if horizon > 1 else np.ones(n, bool))
        obs.append(np.asarray(e.states, np.float32))
        ep.append(np.full((n,), i, np.int32))
    return {"obs": np.concatenate(obs), "episode": np.concatenate(ep), "actions": np.concatenate(act),
            "valid": np.concatenate(valid), "open_loop": np.concatenate(open_loop)}


def open_loop_chunks(episodes: Sequence[Episode], horizon: int,
                     gripper_dims: Sequence[int] = (-1,)) -> dict[str, np.ndarray]:
    """`chunk_arrays` restricted to its "open_loop" rows: the chunks a policy or an Action-VAE learns
    (what the expert does open loop from the chunk's first state). ValueError when none is left."""
    ch = chunk_arrays(episodes, horizon, gripper_dims)
    keep = ch["open_loop"]
    if not keep.any():
        raise ValueError(f"data: every one of the {len(keep)} chunks spans a perturbed step (Episode.perturbed); "
                         f"collect with gaps between DART bursts of at least the horizon ({horizon}) steps")
    return {k: v[keep] for k, v in ch.items()}


def episode_arrays(episodes: Sequence[Episode], encoder: str = DEFAULT_ENCODER) -> dict[str, np.ndarray]:
    """Episodes padded to the longest: obs (E, T, O), actions (E, T, A) (padding repeats the last
    row), length (E,) int32, instruction (E, D) sentence embeddings."""
    t_max = max(len(e.actions) for e in episodes)

    def pad(x):
        x = np.asarray(x, np.float32)
        return np.concatenate([x, np.repeat(x[-1:], t_max - len(x), axis=0)])

    return {"obs": np.stack([pad(e.states) for e in episodes]), "actions": np.stack([pad(e.actions) for e in episodes]),
            "length": np.array([len(e.actions) for e in episodes], np.int32),
            "instruction": embed([e.instruction for e in episodes], encoder)}


def obs_stats(episodes: Sequence[Episode], min_std: float = 1e-2) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Per-dimension mean and std of the states (std floored at `min_std`), as float tuples for a config."""
    s = np.concatenate([np.asarray(e.states, np.float64) for e in episodes])
    mean, std = s.mean(0), np.maximum(s.std(0), min_std)
    return tuple(float(np.float32(x)) for x in mean), tuple(float(np.float32(x)) for x in std)


def action_stats(episodes: Sequence[Episode]) -> dict[str, list[float]]:
    """Per-dimension action mean / std / min / max, stored with every checkpoint."""
    a = np.concatenate([np.asarray(e.actions, np.float64) for e in episodes])
    return {"mean": a.mean(0).tolist(), "std": a.std(0).tolist(), "min": a.min(0).tolist(), "max": a.max(0).tolist()}
