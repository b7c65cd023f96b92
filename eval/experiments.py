"""The paper's experiments on the tabletop suite, each one command: JSON + a markdown table + a PNG plot.

    python -m eval.experiments tiny                      # CPU: every experiment on runs/tiny, small counts
    python -m eval.experiments default --models runs/default --only main_table sampling_ablation
    python -m eval.report                                # results/*.json -> results/REPORT.md

Names (`--only`): main_table, sampling_ablation, mmd, ood_verification, step_count, candidate_count,
latent_dim, retry_bound, diagnosis, soak. Models come from a training run root (<models>/<stage>/
checkpoints, as `python -m train.all` writes) or a set of exported files (<models>/<stage>.npz,
`tapjax.pretrained`). Counts come from the preset (`configs.ExperimentCounts`); each is overridable.

Every decision goes through `tapjax.make_sample_and_select` (`tapjax.rollout.tap_decider`); arms
that differ only in the per-environment `tapjax.Knobs` (threshold, active candidates, sampler,
score sign) and the instruction split share one compiled rollout and one batch. The base policy
is the arm with one active candidate (the first policy draw) and a threshold no score passes.
Thresholds are tuned on held-out chains (evaluation-set indices >= 1000, never evaluated); the
evaluation uses chains 0 .. chains - 1, every arm on the same chains with the same reset keys.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import time
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro

import configs
from eval import stats
from tapjax import checkpoint, cli, envs, metrics, policies as pol_lib, pretrained, progress, timing
from tapjax import rollout as R
from tapjax.config import STRATEGIES, SamplerConfig
from tapjax.data.chunks import episode_arrays, split_episodes
from tapjax.inference import TapModels, make_sample_and_select
from tapjax.sampling import sample_policy
from tapjax.training import data as train_data

EXPERIMENTS = ("main_table", "single_task", "sampling_ablation", "mmd", "ood_verification", "step_count", "candidate_count",
               "latent_dim", "retry_bound", "diagnosis", "label_ranking", "soak")
POLICIES = ("flow", "token")
PRESETS = configs.NAMES
SPLITS = ("train", "eval")  # seen and held-out instruction paraphrases
OOD_BINS = [-0.20, -0.16, -0.12, -0.08, -0.04, 0.0, 0.04, 0.08, 0.12, 0.16, 0.20]
NUM_HELD_OUT = 1024  # chains 1000 .. 2023 of the seeded set: threshold tuning only
PAPER_THRESHOLD = 0.08
# The selection rules every experiment's decider compiles (Knobs.rule indexes them): the paper's
# threshold rule, the uniform mean (the ensemble baselines) and the top-scored candidate.
RULES = ("threshold", "mean", "greedy")
THRESHOLD, MEAN, GREEDY = range(3)
VERIFIERS = ("demo", "sim")  # the verifiers' label sources (tapjax.pretrained.VERIFIER_STAGES)
DIAGNOSIS_THRESHOLDS = (0.0, 0.04, PAPER_THRESHOLD)  # the diagnosis reports what each keeps of the probe's scores


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """The paper's experiments on the tabletop suite; counts left at None come from the preset."""

    preset: tyro.conf.Positional[Literal[PRESETS]] = "tiny"  # counts and sizes: tiny (CPU) or default (GPU)
    models: pathlib.Path | None = None  # a shipped set's name, a train.all root or a folder of exports (default runs/<preset>)
    data: str | None = None  # the demonstrations (OOD, MMD states, latent sweep); default <models>/demos
    out: pathlib.Path = pathlib.Path("results")  # where <experiment>.{json,md,png} are written
    only: tuple[Literal[EXPERIMENTS], ...] = ()  # experiments to run (default: all)
    policies: tuple[Literal[POLICIES], ...] = POLICIES  # base policies evaluated
    protocol: Literal[R.PROTOCOLS] = "hi3"  # the headline execution protocol
    second_protocol: Literal[R.PROTOCOLS] | None = None  # main_table: a second protocol, seen instructions only
    verifiers: tuple[Literal[VERIFIERS], ...] = ("demo",)  # verifiers compared, by label source (demo: the paper's)
    tuning_from: pathlib.Path | None = None  # main_table: reuse this main_table.json's tuning and keep its other rows
    sim_labels: pathlib.Path | None = None  # label_ranking: a sim-label file (`python -m train.sim_labels`)
    sim_split_seed: int = 0  # label_ranking: the verifier trainer's split_seed (its held-out states)
    sim_val_fraction: float = 0.1  # label_ranking: the verifier trainer's sim_val_fraction
    main_splits: tuple[Literal[SPLITS], ...] = SPLITS  # main_table: instruction splits (train: seen, eval: held-out)
    task_episodes: int | None = None  # single_task: episodes per task and split
    execute: int = 5  # the "chunk" protocol's actions per decision
    chains: int | None = None  # main_table and soak: evaluation chains per arm
    ablation_chains: int | None = None  # chains per arm of the ablations and the diagnosis's chain part
    tune_chains: int | None = None  # held-out chains (indices >= 1000) for threshold tuning
    thresholds: tuple[float, ...] | None = None  # the tuning grid (one value: no tuning run)
    num_policy: int = 4  # N: policy draws per decision
    num_samples: int | None = None  # M of the main arm (default: the preset's sampler)
    sample_counts: tuple[int, ...] | None = None  # candidate_count: the candidate counts n = N + M swept
    latents: tuple[int, ...] | None = None  # latent_dim: the latent sizes of the VAEs trained
    latent_steps: int | None = None  # latent_dim: training steps of each VAE
    mmd_states: int | None = None  # mmd: states
    mmd_samples: int | None = None  # mmd: samples per state and sampler
    step_count_k: int = 8  # step_count: policy chunks scored per decision
    retries: int = 4  # retry_bound: retries per chain
    diagnosis_states: int | None = None  # diagnosis: probe states (a multiple of the 21 tasks)
    diagnosis_at: int = 4  # diagnosis: the forced decision of the probe
    soak_chains: int | None = None  # soak: chains in all
    max_steps: int | None = None  # control steps per subtask (default: the suite's 240)
    batch: int | None = None  # environments per rollout call (main-table arms run in one batch of their own)
    policy_batches: Literal["separate", "shared"] | None = None  # arms of several policies: own batches or one (default: the preset's)
    seed: int = 0  # the experiments' base seed


