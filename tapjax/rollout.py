"""Closed-loop rollouts in the tabletop suite for a batch of environments: on a GPU one jitted
program (a `lax.while_loop` over execution cycles, a `lax.scan` over the steps of each cycle); on a
CPU the same steps as a Python loop over jitted pieces, so the env's reset and step compile once
per process and every decider only adds its own compile (`RolloutConfig.loop`).

    decide = policy_decider(policy.config)                 # or tap_decider(sampler_config, policy.config)
    run = make_rollout(env, decide, RolloutConfig("hi3", num_cycles=...))
    last, rec = run(params, keys (B,), task_arg (B,), key, knobs, split)   # rec.completed: (B,)

At every decision `decide(params, obs (B, O), instruction (B, E), key, knobs) -> (chunk (B, H, A),
aux)` picks a chunk for every environment. The execution protocol is a cycle of `cycle` steps
with decisions at the steps `decide_at`; the action run at step t of a cycle is the mean of what
the cycle's chunks so far planned for t (chunk j, decided at step d_j, plans t at index t - d_j),
with the gripper dims then set to their sign (0 -> +1):

  "hi3" (the authors' `rollout_hi3`, the headline protocol): cycles of 12 steps, decisions at
      steps 0, 1, 2 on the then-current observation, so steps 2-9 average three chunks, step 10 two
      and step 11 one (chunks of 10).
  "chunk": decide, run the first `execute` actions of the chunk, decide again.

Environments that are done stay frozen (`tapjax.envs.wrappers`); the loop ends when all are done.
In a chain, a subtask that succeeds mid-cycle ends that environment's cycle: it waits, frozen and
not counting steps, until the next cycle, whose fresh decisions read the new instruction (the
authors' `rollout_hi3` returns on success and the next subtask's call starts a new cycle, so no
chunk planned for one subtask is executed in the next).
`knobs` is a pytree of (B, ...) arrays that the decider reads per environment (`tapjax.Knobs` for
TapSampling; a dict also gets "decision", the index of the current decision), so arms of an
experiment that differ only there share one compiled rollout and one batch.

The environment batch (and the knobs) are split over all visible devices (`jax.sharding`, a 1-D
mesh "env"); with one device nothing changes.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from tapjax import _checks, policies
from tapjax.config import SamplerConfig
from tapjax.envs import chains, wrappers
from tapjax.inference import Knobs, make_sample_and_select
from tapjax.selection import binarize, select

PROTOCOLS = ("hi3", "chunk")
LOOPS = ("auto", "device", "host")
NEVER = 1e9  # a threshold no score passes: selection falls back to the best valid candidate


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    protocol: str = "hi3"  # "hi3" (the authors' three overlapping queries per 12 steps) or "chunk"
    execute: int = 5  # "chunk": actions of each chunk run before the next decision
    num_cycles: int = 100  # the most cycles an episode gets (the loop ends earlier once all are done)
    gripper_dims: tuple[int, ...] = (-1,)  # set to their sign in every executed action
    trace: bool = False  # also record every step's qpos / LED / light / done (for rendering; memory T x B)
    loop: str = "auto"  # "device" (one program), "host" (jitted env pieces shared by rollouts), "auto" (host on CPU)

    def __post_init__(self):
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"RolloutConfig.protocol: expected one of {PROTOCOLS}, got {self.protocol!r}")
        if self.execute < 1:
            raise ValueError(f"RolloutConfig.execute: expected >= 1 steps per decision, got {self.execute}")
        if self.loop not in LOOPS:
            raise ValueError(f"RolloutConfig.loop: expected one of {LOOPS}, got {self.loop!r}")
        if self.num_cycles < 1:
            raise ValueError(f"RolloutConfig.num_cycles: expected >= 1, got {self.num_cycles}")

    @property
    def cycle(self) -> int:
        return 12 if self.protocol == "hi3" else self.execute

    @property
    def decide_at(self) -> tuple[int, ...]:
        return (0, 1, 2) if self.protocol == "hi3" else (0,)

    @property
    def num_decisions(self) -> int:
        return self.num_cycles * len(self.decide_at)


def rollout_config(env, protocol: str = "hi3", execute: int = 5, chain: bool = False) -> RolloutConfig:
    """Enough cycles for `env.max_steps` steps per subtask (five subtasks for a chain), each
    subtask starting with a cycle of its own."""
    c = RolloutConfig(protocol, execute)
    per_task = math.ceil(env.max_steps / c.cycle)
    return dataclasses.replace(c, num_cycles=(chains.CHAIN_LENGTH if chain else 1) * per_task)


class Record(NamedTuple):
    """What a rollout reports per environment (B leading) and per decision (D, B leading)."""

    completed: jax.Array  # (B,) subtasks done (single task: 0 / 1)
    steps_at: jax.Array  # (B, 5) control steps spent in each subtask (0 where never reached)
    success: jax.Array  # (B,) the episode ended in success (chain: all five done; a chain still waiting
    # for its next cycle when the cycles ran out has not)
    nonfinite: jax.Array  # (B,) control steps where the physics, an action or a decider's aux was NaN / inf
    aux: Any  # the decider's aux, stacked over decisions: leaves (D, B, ...); aux["live"] (D, B) marks the
    # decisions taken while the environment was not done (decisions never reached keep zeros / False)
    trace: Any = None  # with RolloutConfig.trace: {"qpos", "led", "light", "done", "subtask"}, leaves (T, B, ...)


def _finite(tree) -> jax.Array:
    leaves = [x for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)]
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x.reshape(x.shape[0], -1)), axis=1) for x in leaves]), axis=0)


def planned_action(chunks: jax.Array, made: jax.Array, t: jax.Array, decide_at: Sequence[int],
                   gripper_dims: Sequence[int]) -> jax.Array:
    """The action for step t of a cycle: the mean over this cycle's chunks of what each planned for t.

    chunks: (q, B, H, A), chunk j decided at step decide_at[j]; made: (q,) bool, which exist yet.
    Chunk j plans step t at index t - decide_at[j]; the gripper dims of the mean are set to their sign.
    """
    q, _, h, _ = chunks.shape
    idx = t - jnp.asarray(decide_at)
    use = made & (idx >= 0) & (idx < h)
    picked = chunks[jnp.arange(q), :, jnp.clip(idx, 0, h - 1)]  # (q, B, A)
    w = use.astype(chunks.dtype) / jnp.maximum(jnp.sum(use), 1)
    return binarize(jnp.einsum("q,qba->ba", w, picked), gripper_dims)


def _at(knobs, i):
    """The knobs a decider sees: with a dict, "decision" holds the index of the current decision."""
    return dict(knobs, decision=jnp.asarray(i, jnp.int32)) if isinstance(knobs, dict) else knobs


def _decision(decide, params, state, instruction, key, knobs):
    """The decider's chunk (B, H, A) and aux, aux with "_ok" (chunk and aux finite)."""
    chunk, aux = decide(params, state, instruction, key, knobs)
    return chunk, dict(aux, _ok=_finite(chunk) & (_finite(aux) if jax.tree.leaves(aux) else True))


