"""The experiments' runner: load and check the models once, run the named experiments in order on
one `Runner` (shared compiles), write each one's <name>.{json,md,png} as it goes.

The main table, when it runs, hands its tuned thresholds and base arm to the experiments after it
(`Tuning`); without it, an earlier run's <out>/main_table.json gives the thresholds, else every
experiment uses the paper's (`tapjax.config.threshold_or_default`).
"""

from __future__ import annotations

import dataclasses
import json
import time

import jax

from eval.experiments import (
    candidate_count,
    diagnosis,
    label_ranking,
    latent_dim,
    main_table,
    mmd,
    ood_verification,
    retry_bound,
    sampling_ablation,
    single_task,
    soak,
    step_count,
)
from eval.experiments.config import EXPERIMENTS, ExperimentConfig, resolved
from eval.experiments.runner import Runner
from eval.experiments.tuning import Tuning
from tapjax import envs, pretrained

# Each experiment's `run(runner, tuning)`: a JSON-able dict (the main table: a `MainTable`).
RUNNERS = {"main_table": main_table.run, "single_task": single_task.run, "sampling_ablation": sampling_ablation.run,
           "mmd": mmd.run, "ood_verification": ood_verification.run, "step_count": step_count.run,
           "candidate_count": candidate_count.run, "latent_dim": latent_dim.run, "retry_bound": retry_bound.run,
           "diagnosis": diagnosis.run, "label_ranking": label_ranking.run, "soak": soak.run}
assert tuple(RUNNERS) == EXPERIMENTS


def run(cfg: ExperimentConfig) -> dict:
    from eval import report

    cfg = resolved(cfg)
    names = cfg.only or EXPERIMENTS
    models = pretrained.load_models(cfg.models, cfg.policies, envs.make("tabletop"))
    for v in cfg.verifiers:  # before any rollout: a missing verifier is named at once
        models.with_verifier(v)
    cfg.out.mkdir(parents=True, exist_ok=True)
    runner = Runner(cfg, models)
    tuning = Tuning()
    prev = cfg.out / "main_table.json"
    if "main_table" not in names and prev.exists():  # thresholds tuned by an earlier main-table run
        tuning = Tuning.of_table(json.loads(prev.read_text()).get("tuning", {}))
    first = jax.devices()[0]
    device = f"{first.device_kind} x{len(jax.devices())} ({first.platform}), jax {jax.__version__}"
    written = {}
    started = {}

    def finish(name, out):
        out = dict(out, wall_s=time.perf_counter() - started[name], device=device, physics=runner.chain_env.physics,
                   preset=cfg.preset, config=json.loads(json.dumps(dataclasses.asdict(cfg), default=str)))
        report.write_experiment(cfg.out, name, out)
        return out

    runner.partial = finish  # an experiment writes what it has so far (a machine taken back keeps it)
    for name in names:
        started[name] = time.perf_counter()
        print(f"== {name}", flush=True)
        result = RUNNERS[name](runner, tuning)
        if isinstance(result, main_table.MainTable):
            result, tuning = result.table, result.tuning
        out = finish(name, result)
        written[name] = out
        print(report.markdown(name, out), flush=True)
    return written