def resolved(cfg: ExperimentConfig) -> ExperimentConfig:
    preset = configs.get(cfg.preset)
    bad = sorted(set(cfg.only) - set(EXPERIMENTS))
    if bad:
        raise ValueError(f"only: unknown experiment(s) {bad}; known: {list(EXPERIMENTS)}")
    badp = sorted(set(cfg.policies) - set(POLICIES))
    if badp or not cfg.policies:
        raise ValueError(f"policies: unknown or no policy {badp or list(cfg.policies)}; known: {list(POLICIES)}")
    for p in (cfg.protocol, cfg.second_protocol):
        if p is not None and p not in R.PROTOCOLS:
            raise ValueError(f"protocol: expected one of {R.PROTOCOLS}, got {p!r}")
    badv = sorted(set(cfg.verifiers) - set(VERIFIERS))
    if badv or not cfg.verifiers:
        raise ValueError(f"verifiers: unknown or no verifier {badv or list(cfg.verifiers)}; known: {list(VERIFIERS)}")
    if not cfg.main_splits or set(cfg.main_splits) - set(SPLITS):
        raise ValueError(f"main_splits: expected some of {SPLITS}, got {cfg.main_splits}")
    counts = dataclasses.asdict(preset.experiments)
    fill = {k: v for k, v in counts.items() if hasattr(cfg, k) and getattr(cfg, k) is None}
    if cfg.num_samples is None:
        fill["num_samples"] = preset.sampler.num_samples
    cfg = dataclasses.replace(cfg, **fill)
    if cfg.policy_batches not in ("separate", "shared"):
        raise ValueError(f"policy_batches: expected 'separate' or 'shared', got {cfg.policy_batches!r}")
    if cfg.models is None:
        cfg = dataclasses.replace(cfg, models=pathlib.Path("runs") / cfg.preset)
    if cfg.data is None:
        cfg = dataclasses.replace(cfg, data=str(cfg.models / "demos"))
    return cfg


# ---- models ----

def load_models(root: pathlib.Path, policies: tuple[str, ...], env) -> pretrained.Pretrained:
    """The models under `root` (a training root, exported files or a shipped set's name), checked
    against the suite's spaces and each other (`tapjax.pretrained.load_models`)."""
    return pretrained.load_models(root, policies, env)


# ---- the runner: compiled rollouts cached per (decider, env, protocol) ----

class Runner:
    def __init__(self, cfg: ExperimentConfig, models: pretrained.Pretrained):
        self.cfg, self.models = cfg, models
        over = {"instructions": "eval"} if cfg.max_steps is None else {"instructions": "eval", "max_steps": cfg.max_steps}
        self.chain_env = envs.TabletopChain(envs.TabletopConfig(**over), num_chains=1000 + NUM_HELD_OUT)
        self.task_env = envs.make("tabletop", **over)
        self.mesh = R.env_mesh()
        self._runs: dict = {}
        self.timings: dict[str, float] = {}
        self.partial = lambda name, out: None  # writes an experiment's results so far (set by `run`)

    def sampler(self, num_samples: int | None = None, strategy="posterior") -> SamplerConfig:
        """N = cfg.num_policy, M = num_samples (default cfg.num_samples)."""
        m = self.cfg.num_samples if num_samples is None else num_samples
        return SamplerConfig(num_policy=self.cfg.num_policy, num_samples=m, strategy=strategy, rule=RULES,
                             gripper_dims=(-1,))

    def tap_models(self, vae=None, labels: str = "demo") -> TapModels:
        """TapModels with the verifier of `labels` and the shipped VAE (or `vae`)."""
        tapm = self.models.with_verifier(labels)
        return tapm if vae is None else TapModels(tapm.verifier, vae)

    def run(self, name: str, decide, params, task_arg, seeds, knobs=None, env="chain", protocol: str | None = None,
            label: str | None = None, batch: int | None = None, reset_ids=None, splits=None) -> R.Record:
        """Runs episodes with the rollout compiled for `name` (one per decider and protocol: arms
        that differ in knobs, splits or same-shaped params reuse it)."""
        protocol = protocol or self.cfg.protocol
        key = (name, env, protocol)
        e = self.chain_env if env == "chain" else self.task_env
        if key not in self._runs:
            self._runs[key] = R.make_rollout(e, decide, R.rollout_config(e, protocol, self.cfg.execute, env == "chain"))
        if splits is None:  # the default split spelled out: one input structure for every arm, one reset compile
            splits = np.full(len(task_arg), e.default_split)
        t0 = time.perf_counter()
        rec = R.run_batched(self._runs[key], params, np.asarray(task_arg), np.asarray(seeds), knobs,
                            batch or self.cfg.batch, self.mesh, reset_ids=reset_ids, splits=splits)
        label = label or f"{name}-{protocol}"
        self.timings[label] = self.timings.get(label, 0.0) + time.perf_counter() - t0
        print(f"  [{label}] {len(task_arg)} episodes, {time.perf_counter() - t0:.1f} s", flush=True)
        return rec

    def tap(self, p: str, chains_idx, knobs, seed: int, vae=None, num_samples=None, strategy="posterior",
            protocol=None, batch=None, splits=None, reset_ids=None, env="chain", labels="demo") -> R.Record:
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
        tapm = self.tap_models(vae, labels)
        label = None if vae is None else f"{name}-z{vae.config.latent_dim}"
        return self.run(name, R.tap_decider(sc, m.config), (m, tapm), chains_idx, np.full(len(chains_idx), seed),
                        knobs, env=env, protocol=protocol, label=label, batch=batch, splits=splits,
                        reset_ids=np.asarray(chains_idx) if reset_ids is None else reset_ids)

    def shared(self, chains_idx, knobs, policy_idx, seed: int, strategies=None, vae=None, protocol=None, splits=None,
               env="chain", reset_ids=None, labels="demo") -> R.Record:
        """cfg.policy_batches "shared": environment i runs policy cfg.policies[policy_idx[i]] with
        strategy strategies[knobs.sampler[i]] (default: self.sampler()'s) in the one compiled
        rollout that holds every policy and every strategy (a vmapped select runs all branches,
        each environment keeps its own), in batches of cfg.batch: one compile per env and protocol."""
        chains_idx = np.asarray(chains_idx)
        strategies = self.sampler().strategies if strategies is None else strategies
        ms = tuple(self.models.policies[q] for q in self.cfg.policies)
        to_all = np.asarray([STRATEGIES.index(x) for x in strategies], np.int32)
        kn = {**knobs._replace(sampler=to_all[np.asarray(knobs.sampler)])._asdict(),
              "policy": np.asarray(policy_idx).astype(np.int32)}
        dec = R.tap_decider(dataclasses.replace(self.sampler(), strategy=STRATEGIES), tuple(m.config for m in ms))
        tapm = self.tap_models(vae, labels)
        name = f"tap-{'+'.join(self.cfg.policies)}"
        label = None if vae is None else f"{name}-{protocol or self.cfg.protocol}-z{vae.config.latent_dim}"
        return self.run(name, dec, (ms, tapm), chains_idx, np.full(len(chains_idx), seed), kn, env=env,
                        protocol=protocol, label=label, splits=splits,
                        reset_ids=chains_idx if reset_ids is None else np.asarray(reset_ids))

    def tap_all(self, chains_idx, knobs, policy_idx, seed: int, protocol=None, splits=None, env="chain",
                reset_ids=None, labels="demo") -> R.Record:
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
            kn = jax.tree.map(lambda x: np.asarray(x)[sel], knobs)
            parts.append(self.tap(self.cfg.policies[i], chains_idx[sel], kn, seed, protocol=protocol, batch=len(sel),
                                  splits=None if splits is None else np.asarray(splits)[sel],
                                  reset_ids=reset_ids[sel], env=env, labels=labels))
            order.append(sel)
        return merge_records(parts, np.concatenate(order))

    def base(self, p: str, chains_idx, seed: int, protocol=None, splits=None) -> R.Record:
        """The base policy alone (its own compiled rollout: no candidates drawn or scored)."""
        m = self.models.policies[p]
        return self.run(f"base-{p}", R.policy_decider(m.config), m, chains_idx, np.full(len(chains_idx), seed),
                        protocol=protocol, splits=splits, reset_ids=np.asarray(chains_idx))