def _place(chunks, made, chunk, j):
    """Chunk into slot j of the cycle's (q, B, H, A) chunks; made (q,) marks it."""
    chunks = jax.lax.dynamic_update_index_in_dim(chunks, chunk.astype(chunks.dtype), j, 0)
    return chunks, made | (jnp.arange(made.shape[0]) == j)


def _decide_now(decide, params, obs, chunks, made, j, key, knobs):
    """Decision j of a cycle from obs (the env's {"state", "instruction"}): the decider's chunk goes
    into slot j; aux gets "_ok"."""
    chunk, aux = _decision(decide, params, obs["state"], obs["instruction"], key, knobs)
    return *_place(chunks, made, chunk, j), aux


def _subtask(s) -> jax.Array:
    """(B,) int: each environment's current subtask (0 for single-task environments)."""
    return s.info.get("subtask", jnp.zeros(s.done.shape, jnp.int32))


def _stopped(steps_at, stop_at) -> jax.Array:
    """(B,) bool: the environments that have taken their `stop_at` control steps."""
    return jnp.sum(steps_at, axis=1) >= stop_at


def _act(step, config: RolloutConfig, s, chunks, made, t, steps_at, bad, last_ok, sub0, stop_at):
    """Step t of a cycle: the planned action, one batched env step, the bookkeeping. sub0 (B,): the
    subtask each environment was on when the cycle began; one that has moved on since waits for
    the next cycle (frozen, no step counted); one that has taken its stop_at (B,) steps stays
    frozen. Returns (state, steps_at, bad, trace row or None)."""
    a = planned_action(chunks, made, t, config.decide_at, config.gripper_dims)
    sub = _subtask(s)
    hold = (sub != sub0) | _stopped(steps_at, stop_at)
    live = ~s.done & ~hold
    steps_at = steps_at + (live[:, None] & (jnp.arange(steps_at.shape[1]) == sub[:, None]))
    s2 = wrappers.freeze(hold, s, step(s, a))
    ok = _finite(a) & last_ok & ~s2.info["nonfinite"]
    return s2, steps_at, bad + (live & ~ok), _row(s2) if config.trace else None


