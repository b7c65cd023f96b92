"""The whole training chain: collect demonstrations, train both base policies, the Action-VAE and
the verifier, each into its own folder under the root, from one named preset.

    python -m train.all tiny                                   # CPU, minutes: runs/tiny/...
    python -m train.all default --report results/training.md  # GPU: the reported numbers
    python -m train.all default --skip collect policy-token    # re-run some stages only

Writes <root>/training.json and <root>/training.md (and --report, if given) after every stage: per
model the final train / validation losses, wall time and steps/s; per policy its closed-loop
single-task success and five-task average length (`--closed-loop`). `--export` also writes the
inference-only models (`tapjax.pretrained` format) to <export>/. The closed-loop comparison of the
base policies with TapSampling is `python -m eval.experiments` on the same root.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import pathlib
import time
from typing import Literal

import jax
import tyro

import configs
from tapjax import checkpoint, cli, files
from tapjax.envs import demonstrations
from tapjax.training import policy, vae, verifier

STAGES = ("collect",) + configs.STAGES


@dataclasses.dataclass(frozen=True)
class AllConfig:
    preset: tyro.conf.Positional[Literal["tiny", "default"]] = "tiny"  # "tiny" (CPU minutes) or "default" (a GPU)
    root: pathlib.Path | None = None  # default runs/<preset>
    episodes_per_task: int | None = None  # demonstrations to collect (preset default when None)
    dart: float | None = None  # DART noise of the collection (preset default when None)
    dart_on: int | None = None  # DART bursts: noisy steps (0: every step) ... (preset default when None)
    dart_off: int | None = None  # ... and clean steps between bursts (preset default when None)
    chains: int | None = None  # training chains whose subtasks are collected too (preset default when None)
    skip: tuple[Literal["collect", "policy-flow", "policy-token", "vae", "verifier"], ...] = ()  # stages to skip
    # also write the report here (.md, its .json beside it); None: only <root>/training.{md,json}
    report: pathlib.Path | None = None
    closed_loop: bool | None = None  # single-task + chain success of each policy after training (default: not on tiny)
    export: pathlib.Path | None = None  # also write inference-only models to <export>/<stage>.npz
    export_dtype: str = "float32"  # their weights' storage (tapjax.pretrained.STORE_DTYPES; float16 halves them)
    overwrite: bool = False  # re-train stages whose folders already hold a run (otherwise refused)


def run(cfg: AllConfig) -> dict:
    preset = configs.get(cfg.preset)
    bad = sorted(set(cfg.skip) - set(STAGES))
    if bad:
        raise ValueError(f"skip: unknown stage(s) {bad}; stages are {list(STAGES)}")
    from tapjax.pretrained import STORE_DTYPES

    if cfg.export_dtype not in STORE_DTYPES:  # before any training, not after it
        raise ValueError(f"export_dtype: expected one of {STORE_DTYPES}, got {cfg.export_dtype!r}")
    root = cfg.root or pathlib.Path("runs") / cfg.preset
    data = root / "demos"
    result = {"preset": cfg.preset, "device": jax.devices()[0].device_kind, "platform": jax.devices()[0].platform,
              "jax": jax.__version__, "stages": {}}
    if (root / "training.json").exists():  # stages of an earlier (partial) run of this root are kept
        result["stages"] = json.loads((root / "training.json").read_text()).get("stages", {})

    produced: set[str] = set()  # the stages this process ran (the rest come from the file)

    def write():
        return save(root, result, produced, cfg.report)

    root.mkdir(parents=True, exist_ok=True)
    if "collect" not in cfg.skip:
        t0 = time.perf_counter()
        cc = dataclasses.replace(preset.collect, out=data)
        if cfg.episodes_per_task is not None:
            cc = dataclasses.replace(cc, episodes_per_task=cfg.episodes_per_task,
                                     batch=min(21 * cfg.episodes_per_task, max(cc.batch, 64)))
        if cfg.dart is not None:
            cc = dataclasses.replace(cc, dart=cfg.dart)
        if cfg.chains is not None:
            cc = dataclasses.replace(cc, chains=cfg.chains)
        for name in ("dart_on", "dart_off"):
            if getattr(cfg, name) is not None:
                cc = dataclasses.replace(cc, **{name: getattr(cfg, name)})
        rates, count = demonstrations.write(cc)
        produced.add("collect")
        result["stages"]["collect"] = {"episodes": count, "expert_success": rates, "wall_s": time.perf_counter() - t0,
                                       "dart": cc.dart, "dart_on": cc.dart_on, "dart_off": cc.dart_off,
                                       "episodes_per_task": cc.episodes_per_task, "chains": cc.chains}
        write()
    trainers = {"policy-flow": policy.train, "policy-token": policy.train, "vae": vae.train, "verifier": verifier.train}
    for stage, fn in trainers.items():
        if stage in cfg.skip:
            continue
        c = dataclasses.replace(configs.training(stage, cfg.preset), data=str(data), out=root / stage,
                                overwrite=cfg.overwrite)
        closed = cfg.closed_loop if cfg.closed_loop is not None else cfg.preset != "tiny"
        if not closed and stage.startswith("policy"):
            c = dataclasses.replace(c, eval_episodes_per_task=0, eval_chains=0)
        result["stages"][stage] = fn(c)
        produced.add(stage)
        write()
        if cfg.export and checkpoint.latest_step(root / stage / "checkpoints") is not None:
            from tapjax import pretrained

            model, meta = checkpoint.load_model(root / stage / "checkpoints")
            pretrained.export(cfg.export / f"{stage}.npz", model, meta, dtype=cfg.export_dtype)
    md = write()
    print(md)
    return result


def save(root: pathlib.Path, result: dict, produced: set[str], extra: pathlib.Path | None = None) -> str:
    """Writes <root>/training.{json,md} (and `extra`, its .json beside it): the stages the file holds
    now, with this process's `produced` stages from `result` in their place; returns the markdown.

    Several train.all processes may train stages of one root at once (scripts/gpu.sh runs the
    trainers side by side): each merges under a lock and every file is replaced whole, so none
    loses another's stages and no reader sees half a file. `result["stages"]` becomes the merge."""
    root.mkdir(parents=True, exist_ok=True)
    with open(root / ".training.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if (root / "training.json").exists():
            disk = json.loads((root / "training.json").read_text()).get("stages", {})
            result["stages"] = {**disk, **{k: v for k, v in result["stages"].items() if k in produced}}
        md = report(result)
        text = json.dumps(result, indent=2, default=str)
        files.write_text(root / "training.json", text)
        files.write_text(root / "training.md", md)
        if extra:
            files.write_text(extra, md)
            files.write_text(extra.with_suffix(".json"), text)
    return md


def report(r: dict) -> str:
    lines = [f"# Training report: preset `{r['preset']}` ({r['device']}, {r['platform']}, jax {r['jax']})", ""]
    st = r["stages"]
    if "collect" in st:
        c = st["collect"]
        mean = sum(c["expert_success"].values()) / len(c["expert_success"])
        src = (f"{c.get('episodes_per_task', '?')} single-task episodes per task"
               + (f" + the subtasks of {c['chains']} training chains" if c.get("chains") else ""))
        dart = f"DART noise {c.get('dart', 0.0)}"
        if c.get("dart") and c.get("dart_on"):
            dart += f" in bursts of {c['dart_on']} steps every {c['dart_on'] + c['dart_off']}"
        elif c.get("dart") and "dart_on" in c:
            dart += " on every step"
        lines += [f"Demonstrations: {c['episodes']} successful expert episodes ({src}; expert success {mean:.1%}, "
                  f"{dart}), collected in {c['wall_s']:.0f} s.", ""]
    lines += ["| model | steps | train loss | held-out | wall s | steps/s |", "|---|---|---|---|---|---|"]
    for name in STAGES[1:]:
        if name not in st:
            continue
        s = st[name]
        held = ", ".join(f"{k} {v:.4g}" for k, v in s.items() if k.startswith("val_") and isinstance(v, float))
        steps = round(s["wall_s"] * s["steps_per_s"])
        lines.append(f"| {name} | {steps} | {s['train_loss']:.4g} | {held} | {s['wall_s']:.0f} | "
                     f"{s['steps_per_s']:.0f} |")
    for name in ("policy-flow", "policy-token"):
        cl = st.get(name, {}).get("closed_loop")
        if not cl:
            continue
        lines += ["", f"## {name}: closed loop (protocol {cl.get('protocol', 'hi3')})", ""]
        seen, held = cl.get("single_task_seen"), cl.get("single_task_held_out")
        if seen and held:
            lines += [f"Single-task success, {seen['episodes_per_task']} episodes per task: seen instructions "
                      f"{seen['mean']:.1%}, held-out {held['mean']:.1%} "
                      f"(held-out / seen {cl['held_out_over_seen']:.2f})",
                      "", "| task | seen | held-out |", "|---|---|---|"]
            lines += [f"| {k} | {v:.1%} | {held['per_task'][k]:.1%} |" for k, v in seen["per_task"].items()]
        if "chains_seen" in cl:
            ch = cl["chains_seen"]
            lines += ["", f"Five-task chains ({ch['chains']}, seen instructions): average length {ch['avg_len']:.2f}; "
                      f"success at 1..5: " + ", ".join(f"{x:.1%}" for x in ch["success_at"])]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    cli.main(run, AllConfig)