def merge_records(parts: list[R.Record], order: np.ndarray) -> R.Record:
    """Records of disjoint sub-batches as one: environment order[j] of the result is the j-th
    environment of the concatenated parts (per-environment leaves have B on axis 0; aux and trace,
    stacked over decisions / steps, on axis 1)."""
    inv = np.argsort(order)

    def cat(axis):
        return lambda *xs: np.take(np.concatenate([np.asarray(x) for x in xs], axis=axis), inv, axis=axis)

    first = parts[0]
    return R.Record(*[jax.tree.map(cat(1 if f in ("aux", "trace") else 0), *[getattr(r, f) for r in parts])
                      for f in first._fields])


def _arms(rec: R.Record, sizes: list[int]) -> list[np.ndarray]:
    out, i = [], 0
    for s in sizes:
        out.append(rec.completed[i:i + s])
        i += s
    return out


def base_knobs(n: int, k: int | None = None) -> Any:
    """The base policy as an arm of the TapSampling decider: the mean of one active candidate, the
    policy's first draw."""
    return R.knobs_for(n, 0.0, 1, rule=MEAN)


# ---- experiments ----

def tune_thresholds(rn: Runner) -> dict:
    """Per policy and verifier, the threshold of cfg.thresholds with the best average length on the
    held-out chains (indices >= 1000, never evaluated; seen instructions, the headline protocol);
    each verifier's arms of every policy and threshold in one batch. tuning[p]["threshold"] is the
    demonstration verifier's (or the first compared one's); tuning[p]["by_verifier"][v] each one's."""
    c = rn.cfg
    k = c.num_policy + c.num_samples
    held = 1000 + np.arange(c.tune_chains)
    out = {p: {"held_out_chains": 0 if len(c.thresholds) == 1 else len(held), "split": "train",
               "protocol": c.protocol, "by_verifier": {}} for p in c.policies}
    for v in c.verifiers:
        if len(c.thresholds) == 1:  # nothing to choose: no tuning run
            for p in c.policies:
                out[p]["by_verifier"][v] = {"threshold": c.thresholds[0], "avg_len": {}}
            continue
        arms = [(p, t) for p in c.policies for t in c.thresholds]
        kn = R.cat_knobs([R.knobs_for(len(held), t, k, rule=THRESHOLD) for _, t in arms])
        which = np.concatenate([np.full(len(held), c.policies.index(p)) for p, _ in arms])
        rec = rn.tap_all(np.tile(held, len(arms)), kn, which, c.seed + 100, splits=np.zeros(len(held) * len(arms), int),
                         labels=v)
        lens = {arm: float(x.mean()) for arm, x in zip(arms, _arms(rec, [len(held)] * len(arms)))}
        for p in c.policies:
            best = max(c.thresholds, key=lambda t: (lens[(p, t)], -t))
            out[p]["by_verifier"][v] = {"threshold": best, "avg_len": {str(t): lens[(p, t)] for t in c.thresholds}}
    for p in c.policies:
        first = out[p]["by_verifier"]["demo" if "demo" in c.verifiers else c.verifiers[0]]
        out[p].update(threshold=first["threshold"], avg_len=first["avg_len"])
    return out


# The attribution table's arms: (name, what it is, rule, active candidates: "1", "N" or "K",
# threshold: None, "paper" or "tuned", whether it reads the verifier).
ARMS = (
    ("base", "the policy's first draw", MEAN, "1", None, False),
    ("policy_ensemble", "uniform mean of the N policy draws", MEAN, "N", None, False),
    ("posterior_ensemble", "uniform mean of all K candidates", MEAN, "K", None, False),
    ("top_scored", "the single top-scored of the K", GREEDY, "K", None, True),
    ("tap_m0", "TapSampling on the N policy draws alone (M = 0), tuned threshold", THRESHOLD, "N", "tuned", True),
    ("tap_0.08", "TapSampling (N + M), the paper's threshold 0.08", THRESHOLD, "K", "paper", True),
    ("tap_tuned", "TapSampling (N + M), threshold tuned on held-out chains", THRESHOLD, "K", "tuned", True),
)


def arm_name(arm: str, verifier: str) -> str:
    return arm if not dict((a[0], a[5]) for a in ARMS)[arm] else f"{arm}[{verifier}]"