def _row(s) -> dict:
    return {"qpos": s.data.qpos, "led": s.info["led"], "light": s.info["light"], "done": s.done,
            "subtask": _subtask(s)}


def _check_fits(config: RolloutConfig, h: int):
    if config.decide_at[-1] + h < config.cycle:
        raise ValueError(f"protocol {config.protocol!r}: a cycle of {config.cycle} steps outruns chunks of {h} "
                         f"decided at {config.decide_at}")


def _empty_trace(config: RolloutConfig, s0):
    """The trace buffer: every step's row, steps never run filled with the first state, done."""
    t_max = config.num_cycles * config.cycle
    tr = jax.tree.map(lambda x: jnp.broadcast_to(x, (t_max,) + x.shape), _row(s0))
    tr["done"] = jnp.ones_like(tr["done"])
    return tr


def default_loop() -> str:
    """"host" on a CPU backend (the env's reset and step compile once per process, whatever the
    decider), "device" elsewhere (one program: no host round trip per step)."""
    return "host" if jax.default_backend() == "cpu" else "device"


def make_rollout(env, decide: Callable, config: RolloutConfig = RolloutConfig()) -> Callable:
    """`run(params, keys (B,), task_arg (B,), key, knobs=None, split=None, stop_at=None) -> (last
    State, Record)`; split (B,) int picks each environment's instruction paraphrases (0 train, 1
    eval; None: the env's); stop_at (B,) int freezes each environment once it has taken that many
    control steps, so `last` holds the states a policy visits (None: no limit). The decisions do not
    depend on stop_at: the same keys give the same trajectory up to each environment's stop.

    config.loop "device": one jitted program (a while loop over cycles, a scan over their steps);
    "host": a Python loop over jitted pieces, the env's reset and step shared by every rollout of
    an env config in the process (`_env_pieces`) and the decider compiled on its own. Both give
    the same rollout (tests/test_rollout.py); "auto" picks `default_loop()`.
    """
    loop = default_loop() if config.loop == "auto" else config.loop
    inner = (_device_rollout if loop == "device" else _host_rollout)(env, decide, config)

    @functools.wraps(inner)
    def run(params, keys, task_arg, key, knobs=None, split=None, stop_at=None):
        _check_run_keys(keys, task_arg, key)
        # Name the batch that did not fit, not only XLA's byte count.
        with _checks.sizes_on_out_of_memory("rollout", f"a batch of {keys.shape[0]} environments"):
            return inner(params, keys, task_arg, key, knobs, split, stop_at)

    return run


def _check_run_keys(keys, task_arg, key) -> None:
    """A rollout's reset keys, one per environment (B,), and its one decision key (works on tracers)."""
    if jnp.ndim(task_arg) != 1:
        raise ValueError(f"task_arg: expected one task index (or chain id) per environment, shape (B,), "
                         f"got shape {jnp.shape(task_arg)}")
    _checks.check_key("keys", keys, shape=(jnp.shape(task_arg)[0],))
    _checks.check_key("key", key)


