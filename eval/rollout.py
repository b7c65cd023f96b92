"""Closed-loop rollouts in the MJX suite: one jitted function, `lax.scan` over decisions and steps,
batched over environments (the policy and TapSampling see the whole batch at once).

    decide = policy_decider(policy_model)                      # or tapsampling_decider(...)
    run = make_rollout(env, decide, execute=5, num_decisions=48)
    last, aux = run(params, keys, task_arg, key)               # last.metrics["completed"]: (B,)

At every decision `decide(params, obs (B, O), tokens (B, L), key) -> (chunk (B, H, A), aux)` picks
a chunk; its first `execute` actions are run; environments that are done stay frozen.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from tapjax import policies
from tapjax.config import SamplerConfig
from tapjax.inference import make_sample_and_select


def _freeze(done, old, new):
    return jax.tree.map(lambda o, n: jnp.where(done.reshape((-1,) + (1,) * (n.ndim - 1)), o, n), old, new)


def make_rollout(env, decide: Callable, execute: int, num_decisions: int) -> Callable:
    """A jitted `run(params, keys (B,), task_arg (B,), key) -> (last State, aux stacked over decisions)`."""
    if execute < 1:
        raise ValueError(f"execute: expected >= 1 steps per decision, got {execute}")

    @jax.jit
    def run(params, keys, task_arg, key):
        s0 = jax.vmap(env.reset)(keys, task_arg)

        def decision(s, k):
            chunk, aux = decide(params, s.obs["state"], s.obs["tokens"], k)
            if chunk.shape[1] < execute:
                raise ValueError(f"execute: {execute} steps per decision exceed the chunk length {chunk.shape[1]}")

            def act(s, a):
                return _freeze(s.done, s, jax.vmap(env.step)(s, a)), None

            s, _ = jax.lax.scan(act, s, jnp.swapaxes(chunk[:, :execute], 0, 1))
            return s, aux

        return jax.lax.scan(decision, s0, jax.random.split(key, num_decisions))

    return run


def policy_decider(config) -> Callable:
    """The base policy alone: one sampled chunk per environment. params = the policy Model."""
    fn = policies.policy_fn(config)

    def decide(model, obs, tokens, key):
        return fn(model, obs, tokens, key), {}

    return decide


def tapsampling_decider(policy_config, sampler: SamplerConfig) -> Callable:
    """The policy wrapped by TapSampling. params = (policy Model, TapModels)."""
    sas = make_sample_and_select(sampler, policies.policy_fn(policy_config))

    def decide(params, obs, tokens, key):
        policy_model, models = params
        out = sas(models, obs, tokens, key, None, policy_model)
        return out.action, {"selected_score": jnp.max(jnp.where(out.kept, out.scores, -jnp.inf), axis=1),
                            "valid": out.valid}

    return decide


def decisions_for(env, execute: int, chain: bool) -> int:
    return math.ceil((5 if chain else 1) * env.max_steps / execute)


def single_task_success(env, decide, params, episodes_per_task: int, execute: int, seed: int = 0) -> dict[str, float]:
    """Success rate of every task over `episodes_per_task` episodes (env: a "tabletop" environment)."""
    ids = jnp.repeat(jnp.arange(len(env.tasks)), episodes_per_task)
    run = make_rollout(env, decide, execute, decisions_for(env, execute, chain=False))
    last, _ = run(params, jax.random.split(jax.random.key(seed), len(ids)), ids, jax.random.key(seed + 1))
    ok = np.asarray(last.success).reshape(len(env.tasks), episodes_per_task)
    return {name: float(ok[i].mean()) for i, name in enumerate(env.tasks)}


def chain_lengths(env, decide, params, num_chains: int, execute: int, seed: int = 0, first: int = 0) -> np.ndarray:
    """Subtasks completed (0..5) on evaluation chains first .. first + num_chains - 1 (env: "tabletop-chain")."""
    idx = jnp.arange(first, first + num_chains)
    run = make_rollout(env, decide, execute, decisions_for(env, execute, chain=True))
    last, _ = run(params, jax.random.split(jax.random.key(seed), num_chains), idx, jax.random.key(seed + 1))
    return np.asarray(last.metrics["completed"])


def chain_summary(completed: np.ndarray) -> dict[str, Any]:
    return {"chains": int(len(completed)), "avg_len": float(completed.mean()),
            "success_at": [float((completed >= i).mean()) for i in range(1, 6)]}