def main_table(rn: Runner, res: dict) -> dict:
    """The attribution table: every policy x seen / held-out instructions x the arms of `ARMS` (the
    verifier's arms once per compared verifier), `chains` chains per arm on the same chains with the
    same reset keys, each verifier's arms of one instruction split in one batch of one compiled
    rollout (they differ only in `tapjax.Knobs`). Gains are paired: every arm over base, every
    verifier arm over the policy ensemble, and TapSampling (N + M) over TapSampling on the N policy
    draws alone. With cfg.second_protocol, the same for seen instructions under that protocol. The
    table is written after every split (`Runner.partial`); cfg.tuning_from reuses a tuning and keeps
    that file's other rows."""
    c = rn.cfg
    n, big_n, k = c.chains, c.num_policy, c.num_policy + c.num_samples
    evalc = np.arange(n)
    prior = json.loads(pathlib.Path(c.tuning_from).read_text()) if c.tuning_from else None
    if prior is not None:
        missing = [(p, v) for p in c.policies for v in c.verifiers
                   if v not in prior.get("tuning", {}).get(p, {}).get("by_verifier", {})]
        if missing:
            raise ValueError(f"tuning_from: {c.tuning_from} has no tuning for (policy, verifier) {missing}")
        tuning = {p: prior["tuning"][p] for p in c.policies}
    else:
        tuning = tune_thresholds(rn)
    active = {"1": 1, "N": big_n, "K": k}
    rows = dict(prior.get("rows", {})) if prior is not None and prior.get("chains") == n else {}
    records = {}
    out = {"rows": rows, "tuning": tuning, "num_policy": c.num_policy, "num_samples": c.num_samples,
           "protocol": c.protocol, "second_protocol": c.second_protocol, "chains": n, "verifiers": list(c.verifiers),
           "arm_descriptions": {a[0]: a[1] for a in ARMS}, "timings_s": rn.timings}
    arm_list = list(dict.fromkeys(["base", "policy_ensemble", "posterior_ensemble",
                                   *(arm_name(a[0], v) for v in c.verifiers for a in ARMS if a[5])]))
    protocols = [c.protocol] + ([c.second_protocol] if c.second_protocol else [])
    for proto in protocols:
        for s in (c.main_splits if proto == c.protocol else ("train",)):
            got: dict = {}
            for vi, v in enumerate(c.verifiers):
                arms = [a for a in ARMS if a[5] or vi == 0]  # verifier-free arms once, in the first batch
                cells = [(p, a) for p in c.policies for a in arms]

                def thr(p, a):
                    return {None: 0.0, "paper": PAPER_THRESHOLD, "tuned": tuning[p]["by_verifier"][v]["threshold"]}[a[4]]

                kn = R.cat_knobs([R.knobs_for(n, thr(p, a), active[a[3]], rule=a[2]) for p, a in cells])
                which = np.concatenate([np.full(n, c.policies.index(p)) for p, _ in cells])
                rec = rn.tap_all(np.tile(evalc, len(cells)), kn, which, c.seed, protocol=proto,
                                 splits=np.full(n * len(cells), SPLITS.index(s)), labels=v)
                for (p, a), comp in zip(cells, _arms(rec, [n] * len(cells))):
                    got[(p, arm_name(a[0], v))] = comp
            inst = "seen" if s == "train" else "held-out"
            for p in c.policies:
                g = {a: got[(p, a)] for a in arm_list}
                rows[f"{p}/{proto}/{inst}"] = {
                    "policy": p, "protocol": proto, "instructions": inst,
                    "arms": {a: stats.chain_stats(x) for a, x in g.items()},
                    "threshold_tuned": {v: tuning[p]["by_verifier"][v]["threshold"] for v in c.verifiers},
                    "gain_vs_base": {a: stats.paired_gain(g["base"], x) for a, x in g.items() if a != "base"},
                    "gain_vs_policy_ensemble": {a: stats.paired_gain(g["policy_ensemble"], x)
                                                for a, x in g.items() if "[" in a},
                    "gain_vs_tap_m0": {v: stats.paired_gain(g[arm_name("tap_m0", v)], g[arm_name("tap_tuned", v)])
                                       for v in c.verifiers}}
                if proto == c.protocol and s == "train":
                    records[p] = {"base": g["base"], "tap": g[arm_name("tap_tuned", c.verifiers[0])]}
            rn.partial("main_table", out)
    res["_records"] = records
    res["_thresholds"] = {p: tuning[p]["threshold"] for p in c.policies}
    res["_thresholds_by_verifier"] = {v: {p: tuning[p]["by_verifier"][v]["threshold"] for p in c.policies}
                                      for v in c.verifiers}
    return out


def single_task(rn: Runner, res: dict) -> dict:
    """Every policy x seen / held-out paraphrases x {base, + TapSampling}: success on each of the
    suite's tasks alone, `task_episodes` episodes per task, all in one batch (the headline
    protocol). Base and TapSampling start from the same states (paired); the threshold is the one
    the main table tuned when it ran first, else the paper's 0.08."""
    c = rn.cfg
    k = c.num_policy + c.num_samples
    tasks = rn.task_env.tasks
    n = c.task_episodes
    ids = np.repeat(np.arange(len(tasks)), n)
    reset = np.arange(len(ids))
    thr = {p: res.get("_thresholds", {}).get(p, PAPER_THRESHOLD) for p in c.policies}
    cells = [(p, s, arm) for p in c.policies for s in SPLITS for arm in ("base", "tap")]
    kn = R.cat_knobs([base_knobs(len(ids), k) if arm == "base" else R.knobs_for(len(ids), thr[p], k)
                      for p, _, arm in cells])
    which = np.concatenate([np.full(len(ids), c.policies.index(p)) for p, _, _ in cells])
    sp = np.concatenate([np.full(len(ids), SPLITS.index(s)) for _, s, _ in cells])
    rec = rn.tap_all(np.tile(ids, len(cells)), kn, which, c.seed + 200, splits=sp, env="task",
                     reset_ids=np.tile(reset, len(cells)))
    ok = dict(zip(cells, np.split(rec.success.astype(float), len(cells))))
    rows = {}
    for p in c.policies:
        for s in SPLITS:
            inst = "seen" if s == "train" else "held-out"
            row = {"policy": p, "instructions": inst, "threshold": thr[p], "episodes_per_task": n}
            for arm in ("base", "tap"):
                per = ok[(p, s, arm)].reshape(len(tasks), n)
                row[arm] = {"mean": float(per.mean()), "per_task": {t: float(per[i].mean()) for i, t in enumerate(tasks)}}
            row["gain"] = stats.paired_gain(ok[(p, s, "base")], ok[(p, s, "tap")])
            rows[f"{p}/{inst}"] = row
    for p in c.policies:
        rows[f"{p}/held-out"]["held_out_over_seen"] = {
            arm: rows[f"{p}/held-out"][arm]["mean"] / max(rows[f"{p}/seen"][arm]["mean"], 1e-9) for arm in ("base", "tap")}
    return {"rows": rows, "tasks": list(tasks), "protocol": c.protocol, "num_policy": c.num_policy,
            "num_samples": c.num_samples, "timings_s": dict(rn.timings)}


def _threshold(res: dict, rn: Runner, p: str, labels: str = "demo") -> float:
    """The threshold the main table tuned for policy p and the verifier of `labels` when it ran
    first (or its earlier run's, `run`), else the paper's 0.08."""
    return res.get("_thresholds_by_verifier", {}).get(labels, {}).get(p, PAPER_THRESHOLD)


def _base_records(res: dict, rn: Runner, p: str, n: int) -> np.ndarray:
    rec = res.get("_records", {}).get(p, {}).get("base")
    if rec is not None and len(rec) >= n:
        return rec[:n]
    return rn.tap(p, np.arange(n), base_knobs(n, rn.cfg.num_policy + rn.cfg.num_samples), rn.cfg.seed).completed


def sampling_ablation(rn: Runner, res: dict) -> dict:
    c = rn.cfg
    p = c.policies[0]
    n = c.ablation_chains
    k = c.num_policy + c.num_samples
    thr = _threshold(res, rn, p)
    idx = np.arange(n)
    kn = R.cat_knobs([R.knobs_for(n, thr, k, sampler=0), R.knobs_for(n, thr, k, sampler=1)])
    g, post = _arms(rn.tap(p, np.tile(idx, 2), kn, c.seed, strategy=("gaussian", "posterior")), [n, n])
    pol = rn.tap(p, idx, R.knobs_for(n, thr, k), c.seed, strategy="policy").completed
    none = _base_records(res, rn, p, n)
    lat = decision_latency(rn, p)
    arms = {"none": none, "gaussian": g, "posterior": post, "policy": pol}
    return {"policy": p, "threshold": thr, "candidates": k,
            "arms": {a: dict(stats.chain_stats(v), latency_ms=lat[a]) for a, v in arms.items()},
            "gains": {a: stats.paired_gain(none, v) for a, v in arms.items() if a != "none"},
            # the paper's ordering, policy >= posterior >= Gaussian, paired on the same chains
            "pairs": {"posterior_vs_gaussian": stats.paired_gain(g, post),
                      "policy_vs_posterior": stats.paired_gain(post, pol)}}