def _device_rollout(env, decide: Callable, config: RolloutConfig) -> Callable:
    decide_at, cycle, q = config.decide_at, config.cycle, len(config.decide_at)
    step = wrappers.batch_step(env)
    decision_of = [dict((t, j) for j, t in enumerate(decide_at)).get(u, 0) for u in range(cycle)]

    def from_state(params, s0, key, knobs, stop_at):
        b = s0.done.shape[0]
        chunk0, aux0 = jax.eval_shape(lambda: decide(params, s0.obs["state"], s0.obs["instruction"], key,
                                                     _at(knobs, 0)))
        _check_fits(config, chunk0.shape[1])
        keys = jax.random.split(key, config.num_decisions)

        def cycle_body(c):
            n, s, steps_at, bad, aux_buf, tr = c
            sub0 = _subtask(s)

            def one_step(carry, t):
                s, chunks, made, steps_at, bad, aux_buf, tr = carry

                def now(args):
                    s, chunks, made, aux_buf = args
                    j = jnp.asarray(decision_of)[t]
                    i = n * q + j
                    chunks, made, aux = _decide_now(decide, params, s.obs, chunks, made, j, keys[i], _at(knobs, i))
                    aux = dict(aux, live=~s.done)
                    aux_buf = jax.tree.map(lambda buf, x: jax.lax.dynamic_update_index_in_dim(buf, x, i, 0), aux_buf, aux)
                    return s, chunks, made, aux_buf

                s, chunks, made, aux_buf = jax.lax.cond(jnp.isin(t, jnp.asarray(decide_at)), now, lambda a: a,
                                                        (s, chunks, made, aux_buf))
                last_ok = aux_buf["_ok"][n * q + jnp.sum(made) - 1]
                s2, steps_at, bad, row = _act(step, config, s, chunks, made, t, steps_at, bad, last_ok, sub0,
                                              stop_at)
                if config.trace:
                    tr = jax.tree.map(lambda buf, x: jax.lax.dynamic_update_index_in_dim(buf, x, n * cycle + t, 0),
                                      tr, row)
                return (s2, chunks, made, steps_at, bad, aux_buf, tr), None

            chunks = jnp.zeros((q,) + chunk0.shape, chunk0.dtype)
            made = jnp.zeros((q,), bool)
            (s, _, _, steps_at, bad, aux_buf, tr), _ = jax.lax.scan(
                one_step, (s, chunks, made, steps_at, bad, aux_buf, tr), jnp.arange(cycle))
            return n + 1, s, steps_at, bad, aux_buf, tr

        def cond(c):
            n, s, steps_at = c[0], c[1], c[2]
            return (n < config.num_cycles) & ~jnp.all(s.done | _stopped(steps_at, stop_at))

        aux_shapes = dict(aux0, _ok=jax.ShapeDtypeStruct((b,), jnp.bool_), live=jax.ShapeDtypeStruct((b,), jnp.bool_))
        aux_buf = jax.tree.map(lambda x: jnp.zeros((config.num_decisions,) + x.shape, x.dtype), aux_shapes)
        steps_at = jnp.zeros((b, chains.CHAIN_LENGTH), jnp.int32)
        tr = _empty_trace(config, s0) if config.trace else None
        init = (jnp.int32(0), s0, steps_at, jnp.zeros((b,), jnp.int32), aux_buf, tr)
        # A while loop, not a scan: it stops once every environment is done (a batch of failed
        # chains costs one subtask, not five). Decisions never taken keep zeros in `aux`.
        _, s, steps_at, bad, aux_buf, tr = jax.lax.while_loop(cond, cycle_body, init)
        aux_buf.pop("_ok")
        return s, Record(s.metrics["completed"], steps_at, (s.success > 0) & s.done, bad, aux_buf, tr)

    @jax.jit
    def run(params, keys, task_arg, key, knobs=None, split=None, stop_at=None):
        s0 = jax.vmap(env.reset, in_axes=(0, 0, None if split is None else 0))(keys, task_arg, split)
        return from_state(params, s0, key, knobs, _no_stop(keys) if stop_at is None else stop_at)

    return run


def _no_stop(keys) -> jax.Array:
    return jnp.full(keys.shape[:1], np.iinfo(np.int32).max, jnp.int32)


_RESETS: dict = {}
_ACTS: dict = {}
_DECIDES: dict = {}


# The host loop's pieces fix the shardings of what they return (per environment: split over the
# mesh's "env" axis; the decision's chunks and aux: replicated), and the loop puts its zero-filled
# buffers the same way. Left to XLA, the first call's inputs (fresh zeros, reset's state) and the
# later calls' inputs (the pieces' own outputs) differ in sharding, and every piece compiled twice.

def _mesh_of(keys: jax.Array) -> Mesh:
    """The 1-D "env" mesh of the batch: the one `keys` are split over (`run_batched`), else one
    over the devices they lie on."""
    sh = keys.sharding
    if isinstance(sh, NamedSharding) and sh.mesh.axis_names == ("env",):
        return sh.mesh
    return env_mesh(sorted(keys.devices(), key=lambda d: d.id))


def _env_pieces(env, config: RolloutConfig, mesh: Mesh):
    """The jitted reset(keys, task_arg, split) and act(s, chunks, made, t, steps_at, bad, last_ok, sub0) of
    an env config: one reset per (env class, env config, mesh) and one act per that and the
    protocol's schedule (with or without a trace), so every host-loop rollout in a process shares
    one compile of the physics (an env is a pure function of its config)."""
    per_env = NamedSharding(mesh, PartitionSpec("env"))
    k = (type(env), env.config, mesh)
    # Named functions, not lambdas: compile logs and profiles say jit(host_reset), jit(host_act).
    if k not in _RESETS:
        def host_reset(keys, task_arg, split):
            return jax.vmap(env.reset, in_axes=(0, 0, None if split is None else 0))(keys, task_arg, split)

        _RESETS[k] = jax.jit(host_reset, out_shardings=per_env)
    ka = k + (config.decide_at, config.cycle, config.gripper_dims)
    if ka not in _ACTS:  # always returns the trace row (a few arrays), so traced and plain rollouts share it
        step, traced = wrappers.batch_step(env), dataclasses.replace(config, trace=True)

        def host_act(*a):
            return _act(step, traced, *a)

        _ACTS[ka] = jax.jit(host_act, out_shardings=per_env)
    return _RESETS[k], _ACTS[ka]


