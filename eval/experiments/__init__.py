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

One module per experiment, each with `run(runner, tuning) -> dict`; `config` holds the command
line, `runner` the compiled rollouts they share, `tuning` the thresholds (typed, handed on from
the main table), `main` the loop that runs them and writes their files.
"""

from eval.experiments.config import (
    DIAGNOSIS_THRESHOLDS,
    EXPERIMENTS,
    GREEDY,
    MEAN,
    POLICIES,
    PRESETS,
    RULES,
    SPLITS,
    THRESHOLD,
    VERIFIERS,
    ExperimentConfig,
    resolved,
)
from eval.experiments.demonstrations import action_pool, held_arrays, ood_chunks
from eval.experiments.diagnosis import probe_decider, score_summary
from eval.experiments.main import RUNNERS, run
from eval.experiments.main_table import ARMS, MainTable, arm_name
from eval.experiments.runner import Runner, arm_completions, base_knobs, merge_records
from eval.experiments.tuning import Tuning, base_completed, tune_thresholds

__all__ = [
    "ARMS",
    "DIAGNOSIS_THRESHOLDS",
    "EXPERIMENTS",
    "GREEDY",
    "MEAN",
    "POLICIES",
    "PRESETS",
    "RULES",
    "RUNNERS",
    "SPLITS",
    "THRESHOLD",
    "VERIFIERS",
    "ExperimentConfig",
    "MainTable",
    "Runner",
    "Tuning",
    "action_pool",
    "arm_completions",
    "arm_name",
    "base_completed",
    "base_knobs",
    "held_arrays",
    "merge_records",
    "ood_chunks",
    "probe_decider",
    "resolved",
    "run",
    "score_summary",
    "tune_thresholds",
]