def decision_latency(rn: Runner, p: str, b: int = 1) -> dict[str, float]:
    """Per-decision latency (one environment) of each sampling strategy, each compiled alone."""
    m = rn.models.policies[p]
    env = rn.chain_env
    s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), b), jnp.zeros((b,), jnp.int32))
    obs, ins = s.obs["state"], s.obs["instruction"]
    out = {}
    base = jax.jit(lambda pm, o, t, key: R.policy_decider(m.config)(pm, o, t, key)[0])
    out["none"] = timing.time_fn(base, m, obs, ins, jax.random.key(1))["median_ms"]
    for strategy in ("gaussian", "posterior", "policy"):
        dec = R.tap_decider(rn.sampler(strategy=strategy), m.config)
        kn = jax.tree.map(jnp.asarray, R.knobs_for(b, 0.0, dec.num_candidates))
        fn = jax.jit(lambda params, o, t, key, kn, dec=dec: dec(params, o, t, key, kn)[0])
        out[strategy] = timing.time_fn(fn, (m, rn.models.tap), obs, ins, jax.random.key(1), kn)["median_ms"]
    return out


def _held_arrays(cfg: ExperimentConfig, vc):
    eps = train_data.load_episodes(cfg.data, vc.horizon)
    _, val = split_episodes(eps, 0.1, 0)  # the verifier's own split (its trainer's defaults): held out
    return val, jax.tree.map(jnp.asarray, episode_arrays(val, vc.backbone.encoder))


def _action_pool(cfg: ExperimentConfig, vc) -> jax.Array:
    """Every held-out action, episode after episode: random chunks are windows of it."""
    val, arr = _held_arrays(cfg, vc)
    return jnp.concatenate([arr["actions"][i, :int(arr["length"][i])] for i in range(len(val))])


def ood_chunks(cfg: ExperimentConfig, vc, per: int = 16):
    """(obs (S, O), instruction (S, E), ProgressSamples, OODChunks) on the held-out demonstrations:
    `per` progress samples per episode and their `progress.ood_variants`."""
    val, arr = _held_arrays(cfg, vc)

    def one(actions, length, key):
        return progress.progress_samples(actions, key, num_pairs=per, horizon=vc.horizon, length=length)

    s = jax.vmap(one)(arr["actions"], arr["length"], jax.random.split(jax.random.key(cfg.seed), len(val)))
    flat = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731
    obs = flat(jnp.take_along_axis(arr["obs"], s.start[..., None], axis=1))
    s = progress.ProgressSamples(*(flat(x) for x in s))
    ood = progress.ood_variants(s, jax.random.key(cfg.seed + 1), _action_pool(cfg, vc))
    return obs, jnp.repeat(arr["instruction"], per, axis=0), s, ood


def ood_verification(rn: Runner, res: dict) -> dict:
    """App. D: each verifier's scores of forward, half-speed, backward, random and corrupted chunks
    of the held-out demonstrations (one batch of states x chunk types per verifier), their
    histogram in the paper's bins and the share of bad chunks the paper's threshold filters. The
    top-level keys are the first verifier's; `by_verifier` holds every one."""
    c = rn.cfg
    vc = rn.models.tap.verifier.config
    obs, ins, s, ood = ood_chunks(c, vc)
    score = jax.jit(lambda m, o, t, a: m.module()(o, t, a[:, None], "shared")[:, 0])
    thr = PAPER_THRESHOLD
    edges = np.array([-np.inf] + OOD_BINS + [np.inf])
    bad = ("backward", "random", "corrupted")
    by = {}
    for v in c.verifiers:
        ver = rn.models.with_verifier(v).verifier
        cell = {"mean": {}, "histogram": {}, "above_threshold": {}}
        for name in progress.OODChunks._fields:
            x = np.asarray(score(ver, obs, ins, getattr(ood, name)))
            cell["mean"][name] = float(x.mean())
            h, _ = np.histogram(x, edges)
            cell["histogram"][name] = (h / len(x)).tolist()
            cell["above_threshold"][name] = float((x > thr).mean())
        cell["filtered_at_threshold"] = float(np.mean([1 - cell["above_threshold"][b] for b in bad]))
        by[v] = cell
    out = dict(by[c.verifiers[0]], samples=int(obs.shape[0]), threshold=thr, by_verifier=by)
    out["bins"] = ["< -0.20"] + [f"[{a:.2f}, {b:.2f})" for a, b in zip(OOD_BINS[:-1], OOD_BINS[1:])] + [">= 0.20"]
    out["label_scale"] = {"mean_forward_target": float(np.asarray(s.positive_target).mean())}
    return out


def mmd_experiment(rn: Runner, res: dict) -> dict:
    """MMD of each sampler's draws (built on N policy chunks, through `sample_and_select`) to fresh
    policy samples, on held-out demonstration states."""
    c = rn.cfg
    p = c.policies[0]
    m = rn.models.policies[p]
    vc = rn.models.tap.verifier.config
    val, arr = _held_arrays(c, vc)
    arr = jax.tree.map(np.asarray, arr)
    rng = np.random.default_rng(c.seed)
    e = rng.integers(0, len(val), c.mmd_states)
    t = (rng.random(c.mmd_states) * (arr["length"][e] - 1)).astype(int)
    obs, ins = jnp.asarray(arr["obs"][e, t]), jnp.asarray(arr["instruction"][e])
    stats_ = rn.models.meta[f"policy-{p}"].get("extra", {}).get("action_stats")
    mean = jnp.asarray(stats_["mean"]) if stats_ else 0.0
    std = jnp.maximum(jnp.asarray(stats_["std"]), 1e-3) if stats_ else 1.0
    n = c.mmd_samples
    gammas = [2.0, 4.0, 6.0, 8.0, 10.0]
    fn = pol_lib.policy_fn(m.config)
    sas = make_sample_and_select(SamplerConfig(num_policy=c.num_policy, num_samples=n, strategy=("gaussian", "posterior"),
                                               gripper_dims=()), fn)

    @jax.jit
    def per_state(pm, tap, o, tk, key):
        k1, k2 = jax.random.split(key)
        ref = sample_policy(fn, pm, o[None], tk[None], k1, n)[0]  # (n, H, A): the reference policy samples
        first = ref[None, :c.num_policy]  # both samplers are built on the first N policy chunks
        draw = lambda which: sas(tap, o[None], tk[None], k2, first, pm, jax.tree.map(  # noqa: E731
            jnp.asarray, R.knobs_for(1, 0.0, c.num_policy + n, sampler=which))).candidates[0, c.num_policy:]
        # Normalised chunks: each dim standardised by the training actions' statistics, and the
        # squared distance averaged over the H x A entries (so gamma reads per entry).
        norm = lambda x: ((x - mean) / std).reshape(n, -1) / jnp.sqrt(x.shape[1] * x.shape[2])  # noqa: E731
        r, gg, pp = norm(ref), norm(draw(0)), norm(draw(1))
        ref2 = norm(sample_policy(fn, pm, o[None], tk[None], jax.random.fold_in(k1, 7), n)[0])
        return (jnp.stack([metrics.mmd(gg, r, gm) for gm in gammas]),
                jnp.stack([metrics.mmd(pp, r, gm) for gm in gammas]),
                jnp.stack([metrics.mmd(ref2, r, gm) for gm in gammas]))

    keys = jax.random.split(jax.random.key(c.seed + 5), c.mmd_states)
    g, post, floor = (np.asarray(x) for x in jax.lax.map(lambda a: per_state(m, rn.models.tap, *a), (obs, ins, keys)))
    return {"gamma": gammas, "gaussian": g.mean(0).tolist(), "posterior": post.mean(0).tolist(),
            "policy_vs_policy": floor.mean(0).tolist(), "states": int(c.mmd_states), "samples": int(n),
            "policy": p, "states_from": "held-out demonstration frames"}