def _decide_piece(decide: Callable, mesh: Mesh) -> tuple[Callable, Callable]:
    """The jitted decision `(params, state, instruction, key, i, knobs) -> (chunk, aux)` of a
    decider (decision i of the episode), shared by every host-loop rollout of that decider on
    `mesh` in the process, whatever the env, protocol or episode length (it reads the observation
    alone; its `eval_shape` gives the loop its buffers), and the jitted `_place` of its chunk.
    `tap_decider` and `policy_decider` return one function per config, so rebuilding a rollout
    does not recompile its decider."""
    k = (decide, mesh)
    if k not in _DECIDES:
        rep = NamedSharding(mesh, PartitionSpec())

        def host_decision(params, state, instruction, key, i, knobs):
            return _decision(decide, params, state, instruction, key, _at(knobs, i))

        _DECIDES[k] = (jax.jit(host_decision, out_shardings=rep), jax.jit(_place, out_shardings=rep))
    return _DECIDES[k]


def _host_rollout(env, decide: Callable, config: RolloutConfig) -> Callable:
    decide_at, cycle, q = config.decide_at, config.cycle, len(config.decide_at)

    def run(params, keys, task_arg, key, knobs=None, split=None, stop_at=None):
        mesh = _mesh_of(keys)
        reset, act = _env_pieces(env, config, mesh)
        decide_jit, place = _decide_piece(decide, mesh)
        per_env, rep = NamedSharding(mesh, PartitionSpec("env")), NamedSharding(mesh, PartitionSpec())
        s = reset(keys, task_arg, split)
        b = s.done.shape[0]
        chunk0, aux0 = decide_jit.eval_shape(params, s.obs["state"], s.obs["instruction"], key, jnp.int32(0), knobs)
        aux0.pop("_ok")
        aux0["live"] = jax.ShapeDtypeStruct((b,), jnp.bool_)
        _check_fits(config, chunk0.shape[1])
        dkeys = jax.random.split(key, config.num_decisions)
        aux_buf = jax.tree.map(lambda x: np.zeros((config.num_decisions,) + x.shape, x.dtype), aux0)
        tr = jax.tree.map(np.array, _empty_trace(config, s)) if config.trace else None
        steps_at = jax.device_put(jnp.zeros((b, chains.CHAIN_LENGTH), jnp.int32), per_env)
        bad = jax.device_put(jnp.zeros((b,), jnp.int32), per_env)
        stop_at = jax.device_put(_no_stop(keys) if stop_at is None else jnp.asarray(stop_at, jnp.int32), per_env)
        taken, rows = [], []  # device arrays, fetched once at the end (no host sync per step)
        for n in range(config.num_cycles):
            if bool(jnp.all(s.done | _stopped(steps_at, stop_at))):  # as the device loop: stop once all are done
                break
            chunks = jax.device_put(jnp.zeros((q,) + chunk0.shape, chunk0.dtype), rep)
            made = jax.device_put(jnp.zeros((q,), bool), rep)
            sub0 = _subtask(s)
            for t in range(cycle):
                if t in decide_at:
                    j = decide_at.index(t)
                    chunk, aux = decide_jit(params, s.obs["state"], s.obs["instruction"], dkeys[n * q + j],
                                            jnp.int32(n * q + j), knobs)
                    chunks, made = place(chunks, made, chunk, jnp.int32(j))
                    last_ok = aux.pop("_ok")
                    taken.append((n * q + j, dict(aux, live=~s.done)))
                s, steps_at, bad, row = act(s, chunks, made, jnp.int32(t), steps_at, bad, last_ok, sub0, stop_at)
                if config.trace:
                    rows.append((n * cycle + t, row))
        for i, row in rows:
            jax.tree.map(lambda buf, x: buf.__setitem__(i, np.asarray(x)), tr, row)
        for i, aux in taken:  # decisions never taken keep zeros, as in the device loop
            jax.tree.map(lambda buf, x: buf.__setitem__(i, np.asarray(x)), aux_buf, aux)
        return s, Record(s.metrics["completed"], steps_at, (s.success > 0) & s.done, bad, aux_buf, tr)

    return run


# ---- sharding over devices ----

def env_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    return Mesh(np.asarray(devices if devices is not None else jax.devices()), ("env",))


