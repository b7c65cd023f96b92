"""The experiments' command-line config, its preset fill-in, and the names they share."""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Literal

import tyro

import configs
from tapjax import rollout
from tapjax.config import SamplerConfig
from tapjax.envs import chains

EXPERIMENTS = ("main_table", "single_task", "sampling_ablation", "mmd", "ood_verification", "step_count",
               "candidate_count",
               "latent_dim", "retry_bound", "diagnosis", "label_ranking", "soak")
POLICIES = ("flow", "token")
PRESETS = configs.NAMES
SPLITS = ("train", "eval")  # seen and held-out instruction paraphrases
NUM_HELD_OUT = 1024  # chains 1000 .. 2023 of the seeded set (after its NUM_EVAL_CHAINS): threshold tuning only
HELD_OUT_FIRST = chains.NUM_EVAL_CHAINS  # the first threshold-tuning chain: never evaluated
# The selection rules every experiment's decider compiles (Knobs.rule indexes them): the paper's
# threshold rule, the uniform mean (the ensemble baselines) and the top-scored candidate.
RULES = ("threshold", "mean", "greedy")
THRESHOLD, MEAN, GREEDY = range(3)
VERIFIERS = ("demo", "sim")  # the verifiers' label sources (tapjax.pretrained.VERIFIER_STAGES)
DIAGNOSIS_THRESHOLDS = (0.0, 0.04,
                        SamplerConfig.threshold)  # the diagnosis reports what each keeps of the probe's scores


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """The paper's experiments on the tabletop suite; counts left at None come from the preset."""

    preset: tyro.conf.Positional[Literal[PRESETS]] = "tiny"  # counts and sizes: tiny (CPU) or default (GPU)
    # a shipped set's name, a train.all root or a folder of exports (default runs/<preset>)
    models: pathlib.Path | None = None
    data: str | None = None  # the demonstrations (OOD, MMD states, latent sweep); default <models>/demos
    out: pathlib.Path = pathlib.Path("results")  # where <experiment>.{json,md,png} are written
    only: tuple[Literal[EXPERIMENTS], ...] = ()  # experiments to run (default: all)
    policies: tuple[Literal[POLICIES], ...] = POLICIES  # base policies evaluated
    protocol: Literal[rollout.PROTOCOLS] = "hi3"  # the headline execution protocol
    second_protocol: Literal[rollout.PROTOCOLS] | None = None  # main_table: a second protocol, seen instructions only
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
    num_policy: int = SamplerConfig.num_policy  # N: policy draws per decision
    num_samples: int | None = None  # M of the main arm (default: the preset's sampler)
    sample_counts: tuple[int, ...] | None = None  # candidate_count: the candidate counts n = N + M swept
    latents: tuple[int, ...] | None = None  # latent_dim: the latent sizes of the VAEs trained
    latent_steps: int | None = None  # latent_dim: training steps of each VAE
    mmd_states: int | None = None  # mmd: states
    mmd_samples: int | None = None  # mmd: samples per state and sampler
    mmd_posterior_scales: tuple[float, ...] = (1.0, 0.5, 0.25, 0.0)  # mmd: the posterior's spreads compared
    posterior_scale: float = SamplerConfig.posterior_scale  # the posterior sampler's spread in every rollout
    step_count_k: int = 8  # step_count: policy chunks scored per decision
    retries: int = 4  # retry_bound: retries per chain
    diagnosis_states: int | None = None  # diagnosis: probe states (a multiple of the 21 tasks)
    diagnosis_at: int = 4  # diagnosis: the forced decision of the probe
    soak_chains: int | None = None  # soak: chains in all
    max_steps: int | None = None  # control steps per subtask (default: the suite's 240)
    batch: int | None = None  # environments per rollout call (main-table arms run in one batch of their own)
    # arms of several policies: own batches or one (default: the preset's)
    policy_batches: Literal["separate", "shared"] | None = None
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
        if p is not None and p not in rollout.PROTOCOLS:
            raise ValueError(f"protocol: expected one of {rollout.PROTOCOLS}, got {p!r}")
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
