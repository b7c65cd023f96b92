"""The host driver of the execution loop: `run_cycles` in Python over jitted pieces, so that the
env's reset and step compile once per process and every decider only adds its own compile (the
default on a CPU, where a rollout's compile is most of its time).

The pieces fix the shardings of what they return (per environment: split over the mesh's "env"
axis; the decision's chunks and aux: replicated), and the loop puts its zero-filled buffers the
same way. Left to XLA, the first call's inputs (fresh zeros, reset's state) and the later calls'
inputs (the pieces' own outputs) differ in sharding, and every piece compiled twice.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from tapjax import distributed
from tapjax.envs import chains, wrappers
from tapjax.rollout.batching import env_mesh
from tapjax.rollout.loop import (
    Driver,
    Record,
    act,
    decision,
    empty_trace,
    knobs_at,
    no_stop,
    place,
    run_cycles,
)
from tapjax.rollout.schedule import RolloutConfig, check_fits

# The process's compiled pieces: reset per (env class, env config, mesh), act per that and the
# protocol's schedule, the decision per (decider, mesh).
RESETS: dict = {}
ACTS: dict = {}
DECIDES: dict = {}
# XLA compiler options of the decision pieces compiled from now on (`jax.jit`'s `compiler_options`),
# e.g. {"xla_backend_optimization_level": 1}: a process that lowers XLA's CPU optimisation for
# compile speed (the test suite runs at level 0) keeps the piece that runs at every decision fast
# (the experiments' TapSampling decision ran about 10x slower at level 0 than at 1 on a CPU, for
# about the same compile time).
DECISION_COMPILER_OPTIONS: dict = {}


def mesh_of(keys: jax.Array) -> Mesh:
    """The 1-D "env" mesh of the batch: the one `keys` are split over (`run_batched`), else one
    over the devices they lie on."""
    sharding = keys.sharding
    if isinstance(sharding, NamedSharding) and sharding.mesh.axis_names == ("env",):
        return sharding.mesh
    return env_mesh(sorted(keys.devices(), key=lambda d: d.id))


def env_pieces(env, config: RolloutConfig, mesh: Mesh):
    """The jitted reset(keys, task_arg, split) and act(s, chunks, made, t, steps_at, bad, last_ok, sub0,
    stop_at) of an env config: one reset per (env class, env config, mesh) and one act per that and
    the protocol's schedule (with or without a trace), so every host-loop rollout in a process
    shares one compile of the physics (an env is a pure function of its config)."""
    per_env = NamedSharding(mesh, PartitionSpec("env"))
    env_key = (type(env), env.config, mesh)
    # Named functions, not lambdas: compile logs and profiles say jit(host_reset), jit(host_act).
    if env_key not in RESETS:
        def host_reset(keys, task_arg, split):
            return jax.vmap(env.reset, in_axes=(0, 0, None if split is None else 0))(keys, task_arg, split)

        RESETS[env_key] = jax.jit(host_reset, out_shardings=per_env)
    act_key = env_key + (config.decide_at, config.cycle, config.gripper_dims)
    if act_key not in ACTS:  # always returns the trace row (a few arrays), so traced and plain rollouts share it
        step, traced = wrappers.batch_step(env), dataclasses.replace(config, trace=True)

        def host_act(*args):
            return act(step, traced, *args)

        ACTS[act_key] = jax.jit(host_act, out_shardings=per_env)
    return RESETS[env_key], ACTS[act_key]


def decision_jit(fn: Callable, **kw) -> Callable:
    """`jax.jit(fn, **kw)` with the process's DECISION_COMPILER_OPTIONS: for the programs that run at
    every decision (the host loop's decision piece, a measurement of a decision's latency)."""
    return jax.jit(fn, compiler_options=dict(DECISION_COMPILER_OPTIONS) or None, **kw)


def decide_piece(decide: Callable, mesh: Mesh) -> tuple[Callable, Callable]:
    """The jitted decision `(params, state, instruction, key, i, knobs) -> (chunk, aux)` of a
    decider (decision i of the episode), shared by every host-loop rollout of that decider on
    `mesh` in the process, whatever the env, protocol or episode length (it reads the observation
    alone; its `eval_shape` gives the loop its buffers), and the jitted `place` of its chunk.
    `tap_decider` and `policy_decider` return one function per config, so rebuilding a rollout
    does not recompile its decider."""
    piece_key = (decide, mesh)
    if piece_key not in DECIDES:
        replicated = NamedSharding(mesh, PartitionSpec())

        def host_decision(params, state, instruction, key, i, knobs):
            return decision(decide, params, state, instruction, key, knobs_at(knobs, i))

        DECIDES[piece_key] = (decision_jit(host_decision, out_shardings=replicated),
                              jax.jit(place, out_shardings=replicated))
    return DECIDES[piece_key]


def _while_cycles(more, body, carry):
    while bool(more(carry)):
        carry = body(carry)
    return carry


def _scan_steps(body, carry, num_steps):
    for t in range(num_steps):
        carry = body(carry, t)
    return carry


def _append(buffer: list, i, value) -> list:
    buffer.append((i, value))  # device arrays, fetched once at the end (no host sync per step)
    return buffer


def host_rollout(env, decide: Callable, config: RolloutConfig) -> Callable:
    """`run(params, keys, task_arg, key, knobs=None, split=None, stop_at=None) -> (State, Record)`
    over the process's shared pieces (see `tapjax.rollout.make_rollout`)."""
    q = len(config.decide_at)

    def run(params, keys, task_arg, key, knobs=None, split=None, stop_at=None):
        mesh = mesh_of(keys)
        reset, host_act = env_pieces(env, config, mesh)
        host_decision, host_place = decide_piece(decide, mesh)
        per_env, replicated = NamedSharding(mesh, PartitionSpec("env")), NamedSharding(mesh, PartitionSpec())
        s = reset(keys, task_arg, split)
        b = s.done.shape[0]
        chunk0, aux0 = host_decision.eval_shape(params, s.obs["state"], s.obs["instruction"], key, jnp.int32(0),
                                                knobs)
        aux0.pop("_ok")
        aux0["live"] = jax.ShapeDtypeStruct((b,), jnp.bool_)
        check_fits(config, chunk0.shape[1])
        decision_keys = jax.random.split(key, config.num_decisions)

        def new_cycle():
            # NumPy zeros: placed straight from the host (no device round trip over several processes)
            return (distributed.put(np.zeros((q,) + chunk0.shape, chunk0.dtype), replicated),
                    distributed.put(np.zeros((q,), bool), replicated), None)  # t = 0 always decides: last_ok set

        driver = Driver(
            while_cycles=_while_cycles, scan_steps=_scan_steps,
            when=lambda pred, fn, operand: fn(operand) if pred else operand,
            new_cycle=new_cycle,
            decide=lambda s, i: host_decision(params, s.obs["state"], s.obs["instruction"], decision_keys[i],
                                              jnp.int32(i), knobs),
            place=lambda chunks, made, chunk, j: host_place(chunks, made, chunk, jnp.int32(j)),
            act=lambda s, chunks, made, t, *rest: host_act(s, chunks, made, jnp.int32(t), *rest),
            keep_decision=_append, keep_row=_append, first_cycle=0)
        steps_at = distributed.put(np.zeros((b, chains.CHAIN_LENGTH), np.int32), per_env)
        bad = distributed.put(np.zeros((b,), np.int32), per_env)
        stop_at = distributed.put(no_stop(keys) if stop_at is None else jnp.asarray(stop_at, jnp.int32), per_env)
        trace = jax.tree.map(np.array, distributed.to_host(empty_trace(config, s))) if config.trace else None
        s, steps_at, bad, taken, rows = run_cycles(driver, config, s, steps_at, bad, [], [], stop_at)
        decisions = jax.tree.map(lambda x: np.zeros((config.num_decisions,) + x.shape, x.dtype), aux0)
        for i, row in rows:
            jax.tree.map(lambda buf, x: buf.__setitem__(i, x), trace, distributed.to_host(row))
        for i, aux in taken:  # decisions never taken keep zeros, as in the device loop
            jax.tree.map(lambda buf, x: buf.__setitem__(i, x), decisions, distributed.to_host(aux))
        return s, Record(s.metrics["completed"], steps_at, (s.success > 0) & s.done, bad, decisions, trace)

    return run