def shard(tree, mesh: Mesh):
    """Puts every (B, ...) array of `tree` split over the mesh's "env" axis (B divisible by its size)."""
    spec = NamedSharding(mesh, PartitionSpec("env"))
    return jax.tree.map(lambda x: jax.device_put(x, spec), tree)


def replicate(tree, mesh: Mesh):
    spec = NamedSharding(mesh, PartitionSpec())
    return jax.tree.map(lambda x: jax.device_put(x, spec) if isinstance(x, jax.Array) else x, tree)


def batch_size(batch: int, mesh: Mesh | None = None) -> int:
    """The batch `run_batched` runs for a requested `batch`: rounded up to a multiple of the mesh's
    devices (at least one environment per device)."""
    per = len((mesh or env_mesh()).devices.flat)
    return max(per, (batch + per - 1) // per * per)


def run_batched(run: Callable, params, task_arg: np.ndarray, seeds: np.ndarray, knobs: Any,
                batch: int, mesh: Mesh | None = None, progress: Callable | None = None,
                reset_ids: np.ndarray | None = None, splits: np.ndarray | None = None,
                stop_at: np.ndarray | None = None, last: list | None = None) -> Record:
    """Runs `len(task_arg)` episodes in batches of exactly `batch` environments (the last padded
    with repeats that are dropped; sharded over `mesh`), results on host.

    Episode i uses reset key fold_in(key(seeds[i]), reset_ids[i]) (default: its index; episodes
    with equal ids start from the same state) and the batch's decision key
    fold_in(key(seeds[i0]), i0) of its first episode i0, so results do not depend on how many
    episodes are run together only through the batch composition (fixed for a fixed `batch`).
    `knobs`: None, or a pytree of (len(task_arg), ...) arrays (e.g. `tapjax.Knobs`); `splits`: None
    or (len(task_arg),) instruction splits (0 train, 1 eval); `stop_at`: None or (len(task_arg),)
    control steps after which each episode stops (`make_rollout`). With a list `last`, each batch's
    final `State` (on device, padding included) is appended to it.
    """
    mesh = mesh or env_mesh()
    n = len(task_arg)
    if n == 0:
        raise ValueError("task_arg: no episodes to run")
    batch = batch_size(batch, mesh)  # fixed: every call has one shape (one compile)
    params = replicate(params, mesh)
    out = []
    for i0 in range(0, n, batch):
        idx = np.arange(i0, i0 + batch) % n  # pad the last batch with repeats (dropped below)
        ids = idx if reset_ids is None else np.asarray(reset_ids)[idx]
        keys = jax.vmap(lambda s, i: jax.random.fold_in(jax.random.key(s), i))(jnp.asarray(seeds[idx]),
                                                                               jnp.asarray(ids))
        kn = None if knobs is None else jax.tree.map(lambda v: jnp.asarray(np.asarray(v)[idx]), knobs)
        sp = None if splits is None else jnp.asarray(np.asarray(splits)[idx], jnp.int32)
        st = None if stop_at is None else jnp.asarray(np.asarray(stop_at)[idx], jnp.int32)
        args = shard((keys, jnp.asarray(np.asarray(task_arg)[idx], jnp.int32), kn, sp, st), mesh)
        # make_rollout's runs name their batch; another callable's out-of-memory is named here.
        with _checks.sizes_on_out_of_memory("rollout", f"a batch of {batch} environments (run_batched's batch)"):
            final, rec = run(params, *args[:2], jax.random.fold_in(jax.random.key(int(seeds[i0])), i0), *args[2:])
        if last is not None:
            last.append(final)
        take = min(batch, n - i0)
        out.append(Record(*(np.asarray(x)[:take] for x in rec[:4]),
                          jax.tree.map(lambda x: np.asarray(x)[:, :take], rec.aux),
                          None if rec.trace is None else jax.tree.map(lambda x: np.asarray(x)[:, :take], rec.trace)))
        if progress:
            progress(take)
    return _cat(out)


def _cat(recs: list[Record]) -> Record:
    per_env = lambda xs: np.concatenate(xs, 0)  # noqa: E731
    per_step = lambda *xs: np.concatenate(xs, 1)  # noqa: E731
    return Record(per_env([r.completed for r in recs]), per_env([r.steps_at for r in recs]),
                  per_env([r.success for r in recs]), per_env([r.nonfinite for r in recs]),
                  jax.tree.map(per_step, *[r.aux for r in recs]),
                  None if recs[0].trace is None else jax.tree.map(per_step, *[r.trace for r in recs]))


# ---- deciders ----

@functools.lru_cache(maxsize=None)
def policy_decider(config) -> Callable:
    """The base policy alone: one sampled chunk per environment. params = the policy Model.
    One function per config (cached), so rollouts of one config share the compiled decision."""
    fn = policies.policy_fn(config)

    def decide(model, obs, instruction, key, knobs=None):
        return fn(model, obs, instruction, key), {}

    return decide


def tap_decider(sampler: SamplerConfig, policy_config, record_candidates: bool = False) -> Callable:
    """TapSampling through `tapjax.make_sample_and_select`: params = (policy Model, TapModels),
    knobs = `tapjax.Knobs` (per-environment threshold, active candidates, sampler, sign). aux per
    decision: the mean score of what was kept (the chosen one's when none), how many were kept,
    the best and the first (policy) candidate's score, and the candidates' spread.

    The selected chunk's gripper stays continuous (`SamplerConfig.sign_gripper` False): the rollout
    averages the cycle's overlapping chunks and then takes the sign, as the authors' `rollout_hi3`
    does with its selected chunks and as it does with the base policy's own (`policy_decider`).

    `record_candidates` adds each decision's scores (B, K) and kept (B, K) to aux (for videos).
    One function per (sampler, policy config(s), record_candidates) (cached, as `policy_decider`).

    With a tuple of policy configs, params = (tuple of policy Models, TapModels) and knobs is a dict
    with the `Knobs` fields and "policy" (B,) int: each environment's base policy (arms of several
    policies share one compiled rollout; every policy is evaluated, each environment keeps its own).
    """
    return _tap_decider(dataclasses.replace(sampler, sign_gripper=False), policy_config, record_candidates)


@functools.lru_cache(maxsize=None)
def _tap_decider(sampler: SamplerConfig, policy_config, record_candidates: bool) -> Callable:
    if isinstance(policy_config, tuple):
        fns = [policies.policy_fn(c) for c in policy_config]

        def fn(params, obs, instruction, key):
            models, which = params
            out = fns[0](models[0], obs, instruction, key)
            for i, (f, m) in enumerate(zip(fns[1:], models[1:]), start=1):
                out = jnp.where((which == i)[:, None, None], f(m, obs, instruction, key), out)
            return out
    else:
        fn = policies.policy_fn(policy_config)
    sas = make_sample_and_select(sampler, fn)
    several = isinstance(policy_config, tuple)

    def decide(params, obs, instruction, key, knobs):
        policy_models, models = params
        pp = (policy_models, knobs["policy"]) if several else policy_models
        out = sas(models, obs, instruction, key, policy_params=pp, knobs=_knobs(knobs))
        aux = decision_aux(out, _knobs(knobs))
        if record_candidates:
            aux.update(scores=jnp.where(jnp.isfinite(out.scores), out.scores, -1e9), kept=out.kept)  # -1e9: inactive
        return out.action, aux

    decide.sample_and_select = sas
    decide.num_candidates = sampler.num_candidates
    return decide


def _knobs(knobs) -> Knobs:
    return Knobs(*(knobs[f] for f in Knobs._fields)) if isinstance(knobs, dict) else knobs


def decision_aux(out, knobs: Knobs) -> dict:
    scores, kept = out.scores, out.kept
    live = jnp.isfinite(scores)
    nk = jnp.sum(kept, 1)
    eff = jnp.where(live, knobs.sign[:, None] * scores, -jnp.inf)
    chosen = jnp.take_along_axis(scores, jnp.argmax(eff, 1)[:, None], 1)[:, 0]  # the fallback when none kept
    return {"selected_score": jnp.where(nk > 0, jnp.sum(jnp.where(kept, scores, 0.0), 1) / jnp.maximum(nk, 1), chosen),
            "num_kept": nk.astype(jnp.float32), "best_score": jnp.max(jnp.where(live, scores, -jnp.inf), 1),
            "first_score": scores[:, 0],
            "spread": jnp.mean(jnp.std(out.candidates, axis=1, where=live[..., None, None]), axis=(1, 2))}


def probe_decider(tap: Callable, policy_config, num_extra: int = 0) -> Callable:
    """For the verifier diagnosis: the base policy, except at decision knobs["force_at"] where
    environment r of a group executes candidate knobs["replica"] of `tap`'s pool (replica K: the
    chunk `tap` selects; replica K + 1 + v: the chunk the threshold rule selects by the scores of
    extra verifier v). params = (policy Model, TapModels, tuple of `num_extra` verifier Models);
    knobs = a dict with the `Knobs` fields and "group", "replica", "force_at".

    Environments of one group (knobs["group"]) start from the same state and draw the same policy
    noise (keys fold in the group), so they are identical until the forced decision; the scores
    of that decision, by the TapModels' verifier then each extra one, are returned in
    aux["forced_scores"] (B, 1 + num_extra, K) (zeros at the other decisions).
    """
    fn = policies.policy_fn(policy_config)
    k = tap.num_candidates

    def decide(params, obs, instruction, key, knobs):
        policy_model, models, extra = params
        keys = jax.vmap(lambda g: jax.random.fold_in(key, g))(knobs["group"])
        one = lambda o, t, kk: fn(policy_model, o[None], t[None], kk)[0]  # noqa: E731
        base = jax.vmap(one)(obs, instruction, keys)
        pool_key = jax.random.fold_in(key, 1 << 30)
        now = knobs["decision"] == knobs["force_at"]

        def forced_chunk(_):
            kn = _knobs(knobs)

            def pool(o, t, kk, knob):
                out = tap.sample_and_select(models, o[None], t[None], kk, policy_params=policy_model,
                                            knobs=jax.tree.map(lambda v: v[None], knob))
                cands, scores = out.candidates, [out.scores[0]]
                picks = [out.action[0]]
                for ver in extra:
                    sc = ver.module()(o[None], t[None], cands)
                    scores.append(sc[0])
                    picks.append(select(cands, sc, knob.threshold[None]).action[0])
                return cands[0], jnp.stack(scores), jnp.stack(picks)

            cands, scores, picks = jax.vmap(pool)(
                obs, instruction, jax.vmap(lambda g: jax.random.fold_in(pool_key, g))(knobs["group"]), kn)
            choice = jnp.concatenate([cands, picks], axis=1)  # (B, K + 1 + num_extra, H, A)
            forced = jnp.take_along_axis(choice, knobs["replica"][:, None, None, None], axis=1)[:, 0]
            return jnp.where(now[:, None, None], forced, base), jnp.where(now[:, None, None], scores, 0.0)

        def base_chunk(_):
            return base, jnp.zeros((obs.shape[0], 1 + num_extra, k), base.dtype)

        # The K-candidate pool is drawn only at the forced decision, not at every one.
        chunk, scores = jax.lax.cond(jnp.any(now), forced_chunk, base_chunk, None)
        return chunk, {"forced_scores": scores}

    return decide


def knobs_for(n_env: int, threshold: float, active: int, sampler: int = 0, sign: float = 1.0,
              rule: int = 0) -> Knobs:
    """`tapjax.Knobs` for n environments, all alike (numpy; concatenate arms with `cat_knobs`).
    `sampler` and `rule` index the decider's `SamplerConfig.strategies` and `.rules`."""
    f = lambda v, dt: np.full((n_env,), v, dt)  # noqa: E731
    return Knobs(f(threshold, np.float32), f(active, np.int32), f(sampler, np.int32), f(sign, np.float32),
                 f(rule, np.int32))


def cat_knobs(parts: Sequence[Any]):
    return jax.tree.map(lambda *xs: np.concatenate(xs), *parts)


# ---- the summaries the trainers and experiments print ----

def single_task_success(env, decide, params, episodes_per_task: int, protocol: str = "hi3", execute: int = 5,
                        seed: int = 0, knobs=None) -> dict[str, float]:
    """Success rate of every task over `episodes_per_task` episodes (env: a "tabletop" environment)."""
    ids = np.repeat(np.arange(len(env.tasks)), episodes_per_task)
    run = make_rollout(env, decide, rollout_config(env, protocol, execute, chain=False))
    rec = run_batched(run, params, ids, np.full(len(ids), seed), knobs, batch=len(ids))
    ok = rec.success.reshape(len(env.tasks), episodes_per_task)
    return {name: float(ok[i].mean()) for i, name in enumerate(env.tasks)}


def chain_lengths(env, decide, params, num_chains: int, protocol: str = "hi3", execute: int = 5, seed: int = 0,
                  first: int = 0, knobs=None) -> np.ndarray:
    """Subtasks completed (0..5) on evaluation chains first .. first + num_chains - 1 (env: "tabletop-chain")."""
    run = make_rollout(env, decide, rollout_config(env, protocol, execute, chain=True))
    rec = run_batched(run, params, np.arange(first, first + num_chains), np.full(num_chains, seed), knobs,
                      batch=num_chains)
    return rec.completed


def chain_summary(completed: np.ndarray) -> dict[str, Any]:
    return {"chains": int(len(completed)), "avg_len": float(completed.mean()),
            "success_at": [float((completed >= i).mean()) for i in range(1, 6)]}
