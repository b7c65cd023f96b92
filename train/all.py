"""The whole chain: collect demonstrations, train both base policies, the Action-VAE and the verifier.

    python -m train.all tiny                    # CPU, minutes: runs/tiny/... then base vs + TapSampling
    python -m train.all default --report results/training.md     # GPU: the reported numbers

Writes <root>/training.json and <root>/training.md (and --report, if given): per model the final
train / validation losses, wall time and steps/s; per policy its closed-loop single-task success
and five-task average length. Then the `--experiments` of `eval.experiments` (default: the main
table, base policies vs + TapSampling) on the trained models, into <root>/results.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

import jax
import tyro

import configs
from tapjax import checkpoint
from train import collect, export, policy, vae, verifier

STAGES = ("collect", "policy-flow", "policy-token", "vae", "verifier")


@dataclasses.dataclass(frozen=True)
class AllConfig:
    preset: tyro.conf.Positional[str] = "tiny"  # "tiny" (CPU) or "default" (GPU)
    root: pathlib.Path | None = None  # default runs/<preset>
    episodes_per_task: int | None = None  # demonstrations to collect (preset default when None)
    skip: tuple[str, ...] = ()  # stages to skip (e.g. collect, when the demos exist)
    report: pathlib.Path | None = None
    closed_loop: bool | None = None  # single-task + chain success of each policy after training (default: not on tiny)
    experiments: tuple[str, ...] = ("main_table",)  # eval.experiments run on the trained models (() for none)
    export: pathlib.Path | None = None  # also write inference-only checkpoints (weights + configs) to <export>/<stage>


COLLECT_EPISODES = {"tiny": 3, "default": 64}


def run(cfg: AllConfig) -> dict:
    if cfg.preset not in configs.TRAINING_PRESETS:
        raise ValueError(f"preset: unknown name {cfg.preset!r}; known: {list(configs.TRAINING_PRESETS)}")
    bad = sorted(set(cfg.skip) - set(STAGES))
    if bad:
        raise ValueError(f"skip: unknown stage(s) {bad}; stages are {list(STAGES)}")
    root = cfg.root or pathlib.Path("runs") / cfg.preset
    data = root / "demos"
    result = {"preset": cfg.preset, "device": jax.devices()[0].device_kind, "platform": jax.devices()[0].platform,
              "jax": jax.__version__, "stages": {}}
    if "collect" not in cfg.skip:
        t0 = time.perf_counter()
        n = cfg.episodes_per_task or COLLECT_EPISODES[cfg.preset]
        cc = collect.CollectConfig(out=data, episodes_per_task=n, batch=min(21 * n, 4096 if cfg.preset != "tiny" else 64))
        rates, count = collect.main(cc)
        result["stages"]["collect"] = {"episodes": count, "expert_success": rates, "wall_s": time.perf_counter() - t0}
    trainers = {"policy-flow": policy.train, "policy-token": policy.train, "vae": vae.train, "verifier": verifier.train}
    for stage, fn in trainers.items():
        if stage in cfg.skip:
            continue
        c = configs.training(stage, cfg.preset)
        c = dataclasses.replace(c, data=data, out=root / stage)
        closed = cfg.closed_loop if cfg.closed_loop is not None else cfg.preset != "tiny"
        if not closed and stage.startswith("policy"):
            c = dataclasses.replace(c, eval_episodes_per_task=0, eval_chains=0)
        result["stages"][stage] = fn(c)
    if cfg.export:
        for stage in trainers:
            src = root / stage / "checkpoints"
            if checkpoint.latest_step(src) is not None:
                export.export(src, cfg.export / stage)
    (root / "training.json").write_text(json.dumps(result, indent=2, default=str))
    md = report(result)
    (root / "training.md").write_text(md)
    if cfg.report:
        cfg.report.parent.mkdir(parents=True, exist_ok=True)
        cfg.report.write_text(md)
        cfg.report.with_suffix(".json").write_text(json.dumps(result, indent=2, default=str))
    print(md)
    if cfg.experiments:
        from eval import experiments

        out = experiments.run(experiments.ExperimentConfig(cfg.preset, models=root, out=root / "results",
                                                           only=cfg.experiments))
        result["experiments"] = {k: str(root / "results" / f"{k}.json") for k in out}
        print(f"Experiment results, tables and plots: {root / 'results'}")
    return result


def report(r: dict) -> str:
    lines = [f"# Training report: preset `{r['preset']}` ({r['device']}, {r['platform']}, jax {r['jax']})", ""]
    st = r["stages"]
    if "collect" in st:
        c = st["collect"]
        mean = sum(c["expert_success"].values()) / len(c["expert_success"])
        lines += [f"Demonstrations: {c['episodes']} successful expert episodes (expert success {mean:.1%}), "
                  f"collected in {c['wall_s']:.0f} s.", ""]
    lines += ["| model | steps | train loss | held-out | wall s | steps/s |", "|---|---|---|---|---|---|"]
    for name in STAGES[1:]:
        if name not in st:
            continue
        s = st[name]
        held = ", ".join(f"{k} {v:.4g}" for k, v in s.items() if k.startswith("val_") and isinstance(v, float))
        steps = round(s["wall_s"] * s["steps_per_s"])
        lines.append(f"| {name} | {steps} | {s['train_loss']:.4g} | {held} | {s['wall_s']:.0f} | {s['steps_per_s']:.0f} |")
    for name in ("policy-flow", "policy-token"):
        cl = st.get(name, {}).get("closed_loop")
        if not cl:
            continue
        lines += ["", f"## {name}: closed loop (held-out instructions)", ""]
        if "single_task" in cl:
            t = cl["single_task"]
            lines += [f"Single-task success, {t['episodes_per_task']} episodes per task: mean {t['mean']:.1%}", "",
                      "| task | success |", "|---|---|"] + [f"| {k} | {v:.1%} |" for k, v in t["per_task"].items()]
        if "chains" in cl:
            ch = cl["chains"]
            lines += ["", f"Five-task chains ({ch['chains']}): average length {ch['avg_len']:.2f}; success at 1..5: "
                      + ", ".join(f"{x:.1%}" for x in ch["success_at"])]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    run(tyro.cli(AllConfig))