def step_count(rn: Runner, res: dict) -> dict:
    """Fig. 5: k policy chunks per decision, the highest- or the lowest-scored one executed (both
    arms in one batch), per verifier; steps per completed subtask and the chains' lengths. The
    top-level keys are the first verifier's; `by_verifier` holds every one."""
    c = rn.cfg
    p = c.policies[0]
    n = c.ablation_chains
    idx = np.arange(n)
    kn = R.cat_knobs([R.knobs_for(n, 0.0, c.step_count_k, sign=1.0, rule=GREEDY),
                      R.knobs_for(n, 0.0, c.step_count_k, sign=-1.0, rule=GREEDY)])
    by = {}
    for v in c.verifiers:
        rec = rn.tap(p, np.tile(idx, 2), kn, c.seed, strategy="policy", labels=v)
        cell = {}
        for j, arm in enumerate(("high", "low")):
            sl = slice(j * n, (j + 1) * n)
            comp, steps = rec.completed[sl], rec.steps_at[sl]
            done = np.arange(5)[None, :] < comp[:, None]
            cell[arm] = {"mean_steps": float(steps[done].mean()) if done.any() else float("nan"),
                         "success": float((comp >= 1).mean()), **stats.chain_stats(comp)}
        cell["high_vs_low"] = stats.paired_gain(rec.completed[n:], rec.completed[:n])
        by[v] = cell
    return dict(by[c.verifiers[0]], policy=p, k=c.step_count_k, candidates_compiled=c.num_policy + c.num_samples,
                by_verifier=by)


def candidate_count(rn: Runner, res: dict) -> dict:
    """App. G: average length against the number of candidates n = N policy draws + (n - N)
    posterior samples, per verifier, at its tuned threshold; gains paired against n = N (M = 0,
    TapSampling on the policy's own draws) where that n is in the sweep."""
    c = rn.cfg
    p = c.policies[0]
    n = c.ablation_chains
    idx = np.arange(n)
    k_main = c.num_policy + c.num_samples
    groups = [[s for s in c.sample_counts if s <= k_main], [s for s in c.sample_counts if s > k_main]]
    out = {"policy": p, "num_policy": c.num_policy, "by_verifier": {}}
    for v in c.verifiers:
        thr = _threshold(res, rn, p, v)
        got = {}
        for g in groups:
            if not g:
                continue
            kmax = k_main if max(g) <= k_main else max(g)
            kn = R.cat_knobs([R.knobs_for(n, thr, s, rule=THRESHOLD) for s in g])
            rec = rn.tap(p, np.tile(idx, len(g)), kn, c.seed, num_samples=kmax - c.num_policy, labels=v)
            got.update(zip(g, _arms(rec, [n] * len(g))))
        cell = {"threshold": thr, "n": [int(x) for x in got], "avg_len": [], "avg_len_ci": [], "gain_vs_m0": []}
        for x, comp in got.items():
            st = stats.chain_stats(comp)
            cell["avg_len"].append(st["avg_len"])
            cell["avg_len_ci"].append(st["avg_len_ci"])
            cell["gain_vs_m0"].append(stats.paired_gain(got[c.num_policy], comp) if c.num_policy in got else None)
        out["by_verifier"][v] = cell
    first = out["by_verifier"][c.verifiers[0]]
    out.update(threshold=first["threshold"], n=first["n"], avg_len=first["avg_len"], avg_len_ci=first["avg_len_ci"])
    out["base_avg_len"] = float(_base_records(res, rn, p, n).mean())
    return out


