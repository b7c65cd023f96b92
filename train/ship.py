"""Ships a trained set as `tapjax.pretrained.load(name)` reads it: the four inference-only model
files, MANIFEST.json (size + SHA-256 of each) and MODEL_CARD.md (data, command, commit, device,
held-out and closed-loop metrics, size).

    python -m train.ship runs/default --training results/gpu/training.json \
        --results results/gpu/main --device "NVIDIA H200" --commit 46bac81 \
        --command "bash scripts/gpu.sh"

SOURCE is a `train.all` root (<root>/<stage>/checkpoints) or a folder of exports (<stage>.npz).
The card reads the trainers' summaries from --training (train.all's training.json) and the
closed-loop numbers from --results (eval.experiments' single_task.json / main_table.json), when
given; every number in it comes from those files. The set is written to a temporary folder and
swapped in, so a failure leaves the previous set intact.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import shutil

import tyro

from tapjax import cli, pretrained, tables

STAGES = tuple(pretrained.FILES)


@dataclasses.dataclass(frozen=True)
class ShipConfig:
    source: tyro.conf.Positional[pathlib.Path]  # a train.all root or a folder of <stage>.npz exports
    name: str = "tabletop"  # the set's name (tapjax.pretrained.SETS)
    out: pathlib.Path | None = None  # default: the package folder of `name`
    training: pathlib.Path | None = None  # train.all's training.json
    results: pathlib.Path | None = None  # eval.experiments' output folder
    command: str = "bash scripts/gpu.sh"  # what trained the set
    commit: str = "?"  # the git commit that trained the set (for the card)
    device: str = "?"  # the device that trained the set, e.g. "NVIDIA H200" (for the card)
    max_mb: float = 25.0  # refuse a set larger than this
    store: str = "float16"  # the weights' storage dtype (pretrained.STORE_DTYPES): half keeps the set small
    note: tuple[str, ...] = ()  # lines of provenance for the card (e.g. a model kept from an earlier run)


def _fmt(x, spec=".4f") -> str:
    return "n/a" if x is None else format(x, spec)


def _run_summary(source: pathlib.Path, stage: str) -> dict:
    """A stage trained on its own (not by train.all): the summary.json its trainer wrote beside
    its checkpoints (<source>/<stage>/summary.json), else {}."""
    f = pathlib.Path(source) / stage / "summary.json"
    return json.loads(f.read_text()) if f.is_file() else {}


def card(cfg: ShipConfig, meta: dict[str, dict], sizes: dict[str, int]) -> str:
    training = json.loads(cfg.training.read_text()) if cfg.training else {}
    stages = training.get("stages", {})
    res = {}
    for n in ("single_task", "main_table"):
        f = (cfg.results / f"{n}.json") if cfg.results else None
        if f is not None and f.is_file():
            res[n] = json.loads(f.read_text())
    col = stages.get("collect", {})
    lines = [f"# Model card: the `{cfg.name}` set", "",
             "Inference-only exports of the models the GPU pipeline trains, loaded with "
             f"`tapjax.pretrained.load({cfg.name!r})`. Every number below is read from the files named here.", "",
             f"- Trained by: `{cfg.command}` at commit `{cfg.commit}` on {cfg.device}"
             + (f" (jax {training['jax']})" if "jax" in training else ""),
             f"- Shipped by: `python -m train.ship {cfg.source}"
             + (f" --training {cfg.training}" if cfg.training else "")
             + (f" --results {cfg.results}" if cfg.results else "")
             + "`",
             "- Data: scripted-expert demonstrations of the 21-task MJX tabletop suite"
             + (f", {col['episodes']} episodes ({col.get('episodes_per_task')} single-task episodes per task"
                + (f" + the subtasks of {col['chains']} training chains" if col.get("chains") else "")
                + f"), DART noise {col.get('dart')}"
                + (f" in bursts of {col['dart_on']} steps every {col['dart_on'] + col['dart_off']} "
                   "(chunks through a burst not trained on)" if col.get("dart_on") else "") if col else "")
             + "; generated, never downloaded (`python -m train.collect`).",
             f"- Instructions: embedded by {meta['policy-flow']['config_encoder']} (shipped table, no model needed at "
             "run time); 8 training paraphrases per task, 1 held out.",
             *(f"- Note: {n}" for n in cfg.note),
             f"- Size: {sum(sizes.values()) / 2**20:.2f} MiB in all, weights stored as {cfg.store} (" + ", ".join(
                 f"{pretrained.FILES[s]} {sizes[s] / 2**20:.2f} MiB" for s in STAGES if s in sizes) + ")", "",
             "## Training and held-out metrics", ""]
    metric_rows = []
    for s in (s for s in STAGES if s in meta):
        st, m = stages.get(s) or _run_summary(cfg.source, s), meta[s]
        optim = m.get("optim", {})
        held = {k: v for k, v in st.items() if k.startswith("val_") and isinstance(v, float)
                and not k.endswith(("_episodes", "_chunks"))}
        metric_rows.append([s, optim.get("steps", "?"), optim.get("batch_size", "?"), _fmt(st.get("train_loss")),
                            ", ".join(f"{k} {_fmt(v)}" for k, v in held.items()), _fmt(st.get("wall_s"), ".0f"),
                            _fmt(st.get("steps_per_s"), ".1f")])
    lines += tables.table(["model", "steps", "batch", "train loss", "held-out metrics", "wall s", "steps/s"],
                          metric_rows)
    lines += ["", "## Closed loop", ""]
    if "single_task" in res:
        r = res["single_task"]
        lines += [f"Single task ({next(iter(r['rows'].values()))['episodes_per_task']} episodes per task, protocol "
                  f"`{r['protocol']}`, {r.get('device', '?')}):", ""]
        lines += tables.table(
            ["policy", "instructions", "base", "+ TapSampling", "gain (points, 95% CI)"],
            [[row["policy"], row["instructions"], f"{100 * row['base']['mean']:.1f}%",
              f"{100 * row['tap']['mean']:.1f}%",
              f"{100 * row['gain']['gain']:+.1f} [{100 * row['gain']['gain_ci'][0]:+.1f}, "
              f"{100 * row['gain']['gain_ci'][1]:+.1f}]"] for row in r["rows"].values()])
        lines.append("")
    if "main_table" in res:
        r = res["main_table"]
        lines += [f"Five-task chains ({r['chains']} chains, average length of 5, protocol `{r['protocol']}`, "
                  f"{r.get('device', '?')}; gains paired, 95% CI):", ""]

        def ci(g):
            return f"{g['gain']:+.2f} [{g['gain_ci'][0]:+.2f}, {g['gain_ci'][1]:+.2f}]"

        chain_rows = []
        for row in r["rows"].values():
            for v, thr in row["threshold_tuned"].items():
                tap, m0 = f"tap_tuned[{v}]", f"tap_m0[{v}]"
                arms = row["arms"]
                chain_rows.append([row["policy"], row["instructions"], v, f"{arms['base']['avg_len']:.2f}",
                                   f"{arms['policy_ensemble']['avg_len']:.2f}", f"{arms[tap]['avg_len']:.2f} ({thr})",
                                   ci(row["gain_vs_base"][tap]), ci(row["gain_vs_policy_ensemble"][tap]),
                                   f"{arms[m0]['avg_len']:.2f}", ci(row["gain_vs_policy_ensemble"][m0])])
        lines += tables.table(["policy", "instructions", "verifier", "base", "policy ensemble",
                               "+ TapSampling (tuned thr)", "gain vs base", "gain vs policy ensemble",
                               "TapSampling on the N draws alone (M = 0)", "its gain vs policy ensemble"], chain_rows)
        lines.append("")
    if not res:
        lines += ["Not measured for this set (no --results given).", ""]
    lines += ["## Limits", "",
              "Trained and evaluated only on this project's simulated tabletop suite (state observations, "
              "no images); not a model of any real robot. The targets these numbers are judged against are "
              "in the README's results section.", ""]
    return "\n".join(lines)


def main(cfg: ShipConfig) -> pathlib.Path:
    out = cfg.out or pretrained.SETS.get(cfg.name)
    if out is None:
        raise SystemExit(f"ship: unknown set {cfg.name!r} and no --out given; known: {sorted(pretrained.SETS)}")
    out = pathlib.Path(out)
    for f in (cfg.training, cfg.results):
        if f is not None and not f.exists():
            raise SystemExit(f"ship: {f} does not exist")
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    mt = (cfg.results / "main_table.json") if cfg.results else None
    tuning = json.loads(mt.read_text()).get("tuning", {}) if mt is not None and mt.is_file() else {}
    # eval.demo's default threshold of each verifier: the one the main table tuned for it
    tuned = {stage: {p: t["by_verifier"][lab]["threshold"] for p, t in tuning.items()
                     if lab in t.get("by_verifier", {})} for lab, stage in pretrained.VERIFIER_STAGES.items()}
    tuned["verifier"] = tuned["verifier"] or {p: t["threshold"] for p, t in tuning.items() if "threshold" in t}
    meta, sizes = {}, {}
    for s in STAGES:
        try:
            model, m = pretrained.model_dir_or_file(pathlib.Path(cfg.source), s)
        except FileNotFoundError as e:
            if s in pretrained.OPTIONAL:  # e.g. no verifier of simulated labels in this run
                continue
            shutil.rmtree(tmp)
            raise SystemExit(f"ship: {e}") from None
        if tuned.get(s):
            m = {**m, "extra": {**m.get("extra", {}), "tuned_threshold": tuned[s]}}
        path = pretrained.export(tmp / pretrained.FILES[s], model, m, dtype=cfg.store)
        sizes[s] = path.stat().st_size
        c = model.config
        meta[s] = {"optim": m.get("optim") or {},
                   "config_encoder": getattr(getattr(c, "backbone", None), "encoder", None)}
    total = sum(sizes.values()) / 2**20
    if total > cfg.max_mb:
        shutil.rmtree(tmp)
        raise SystemExit(f"ship: the set is {total:.1f} MiB, over --max-mb {cfg.max_mb}")
    pretrained.write_manifest(tmp)
    (tmp / "MODEL_CARD.md").write_text(card(cfg, meta, sizes))
    pretrained.load(folder=tmp)  # the set loads as users will load it
    old = out.with_name(out.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if out.exists():
        os.replace(out, old)
    os.replace(tmp, out)
    shutil.rmtree(old, ignore_errors=True)
    print(f"ship: {out} ({total:.2f} MiB)")
    return out


if __name__ == "__main__":
    cli.main(main, ShipConfig)
