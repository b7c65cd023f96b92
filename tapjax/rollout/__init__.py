"""Closed-loop rollouts in the tabletop suite for a batch of environments: on a GPU one jitted
program, on a CPU the same steps as a Python loop over jitted pieces, so the env's reset and step
compile once per process and every decider only adds its own compile (`RolloutConfig.loop`).

    decide = policy_decider(policy.config)                 # or tap_decider(sampler_config, policy.config)
    run = make_rollout(env, decide, RolloutConfig("hi3", num_cycles=...))
    last, rec = run(params, keys (B,), task_arg (B,), key, knobs, split)   # rec.completed: (B,)

One job per module:
  schedule   the execution protocols ("hi3", "chunk"): RolloutConfig, rollout_config, planned_action
  loop       the one execution loop (`run_cycles`) and its per-step bookkeeping; Record
  device     the loop as one jitted program (lax.while_loop / scan / cond)
  host       the loop in Python over jitted pieces shared by every rollout of the process
             (decision_jit: the XLA options of the programs that run at every decision)
  make       make_rollout: an env and a decider on one of the two
  batching   run_batched: fixed-size batches split over the devices (env_mesh, shard, batch_size)
  deciders   policy_decider, tap_decider, knobs_for: what picks each decision's chunk
  summaries  single_task_success, chain_lengths, chain_summary
"""

from tapjax.rollout.batching import batch_size, env_mesh, replicate, run_batched, shard
from tapjax.rollout.deciders import (
    NEVER,
    as_knobs,
    cat_knobs,
    decision_aux,
    knobs_for,
    policy_decider,
    tap_decider,
)
from tapjax.rollout.host import decision_jit
from tapjax.rollout.loop import Record
from tapjax.rollout.make import make_rollout
from tapjax.rollout.schedule import LOOPS, PROTOCOLS, RolloutConfig, default_loop, planned_action, rollout_config
from tapjax.rollout.summaries import chain_lengths, chain_summary, single_task_success

__all__ = [
    "LOOPS",
    "NEVER",
    "PROTOCOLS",
    "Record",
    "RolloutConfig",
    "decision_jit",
    "as_knobs",
    "batch_size",
    "cat_knobs",
    "chain_lengths",
    "chain_summary",
    "decision_aux",
    "default_loop",
    "env_mesh",
    "knobs_for",
    "make_rollout",
    "planned_action",
    "policy_decider",
    "replicate",
    "rollout_config",
    "run_batched",
    "shard",
    "single_task_success",
    "tap_decider",
]