def latent_dim(rn: Runner, res: dict) -> dict:
    from tapjax.training import vae as vae_train

    c = rn.cfg
    p = c.policies[0]
    n = c.ablation_chains
    thr = _threshold(res, rn, p)
    k = c.num_policy + c.num_samples
    root = c.models / "vae-latent"
    out = {"policy": p, "latent": [], "val_recon": [], "avg_len": [], "avg_len_ci": []}
    base_cfg = configs.training("vae", c.preset)
    for d in c.latents:
        sub = root / f"latent_{d}"
        if (sub / "summary.json").exists():
            summary = json.loads((sub / "summary.json").read_text())
        else:
            tc = dataclasses.replace(base_cfg, data=c.data, out=sub, model=dataclasses.replace(base_cfg.model, latent_dim=d),
                                     optim=dataclasses.replace(base_cfg.optim, steps=c.latent_steps,
                                                               steps_per_call=math.gcd(base_cfg.optim.steps_per_call,
                                                                                       c.latent_steps),
                                                               warmup_steps=min(base_cfg.optim.warmup_steps,
                                                                                c.latent_steps // 10),
                                                               eval_every=c.latent_steps,
                                                               checkpoint_every=c.latent_steps))
            summary = vae_train.train(tc)
        vae, _ = checkpoint.load_model(sub / "checkpoints")
        comp = rn.tap(p, np.arange(n), R.knobs_for(n, thr, k), c.seed, vae=vae).completed
        st = stats.chain_stats(comp)
        out["latent"].append(int(d))
        out["val_recon"].append(float(summary.get("val_recon_mse", float("nan"))))
        out["avg_len"].append(st["avg_len"])
        out["avg_len_ci"].append(st["avg_len_ci"])
    out["vae_steps"] = c.latent_steps
    return out


def retry_bound(rn: Runner, res: dict) -> dict:
    """Trajectory-level pass@(n+1) with an oracle: of n + 1 independent attempts at a chain (each
    from the chain's clean initial scene), the best one counts."""
    c = rn.cfg
    p = c.policies[0]
    n = c.ablation_chains
    idx = np.arange(n)
    k = c.num_policy + c.num_samples
    attempts = [_base_records(res, rn, p, n)]
    rec = rn.tap(p, np.tile(idx, c.retries), base_knobs(n * c.retries, k), c.seed + 1000,
                 reset_ids=np.tile(idx, c.retries) + 10_000 * np.repeat(np.arange(1, c.retries + 1), n))
    attempts += _arms(rec, [n] * c.retries)
    a = np.stack(attempts)  # (retries + 1, n)
    best = np.maximum.accumulate(a, axis=0)
    first_fail = a[0] < 5
    return {"policy": p, "retries": list(range(c.retries + 1)), "avg_len": best.mean(1).tolist(),
            "avg_len_ci": [list(stats.bootstrap_ci(b)) for b in best],
            "success_at": [[float((b >= i).mean()) for i in range(1, 6)] for b in best],
            "chains_improved_by_one_retry": float((best[min(1, c.retries)] > a[0])[first_fail].mean())
            if first_fail.any() else 0.0}


def diagnosis(rn: Runner, res: dict) -> dict:
    """Does each verifier rank TapSampling's candidates by their real outcome, and what does a
    threshold keep?

    Probe: S single-task states (all tasks), reached by the base policy after `diagnosis_at`
    decisions; from each, K + V copies execute candidate r (r < K) or the chunk each of the V
    verifiers' threshold rule selects, once, then the base policy to the end of the episode
    (outcome: task success). The pool is drawn once; every verifier scores the same candidates.
    Along chains: `ablation_chains` evaluation chains (protocol `hi3`, seen instructions) per
    verifier and threshold of DIAGNOSIS_THRESHOLDS; the kept candidates of every decision taken
    while the chain ran (the rollout's `num_kept`, `live`)."""
    c = rn.cfg
    p = c.policies[0]
    m = rn.models.policies[p]
    k = c.num_policy + c.num_samples
    vs = list(c.verifiers)
    thr = {v: _threshold(res, rn, p, v) for v in vs}
    tasks = len(rn.task_env.tasks)
    s = max(1, c.diagnosis_states // tasks) * tasks if c.diagnosis_states >= tasks else c.diagnosis_states
    task_ids = np.arange(s) % tasks
    reps = k + len(vs)
    group = np.repeat(np.arange(s), reps)
    base = R.knobs_for(s * reps, thr[vs[0]], k, rule=THRESHOLD)._replace(
        threshold=np.repeat(np.full(s, thr[vs[0]], np.float32), reps))
    kn = {**base._asdict(), "group": group.astype(np.int32), "replica": np.tile(np.arange(reps), s).astype(np.int32),
          "force_at": np.full(s * reps, c.diagnosis_at, np.int32)}
    tap = R.tap_decider(rn.sampler(), m.config)
    dec = R.probe_decider(tap, m.config, num_extra=len(vs) - 1)
    extra = tuple(rn.models.with_verifier(v).verifier for v in vs[1:])
    # The K + V copies of a state share its reset key (reset id = its group) and one batch.
    rec = rn.run(f"probe-{p}-v{len(vs)}", dec, (m, rn.tap_models(labels=vs[0]), extra), np.repeat(task_ids, reps),
                 np.full(s * reps, c.seed + 77), kn, env="task", batch=s * reps, reset_ids=group, protocol="chunk")
    ok = rec.success.reshape(s, reps).astype(float)
    scores = rec.aux["forced_scores"].sum(0).reshape(s, reps, len(vs), k)[:, 0]  # (S, V, K): the same in every copy
    cand_ok = ok[:, :k]
    varied = cand_ok.min(1) < cand_ok.max(1)
    out = {"policy": p, "states": int(s), "candidates": k, "forced_at_step": c.diagnosis_at * c.execute,
           "verifiers": vs, "states_with_varied_outcomes": int(varied.sum()),
           "success": {"mean_candidate": float(cand_ok.mean()), "policy_first_chunk": float(cand_ok[:, 0].mean()),
                       "policy_chunks": float(cand_ok[:, :c.num_policy].mean()),
                       "posterior_samples": float(cand_ok[:, c.num_policy:].mean()) if k > c.num_policy else None,
                       "oracle_best": float(cand_ok.max(1).mean())},
           "by_verifier": {}}
    for j, v in enumerate(vs):
        sc = scores[:, j]
        corr = [stats.rank_corr(sc[i], cand_ok[i]) for i in np.where(varied)[0]]
        out["by_verifier"][v] = {
            "threshold": thr[v], "top_scored": float(cand_ok[np.arange(s), sc.argmax(1)].mean()),
            "lowest_scored": float(cand_ok[np.arange(s), sc.argmin(1)].mean()), "selected": float(ok[:, k + j].mean()),
            "spearman_score_vs_success": float(np.nanmean(corr)) if corr and not np.all(np.isnan(corr)) else None,
            "mean_score_success": float(sc[cand_ok > 0].mean()) if (cand_ok > 0).any() else None,
            "mean_score_failure": float(sc[cand_ok == 0].mean()) if (cand_ok == 0).any() else None,
            "mean_score_policy_chunks": float(sc[:, :c.num_policy].mean()),
            "mean_score_posterior_samples": float(sc[:, c.num_policy:].mean()) if k > c.num_policy else None,
            **score_summary(sc, DIAGNOSIS_THRESHOLDS)}
    # Along chains: what each threshold keeps at the decisions of closed-loop hi3 chains.
    n = c.ablation_chains
    idx = np.arange(n)
    out["along_chains"] = {"chains": n, "protocol": c.protocol}
    for v in vs:
        kn = R.cat_knobs([R.knobs_for(n, t, k, rule=THRESHOLD) for t in DIAGNOSIS_THRESHOLDS])
        rec = rn.tap(p, np.tile(idx, len(DIAGNOSIS_THRESHOLDS)), kn, c.seed + 300, labels=v,
                     splits=np.zeros(n * len(DIAGNOSIS_THRESHOLDS), int))
        cells = {}
        for i, t in enumerate(DIAGNOSIS_THRESHOLDS):
            sl = slice(i * n, (i + 1) * n)
            live = np.asarray(rec.aux["live"])[:, sl]
            kept = np.asarray(rec.aux["num_kept"])[:, sl]
            cells[str(t)] = {"kept_fraction": float((kept * live).sum() / max(k * live.sum(), 1)),
                             "none_kept": float(((kept == 0) & live).sum() / max(live.sum(), 1)),
                             "decisions": int(live.sum()), **stats.chain_stats(rec.completed[sl])}
        out["along_chains"][v] = cells
    return out


def label_ranking(rn: Runner, res: dict) -> dict:
    """Open loop, against measured labels: on the held-out states of a sim-label file (the policy's
    candidates at states it visits, each labelled by its simulated effect on the expert's remaining
    steps), how each verifier ranks one state's candidates and what its choices are worth; and what
    the candidates of each source (policy draws, posterior samples, the expert's chunk) are worth."""
    c = rn.cfg
    if c.sim_labels is None:
        raise ValueError("label_ranking: needs --sim-labels (a file of `python -m train.sim_labels`)")
    from tapjax.training import sim_labels as sim_lib
    from tapjax.training.verifier import within_state_rank

    vc = rn.models.tap.verifier.config
    d = sim_lib.load(c.sim_labels, obs_dim=vc.obs_dim, action_dim=vc.action_dim, encoder=vc.backbone.encoder)
    s_all = d["labels"].shape[0]
    order = np.random.default_rng(c.sim_split_seed).permutation(s_all)
    n_val = max(1, int(round(c.sim_val_fraction * s_all))) if c.sim_val_fraction > 0 else s_all
    held = np.sort(order[:n_val])
    lab = d["labels"][held]
    sources = d["header"]["sources"]
    src = np.asarray(sources)
    pool = src != "expert"  # TapSampling's own pool: policy draws and posterior samples
    out = {"states": int(len(held)), "of_states": int(s_all), "candidates": int(lab.shape[1]), "sources": sources,
           "file": str(c.sim_labels), "by_source": {}, "by_verifier": {}}
    for name in dict.fromkeys(sources):
        x = lab[:, src == name]
        out["by_source"][name] = {"mean": float(x.mean()), "median": float(np.median(x)),
                                  "below_zero": float((x < 0).mean()), "below_minus_half": float((x < -0.5).mean())}
    lp = lab[:, pool]
    rows = np.arange(len(held))
    out["pool"] = {"mean_candidate": float(lp.mean()), "oracle_best": float(lp.max(1).mean()),
                   "oracle_worst": float(lp.min(1).mean()), "first_policy_draw": float(lp[:, 0].mean())}
    score = jax.jit(lambda m, o, t, a: m.module()(o, t, a))
    for v in c.verifiers:
        ver = rn.models.with_verifier(v).verifier
        sc = np.concatenate([np.asarray(score(ver, jnp.asarray(d["obs"][i]), jnp.asarray(d["instruction"][i]),
                                              jnp.asarray(d["candidates"][i])))
                             for i in np.array_split(held, max(1, len(held) // 256))])[:, pool]
        thr = _threshold(res, rn, c.policies[0], v)
        kept = sc > thr
        out["by_verifier"][v] = {
            "within_state_spearman": within_state_rank(sc, lp), "top_scored": float(lp[rows, sc.argmax(1)].mean()),
            "lowest_scored": float(lp[rows, sc.argmin(1)].mean()), "threshold": thr,
            "kept_fraction": float(kept.mean()),
            "mean_label_kept": float(lp[kept].mean()) if kept.any() else None,
            "mean_label_dropped": float(lp[~kept].mean()) if (~kept).any() else None,
            "mean_score_by_source": {name: float(sc[:, src[pool] == name].mean()) for name in dict.fromkeys(src[pool])}}
    return out


def score_summary(scores: np.ndarray, thresholds) -> dict:
    """How one decision's scores spread and what a threshold keeps of them. scores: (S, K), S states x
    K candidates. Kept means score > threshold, as in `tapjax.selection`; none_kept: the fraction of
    states where no candidate is kept (selection falls back to the top-scored one)."""
    sc = np.asarray(scores, np.float64)
    return {"score_std_within_state": float(sc.std(1).mean()), "score_std_between_states": float(sc.mean(1).std()),
            "kept_fraction": {str(t): float((sc > t).mean()) for t in thresholds},
            "none_kept": {str(t): float((sc <= t).all(1).mean()) for t in thresholds}}


def soak(rn: Runner, res: dict) -> dict:
    c = rn.cfg
    p = c.policies[0]
    k = c.num_policy + c.num_samples
    thr = _threshold(res, rn, p)
    per_batch = min(c.batch, c.soak_chains)
    out = {"policy": p, "chains": 0, "nonfinite_steps": 0, "nan_scores": 0, "batches": [], "threshold": thr}
    dev = jax.devices()[0]
    done = 0
    while done < c.soak_chains:
        n = min(per_batch, c.soak_chains - done)
        idx = (done + np.arange(n)) % 1000
        rec = rn.tap(p, idx, R.knobs_for(n, thr, k), c.seed + 1 + done // 1000,
                     reset_ids=idx + 10_000 * (done // 1000))
        mem = (dev.memory_stats() or {}) if hasattr(dev, "memory_stats") else {}
        out["batches"].append({"chains": int(n), "avg_len": float(rec.completed.mean()),
                               "nonfinite_steps": int(rec.nonfinite.sum()),
                               "bytes_in_use": int(mem.get("bytes_in_use", -1)),
                               "peak_bytes_in_use": int(mem.get("peak_bytes_in_use", -1))})
        out["nonfinite_steps"] += int(rec.nonfinite.sum())
        out["nan_scores"] += int(sum(np.isnan(v).sum() for v in rec.aux.values()))
        out["chains"] += int(n)
        done += n
    used = [b["bytes_in_use"] for b in out["batches"] if b["bytes_in_use"] >= 0]
    out["memory_flat"] = bool(used) and (max(used) - min(used)) <= 0.05 * max(used) if used else None
    out["avg_len"] = float(np.mean([b["avg_len"] for b in out["batches"]]))
    return out


RUNNERS = {"main_table": main_table, "single_task": single_task, "sampling_ablation": sampling_ablation, "mmd": mmd_experiment,
           "ood_verification": ood_verification, "step_count": step_count, "candidate_count": candidate_count,
           "latent_dim": latent_dim, "retry_bound": retry_bound, "diagnosis": diagnosis, "label_ranking": label_ranking,
           "soak": soak}


def run(cfg: ExperimentConfig) -> dict:
    from eval import report

    cfg = resolved(cfg)
    names = cfg.only or EXPERIMENTS
    env = envs.make("tabletop")
    models = load_models(cfg.models, cfg.policies, env)
    for v in cfg.verifiers:  # before any rollout: a missing verifier is named at once
        models.with_verifier(v)
    cfg.out.mkdir(parents=True, exist_ok=True)
    rn = Runner(cfg, models)
    res: dict = {}
    prev = cfg.out / "main_table.json"
    if "main_table" not in names and prev.exists():  # thresholds tuned by an earlier main-table run
        tuning = json.loads(prev.read_text()).get("tuning", {})
        res["_thresholds"] = {p: a["threshold"] for p, a in tuning.items()}
        res["_thresholds_by_verifier"] = {v: {p: a["by_verifier"][v]["threshold"] for p, a in tuning.items()
                                              if v in a.get("by_verifier", {})} for v in VERIFIERS}
    device = f"{jax.devices()[0].device_kind} x{len(jax.devices())} ({jax.devices()[0].platform}), jax {jax.__version__}"
    written = {}
    started = {}

    def finish(name, out):
        out = dict(out, wall_s=time.perf_counter() - started[name], device=device, physics=rn.chain_env.physics,
                   preset=cfg.preset, config=json.loads(json.dumps(dataclasses.asdict(cfg), default=str)))
        report.write_experiment(cfg.out, name, out)
        return out

    rn.partial = finish  # an experiment writes what it has so far (a machine taken back keeps it)
    for name in names:
        started[name] = time.perf_counter()
        print(f"== {name}", flush=True)
        out = finish(name, RUNNERS[name](rn, res))
        written[name] = out
        print(report.markdown(name, out), flush=True)
    return written


if __name__ == "__main__":
    cli.main(run, ExperimentConfig)
