"""The runner the experiments share: compiled rollouts cached per (decider, env, protocol), and
the arms of one batch taken apart and put together again."""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import numpy as np

from eval.experiments.config import HELD_OUT_FIRST, MEAN, NUM_HELD_OUT, RULES, ExperimentConfig
from tapjax import envs, pretrained, rollout
from tapjax.config import STRATEGIES, SamplerConfig
from tapjax.inference import TapModels


class Runner:
    """The models, the two environments and the compiled rollouts of one experiments run, cached per
    (decider, env, protocol) so that the experiments share their compiles."""

    def __init__(self, cfg: ExperimentConfig, models: pretrained.Pretrained):
        self.cfg, self.models = cfg, models
        over = {"instructions": "eval"} if cfg.max_steps is None else {"instructions": "eval",
                                                                       "max_steps": cfg.max_steps}
        self.chain_env = envs.TabletopChain(envs.TabletopConfig(**over), num_chains=HELD_OUT_FIRST + NUM_HELD_OUT)
        self.task_env = envs.make("tabletop", **over)
        self.mesh = rollout.env_mesh()
        self._runs: dict = {}
        self.timings: dict[str, float] = {}
        self.partial = lambda name, out: None  # writes an experiment's results so far (set by `run`)

    def sampler(self, num_samples: int | None = None, strategy="posterior") -> SamplerConfig:
        """N = cfg.num_policy, M = num_samples (default cfg.num_samples)."""
        m = self.cfg.num_samples if num_samples is None else num_samples
        return SamplerConfig(num_policy=self.cfg.num_policy, num_samples=m, strategy=strategy, rule=RULES,
                             gripper_dims=(-1,), posterior_scale=self.cfg.posterior_scale)

    def tap_models(self, vae=None, labels: str = "demo") -> TapModels:
        """TapModels with the verifier of `labels` and the shipped VAE (or `vae`)."""
        tap_models = self.models.with_verifier(labels)
        return tap_models if vae is None else TapModels(tap_models.verifier, vae)

    def run(self, name: str, decide, params, task_arg, seeds, knobs=None, env="chain", protocol: str | None = None,
            label: str | None = None, batch: int | None = None, reset_ids=None, splits=None) -> rollout.Record:
        """Runs episodes with the rollout compiled for `name` (one per decider and protocol: arms
        that differ in knobs, splits or same-shaped params reuse it)."""
        protocol = protocol or self.cfg.protocol
        key = (name, env, protocol)
        e = self.chain_env if env == "chain" else self.task_env
        if key not in self._runs:
            self._runs[key] = rollout.make_rollout(e, decide, rollout.rollout_config(e, protocol, self.cfg.execute,
                                                                                     env == "chain"))
        if splits is None:  # the default split spelled out: one input structure for every arm, one reset compile
            splits = np.full(len(task_arg), e.default_split)
        t0 = time.perf_counter()
        rec = rollout.run_batched(self._runs[key], params, np.asarray(task_arg), np.asarray(seeds), knobs,
                            batch or self.cfg.batch, self.mesh, reset_ids=reset_ids, splits=splits)
        label = label or f"{name}-{protocol}"
        self.timings[label] = self.timings.get(label, 0.0) + time.perf_counter() - t0
        print(f"  [{label}] {len(task_arg)} episodes, {time.perf_counter() - t0:.1f} s", flush=True)
        return rec

    def tap(self, p: str, chains_idx, knobs, seed: int, vae=None, num_samples=None, strategy="posterior",
            protocol=None, batch=None, splits=None, reset_ids=None, env="chain", labels="demo") -> rollout.Record:
        """TapSampling arms of policy p with the verifier of `labels` (base = one active candidate,
        the mean rule)."""
        m = self.models.policies[p]
        sc = self.sampler(num_samples, strategy)
        if self.cfg.policy_batches == "shared" and sc.num_candidates == self.sampler().num_candidates:
            # Fewest compiles (small CPU runs): the arms of every experiment with the main K run in
            # the one rollout per environment and protocol that holds every policy and strategy.
            return self.shared(chains_idx, knobs, np.full(len(chains_idx), self.cfg.policies.index(p)), seed,
                               strategies=sc.strategies, vae=vae, protocol=protocol, splits=splits,
                               reset_ids=reset_ids, env=env, labels=labels)
        st = "+".join(sc.strategies)
        name = f"tap-{p}-{st}-k{sc.num_candidates}"
        tap_models = self.tap_models(vae, labels)
        label = None if vae is None else f"{name}-z{vae.config.latent_dim}"
        return self.run(name, rollout.tap_decider(sc, m.config), (m, tap_models), chains_idx, np.full(len(chains_idx),
                                                                                                      seed),
                        knobs, env=env, protocol=protocol, label=label, batch=batch, splits=splits,
                        reset_ids=np.asarray(chains_idx) if reset_ids is None else reset_ids)

    def shared(self, chains_idx, knobs, policy_idx, seed: int, strategies=None, vae=None, protocol=None, splits=None,
               env="chain", reset_ids=None, labels="demo") -> rollout.Record:
        """cfg.policy_batches "shared": environment i runs policy cfg.policies[policy_idx[i]] with
        strategy strategies[knobs.sampler[i]] (default: self.sampler()'s) in the one compiled
        rollout that holds every policy and every strategy (a vmapped select runs all branches,
        each environment keeps its own), in batches of cfg.batch: one compile per env and protocol."""
        chains_idx = np.asarray(chains_idx)
        strategies = self.sampler().strategies if strategies is None else strategies
        ms = tuple(self.models.policies[q] for q in self.cfg.policies)
        to_all = np.asarray([STRATEGIES.index(x) for x in strategies], np.int32)
        arm_knobs = {**knobs._replace(sampler=to_all[np.asarray(knobs.sampler)])._asdict(),
              "policy": np.asarray(policy_idx).astype(np.int32)}
        dec = rollout.tap_decider(dataclasses.replace(self.sampler(), strategy=STRATEGIES), tuple(m.config for m in ms))
        tap_models = self.tap_models(vae, labels)
        name = f"tap-{'+'.join(self.cfg.policies)}"
        label = None if vae is None else f"{name}-{protocol or self.cfg.protocol}-z{vae.config.latent_dim}"
        return self.run(name, dec, (ms, tap_models), chains_idx, np.full(len(chains_idx), seed), arm_knobs, env=env,
                        protocol=protocol, label=label, splits=splits,
                        reset_ids=chains_idx if reset_ids is None else np.asarray(reset_ids))

    def tap_all(self, chains_idx, knobs, policy_idx, seed: int, protocol=None, splits=None, env="chain",
                reset_ids=None, labels="demo") -> rollout.Record:
        """TapSampling arms of several policies: environment i runs policy cfg.policies[policy_idx[i]].

        cfg.policy_batches "separate": each policy's environments run as one batch of that policy's
        own compiled rollout, and the records come back in the order of `chains_idx`. "shared": one
        compiled rollout holds every policy and evaluates all of them in every environment (a
        vmapped select runs both branches), each environment keeping its own: one compile."""
        chains_idx, policy_idx = np.asarray(chains_idx), np.asarray(policy_idx)
        reset_ids = chains_idx if reset_ids is None else np.asarray(reset_ids)
        if self.cfg.policy_batches == "shared":
            return self.shared(chains_idx, knobs, policy_idx, seed, protocol=protocol, splits=splits, env=env,
                               reset_ids=reset_ids, labels=labels)
        order, parts = [], []
        for i in np.unique(policy_idx):
            sel = np.flatnonzero(policy_idx == i)
            arm_knobs = jax.tree.map(lambda x: np.asarray(x)[sel], knobs)
            parts.append(self.tap(self.cfg.policies[i], chains_idx[sel], arm_knobs, seed, protocol=protocol,
                                  batch=len(sel),
                                  splits=None if splits is None else np.asarray(splits)[sel],
                                  reset_ids=reset_ids[sel], env=env, labels=labels))
            order.append(sel)
        return merge_records(parts, np.concatenate(order))

    def base(self, p: str, chains_idx, seed: int, protocol=None, splits=None) -> rollout.Record:
        """The base policy alone (its own compiled rollout: no candidates drawn or scored)."""
        m = self.models.policies[p]
        return self.run(f"base-{p}", rollout.policy_decider(m.config), m, chains_idx, np.full(len(chains_idx), seed),
                        protocol=protocol, splits=splits, reset_ids=np.asarray(chains_idx))


def merge_records(parts: list[rollout.Record], order: np.ndarray) -> rollout.Record:
    """Records of disjoint sub-batches as one: environment order[j] of the result is the j-th
    environment of the concatenated parts (per-environment leaves have B on axis 0; aux and trace,
    stacked over decisions / steps, on axis 1)."""
    inv = np.argsort(order)

    def cat(axis):
        return lambda *xs: np.take(np.concatenate([np.asarray(x) for x in xs], axis=axis), inv, axis=axis)

    first = parts[0]
    return rollout.Record(*[jax.tree.map(cat(1 if f in ("aux", "trace") else 0), *[getattr(r, f) for r in parts])
                      for f in first._fields])


def arm_completions(rec: rollout.Record, sizes: list[int]) -> list[np.ndarray]:
    out, i = [], 0
    for s in sizes:
        out.append(rec.completed[i:i + s])
        i += s
    return out


def base_knobs(n: int, k: int | None = None) -> Any:
    """The base policy as an arm of the TapSampling decider: the mean of one active candidate, the
    policy's first draw."""
    return rollout.knobs_for(n, 0.0, 1, rule=MEAN)

