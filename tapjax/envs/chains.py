"""The fixed, seeded evaluation set of five-task chains (CALVIN-style).

Chain i starts from the scene `scene_key(i)` and holds five tasks drawn in order, each feasible in
the symbolic state that the previous ones leave (preconditions as in CALVIN: a drawer must be closed
to be opened, a block free on the table to be lifted, ...), with no task repeated back to back.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from tapjax.envs import scene, tasks

CHAIN_LENGTH = 5
NUM_EVAL_CHAINS = 1000
SEED = 20260213  # the evaluation set (chains 0..999) and the threshold-tuning chains (1000..)
TRAIN_SEED = 20261214  # the training chains of demonstration collection: other scenes, other orders


def scene_key(index, seed: int = SEED) -> jax.Array:
    """The key of chain `index`'s initial scene (the same for every user of the set)."""
    return jax.random.fold_in(jax.random.key(seed), index)


def initial_symbolic(qpos: np.ndarray, led: float) -> tasks.Symbolic:
    ix = scene.ids()
    return tasks.Symbolic(
        block_y=np.array([qpos[a + 1] for a in ix.block_qpos], np.float64),
        free=np.ones(3, bool),
        block_x=np.array([qpos[a] for a in ix.block_qpos], np.float64),
        on_table=np.ones(3, bool),
        drawer_open=bool(qpos[ix.drawer] > 0.08),
        slider_left=bool(qpos[ix.slider] > 0.06),
        led=bool(led > 0.5),
        light=bool(qpos[ix.switch] > 0),
    )


def sample_chain(rng: np.random.Generator, state: tasks.Symbolic, length: int = CHAIN_LENGTH) -> list[int]:
    """`length` tasks, each feasible after the ones before it; raises if the state allows none."""
    chain, prev = [], None
    for _ in range(length):
        options = [t for t in range(tasks.NUM_TASKS) if t != prev and tasks.feasible(t, state)]
        if not options:
            raise ValueError(f"chain: no feasible task after {[tasks.TASKS[t] for t in chain]}")
        t = int(rng.choice(options))
        chain.append(t)
        state, prev = tasks.apply(t, state), t
    return chain


def check_chain(chain, state: tasks.Symbolic) -> None:
    """Raises ValueError naming the first task whose preconditions do not hold."""
    for i, t in enumerate(chain):
        if not tasks.feasible(t, state):
            raise ValueError(f"chain: task {i} ({tasks.TASKS[t]}) is not feasible after "
                             f"{[tasks.TASKS[c] for c in chain[:i]]}")
        state = tasks.apply(t, state)


@functools.lru_cache(maxsize=4)
def evaluation_chains(n: int = NUM_EVAL_CHAINS, seed: int = SEED) -> np.ndarray:
    """(n, 5) int32 task indices; chain i's scene is `scene.random_qpos(scene_key(i, seed))`.
    `seed` SEED is the evaluation set; TRAIN_SEED gives the training chains of collection."""
    keys = jax.vmap(lambda i: scene_key(i, seed))(jnp.arange(n))
    qpos = np.asarray(jax.jit(jax.vmap(scene.random_qpos))(keys))
    led = np.asarray(jax.jit(jax.vmap(scene.random_led))(keys))
    out = np.zeros((n, CHAIN_LENGTH), np.int32)
    for i in range(n):
        out[i] = sample_chain(np.random.default_rng([seed, i]), initial_symbolic(qpos[i], led[i]))
    return out
