"""The main job: the shipped models on this machine, base policy vs + TapSampling on the same chains.

    python -m eval.demo                          # shipped models (tapjax.pretrained "tabletop"), 32 chains
    python -m eval.demo --from-scratch           # train the tiny preset first (python -m train.all tiny)
    python -m eval.demo --chains 64 --policy token

Runs `chains` five-task chains of the evaluation set (held-out instruction paraphrases, the authors'
execution protocol) twice: the same policy + TapSampling (N policy draws, M posterior samples, the
verifier, the threshold the model card names), and the base policy alone; both on the same chains
with the same reset keys (the GIF renders in a subprocess while the base arm runs). Prints the
table (average length with 95% bootstrap CIs, success at each subtask, the paired gain), writes
<out>/demo.{json,md,png}, and a GIF of one chain that shows the instruction, every decision's
candidate scores and which candidates were kept. Rendering needs an offscreen OpenGL (OSMesa or
EGL); without one the job says how to get it and still prints the table.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time
from typing import Any, Literal

import numpy as np
from tqdm import tqdm

from eval import stats
from tapjax import cli, envs, files, pretrained, rollout
from tapjax.config import SamplerConfig, threshold_or_default
from tapjax.envs import chains


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """The main job: base policy vs + TapSampling on the same evaluation chains."""

    models: str = "tabletop"  # a shipped set (tapjax.pretrained.SETS) or a folder: a train.all root or exports
    from_scratch: bool = False  # train the tiny preset first (runs/tiny, `python -m train.all tiny`) and use it
    policy: Literal["flow", "token"] = "flow"  # the base policy
    labels: Literal["demo", "sim"] = "demo"  # the verifier: demonstration labels (the paper's) or simulated ones
    chains: int = 32  # five-task evaluation chains per arm
    batch: int | None = None  # environments per compiled rollout call (None: all chains in one batch)
    instructions: Literal["eval", "train"] = "eval"  # "eval": held-out paraphrases; "train": the seen ones
    protocol: Literal["hi3", "chunk"] = "hi3"  # the execution protocol (hi3: the authors')
    num_policy: int = SamplerConfig.num_policy  # N: policy draws per decision
    num_samples: int = SamplerConfig.num_samples  # M: Action-VAE posterior samples per decision
    rule: Literal["threshold", "greedy", "mean"] = "threshold"  # TapSampling's selection rule (greedy: the top-scored)
    # None: the threshold tuned for this policy and verifier (the model card's), else 0.08
    threshold: float | None = None
    sign: float = 1.0  # score sign: -1 with --rule greedy executes the lowest-scored candidate (a control arm)
    out: pathlib.Path = pathlib.Path("runs/demo")  # demo.{md,json,png}, demo.gif
    video: bool = True  # render one chain as a GIF (needs an offscreen OpenGL)
    seed: int = 0  # the decision keys' seed
    scratch_root: pathlib.Path = pathlib.Path("runs/tiny")  # --from-scratch trains here
    scratch_episodes_per_task: int | None = None  # --from-scratch: demonstrations per task (tiny preset's when None)
    max_steps: int | None = None  # control steps per subtask (None: the suite's)


def _load(cfg: DemoConfig) -> tuple[pretrained.Pretrained, float]:
    source = cfg.models
    if cfg.from_scratch:  # the trainers' own CLI (eval does not import train)
        other = "policy-token" if cfg.policy == "flow" else "policy-flow"  # trains only what the job runs
        cmd = [sys.executable, "-m", "train.all", "tiny", "--root", str(cfg.scratch_root), "--closed-loop", "False",
               "--overwrite", "--skip", other]
        if cfg.scratch_episodes_per_task is not None:
            cmd += ["--episodes-per-task", str(cfg.scratch_episodes_per_task)]
        subprocess.run(cmd, check=True)
        source = str(cfg.scratch_root)
    models = pretrained.load_models(source, (cfg.policy,), envs.make("tabletop"))
    models.with_verifier(cfg.labels)  # a missing verifier is named before anything runs
    thr = cfg.threshold
    if thr is None:
        stage = pretrained.VERIFIER_STAGES[cfg.labels]
        tuned = models.meta.get(stage, {}).get("extra", {}).get("tuned_threshold", {})
        thr = threshold_or_default(tuned.get(cfg.policy))
    return models, float(thr)


def shipped_table(models: pretrained.Pretrained) -> str:
    """The closed-loop section of the set's model card (what 1000 chains measured), or ''."""
    card = models.cards.get("verifier", "")
    if "## Closed loop" not in card:
        return ""
    body = card.split("## Closed loop", 1)[1].split("\n## ", 1)[0].strip()
    return body if "|" in body else ""


def run(cfg: DemoConfig) -> dict:
    t_start = time.perf_counter()
    if cfg.policy not in ("flow", "token"):
        raise ValueError(f"policy: expected 'flow' or 'token', got {cfg.policy!r}")
    if cfg.rule not in ("threshold", "greedy", "mean"):
        raise ValueError(f"rule: expected 'threshold', 'greedy' or 'mean', got {cfg.rule!r}")
    if cfg.chains < 1:
        raise ValueError(f"chains: expected >= 1, got {cfg.chains}")
    if cfg.sign not in (1.0, -1.0):
        raise ValueError(f"sign: expected 1 or -1, got {cfg.sign}")
    if cfg.batch is not None and cfg.batch < 1:
        raise ValueError(f"batch: expected >= 1 or None, got {cfg.batch}")
    # As run_batched pads it.
    batch = rollout.batch_size(cfg.chains if cfg.batch is None else min(cfg.batch, cfg.chains))
    models, thr = _load(cfg)
    pol = models.policies[cfg.policy]
    over = {} if cfg.max_steps is None else {"max_steps": cfg.max_steps}
    env = envs.TabletopChain(envs.TabletopConfig(instructions=cfg.instructions, **over))
    rc = rollout.rollout_config(env, cfg.protocol, chain=True)
    idx = np.arange(cfg.chains)
    seeds = np.full(cfg.chains, cfg.seed)
    print(f"{cfg.chains} chains, policy {cfg.policy}, protocol {cfg.protocol}, {cfg.instructions} instructions, "
          f"physics {env.physics}; N = {cfg.num_policy}, M = {cfg.num_samples}, threshold {thr}, sign {cfg.sign:+g}, "
          f"batch {batch}", flush=True)
    if rollout.default_loop() == "host":  # said once: the wait before the first progress is a compile
        print("(on a CPU the first batch of each arm compiles its rollout first: about a minute)", flush=True)
    # The TapSampling arm first: its GIF then renders in a subprocess while the base arm runs.
    sampler = SamplerConfig(num_policy=cfg.num_policy, num_samples=cfg.num_samples, rule=cfg.rule, gripper_dims=(-1,))
    dec = rollout.tap_decider(sampler, pol.config, record_candidates=True)  # every decision's scores: the plot, the GIF
    bar = lambda arm: tqdm(total=cfg.chains, desc=arm, unit="chain", disable=batch >= cfg.chains)  # noqa: E731
    t0 = time.perf_counter()
    with bar("tapsampling") as b:  # a tick per batch when the chains run in several
        tap = rollout.run_batched(rollout.make_rollout(env, dec, dataclasses.replace(rc, trace=cfg.video)),
                            (pol, models.with_verifier(cfg.labels)),
                            idx, seeds, rollout.knobs_for(cfg.chains, thr, sampler.num_candidates, sign=cfg.sign),
                                  batch,
                            reset_ids=idx, progress=b.update)
    t_tap = time.perf_counter() - t0
    render = start_video(cfg, env, tap, thr) if cfg.video else None
    t0 = time.perf_counter()
    try:
        with bar("base") as b:
            base = rollout.run_batched(rollout.make_rollout(env, rollout.policy_decider(pol.config), rc), pol, idx,
                                       seeds, None, batch,
                                 reset_ids=idx, progress=b.update)
    except BaseException:
        if render is not None:  # no orphaned renderer
            render.proc.kill()
        raise
    t_base = time.perf_counter() - t0
    live = np.asarray(tap.aux["live"])
    scores, kept = np.asarray(tap.aux["scores"]), np.asarray(tap.aux["kept"])
    result = {"policy": cfg.policy, "chains": cfg.chains, "instructions": cfg.instructions, "protocol": cfg.protocol,
              "verifier": cfg.labels, "rule": cfg.rule,
              "threshold": thr, "sign": cfg.sign, "num_policy": cfg.num_policy, "num_samples": cfg.num_samples,
              "scores": {"kept": scores[live][kept[live] & (scores[live] > -1e8)].tolist()[:20000],
                         "dropped": scores[live][~kept[live] & (scores[live] > -1e8)].tolist()[:20000]},
              "physics": env.physics,
              "base": stats.chain_stats(base.completed), "tapsampling": stats.chain_stats(tap.completed),
              "gain": stats.paired_gain(base.completed, tap.completed),
              "wall_s": {"base": t_base, "tapsampling": t_tap},
              "batch": batch, "completed": {"base": base.completed.tolist(), "tapsampling": tap.completed.tolist()},
              "models": cfg.models if not cfg.from_scratch else f"{cfg.scratch_root} (trained from scratch)"}
    cfg.out.mkdir(parents=True, exist_ok=True)
    md = markdown(result)
    print(md, flush=True)
    reference = shipped_table(models) if not cfg.from_scratch else ""
    if reference:
        which = "these" if cfg.models in pretrained.SETS else "the shipped"
        print(f"For comparison, what the model card records for {which} "
              f"models (1000 chains per arm):\n\n{reference}\n", flush=True)
    files.write_text(cfg.out / "demo.md", md)
    plot(result, cfg.out / "demo.png")
    if render is not None:
        result["video"] = finish_video(render)
    result["wall_s"]["total"] = time.perf_counter() - t_start
    files.write_text(cfg.out / "demo.json", json.dumps(result, indent=2, default=float))
    print(f"wrote {cfg.out}/demo.md, demo.png, demo.json" + (f", {result['video']}" if result.get("video") else "")
          + f" ({result['wall_s']['total']:.0f} s)")
    return result


def markdown(r: dict) -> str:
    b, t, g = r["base"], r["tapsampling"], r["gain"]
    ci = lambda c: f"[{c[0]:.2f}, {c[1]:.2f}]"  # noqa: E731
    lines = [f"## {r['chains']} chains: `{r['policy']}` policy vs + TapSampling ({r['instructions']} instructions, "
             f"protocol {r['protocol']}, physics {r['physics']})", "",
             "| arm | avg len (95% CI) | task 1 | 2 | 3 | 4 | 5 |", "|---|---|---|---|---|---|---|"]
    sign = "" if r.get("sign", 1.0) == 1.0 else ", sign -1: the lowest-scored"
    for name, a in (("base policy", b), (f"+ TapSampling (N {r['num_policy']}, M {r['num_samples']}, thr "
                                         f"{r['threshold']}{sign})", t)):
        lines.append(f"| {name} | {a['avg_len']:.2f} {ci(a['avg_len_ci'])} | "
                     + " | ".join(f"{100 * x:.0f}%" for x in a["success_at"]) + " |")
    half = (g["gain_ci"][1] - g["gain_ci"][0]) / 2
    lines += ["", f"Gain (paired: same chains, same reset keys): {g['gain']:+.2f} avg len, 95% CI {ci(g['gain_ci'])}; "
                  f"{100 * g['improved']:.0f}% of chains longer, {100 * g['worsened']:.0f}% shorter.", "",
              f"With {r['chains']} chains the paired interval is about +-{half:.2f} wide: a gain of +0.2 to +0.3 (what "
              f"1000 chains resolve) cannot show here; `--chains` sets more (a GPU runs 1000 in minutes)."]
    return "\n".join(lines) + "\n"


def plot(r: dict, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
    names = ["base", "+ TapSampling"]
    arms = [r["base"], r["tapsampling"]]
    axes[0].bar(names, [a["avg_len"] for a in arms],
                yerr=[[a["avg_len"] - a["avg_len_ci"][0] for a in arms],
                      [a["avg_len_ci"][1] - a["avg_len"] for a in arms]],
                capsize=4, color=["#999999", "#3b6fb6"])
    axes[0].set(ylabel="average length (of 5)", title=f"{r['chains']} chains, paired gain {r['gain']['gain']:+.2f}")
    for name, a in zip(names, arms):
        axes[1].plot(range(1, chains.CHAIN_LENGTH + 1), [100 * x for x in a["success_at"]], marker="o", label=name)
    axes[1].set(xlabel="subtask", ylabel="chains completing it (%)", title="Success by subtask",
                xticks=range(1, chains.CHAIN_LENGTH + 1))
    axes[1].legend()
    sc = r.get("scores", {})
    if sc.get("kept") or sc.get("dropped"):  # what the verifier does: every candidate's score, kept or dropped
        allv = np.concatenate([np.asarray(sc.get(k, []), float) for k in ("kept", "dropped")])
        bins = np.linspace(np.quantile(allv, 0.005), np.quantile(allv, 0.995), 40)
        for k, color in (("kept", "#3b6fb6"), ("dropped", "#d9822b")):
            if sc.get(k):
                axes[2].hist(np.clip(sc[k], bins[0], bins[-1]), bins=bins, alpha=0.7, color=color, label=k)
        axes[2].axvline(r["threshold"], color="k", lw=1, ls="--")
        axes[2].set(xlabel=f"predicted progress ({r.get('verifier', 'demo')} verifier)", ylabel="candidates",
                    title="Every candidate's score")
        axes[2].legend(fontsize=8)
    else:
        axes[2].axis("off")
    fig.tight_layout()
    files.write_figure(path, fig)


@dataclasses.dataclass
class Render:
    """A GIF being rendered by `python -m tapjax.envs.render` in a subprocess, one GL backend at a time."""

    trace: pathlib.Path
    out: pathlib.Path
    backends: list[str]  # the ones not tried yet
    gl: str = ""  # the running one
    proc: subprocess.Popen | None = None
    log: Any = None  # the running child's stdout + stderr (a temporary file: no pipe to fill)


def _launch(r: Render) -> None:
    r.gl = r.backends.pop(0)
    r.log = tempfile.TemporaryFile(mode="w+")
    r.proc = subprocess.Popen([sys.executable, "-m", "tapjax.envs.render", "--trace", str(r.trace), "--out",
                               str(r.out)],
                              env=dict(os.environ, MUJOCO_GL=r.gl), stdout=r.log, stderr=subprocess.STDOUT, text=True)


def start_video(cfg: DemoConfig, env, rec: rollout.Record, threshold: float) -> Render:
    """Starts a GIF of the TapSampling chain that went furthest: frames rendered in a subprocess (the
    GL backend must be chosen before MuJoCo is imported; the job goes on meanwhile), with the
    instruction and each decision's candidate scores drawn beside them. `finish_video` waits."""
    i = int(np.argmax(rec.completed))
    tr = rec.trace
    steps = int(np.argmax(tr["done"][:, i])) + 1 if tr["done"][:, i].any() else len(tr["done"])
    chain = env.chains[i]
    # Per step: which decision's scores to show (the latest decision at or before the step).
    rc = rollout.rollout_config(env, cfg.protocol, chain=True)
    decision_steps = np.array([n * rc.cycle + d for n in range(rc.num_cycles) for d in rc.decide_at])
    texts = [env.instruction_text(t, 0) for t in chain]
    cfg.out.mkdir(parents=True, exist_ok=True)
    data = cfg.out / "demo_trace.npz"
    with files.replacing(data) as tmp:
        np.savez_compressed(tmp, qpos=tr["qpos"][:steps, i], led=tr["led"][:steps, i], light=tr["light"][:steps, i],
                            subtask=tr["subtask"][:steps, i], scores=rec.aux["scores"][:, i],
                            kept=rec.aux["kept"][:, i],
                            decision_steps=decision_steps, texts=np.array(texts), threshold=np.float32(threshold),
                            completed=np.int32(rec.completed[i]), chain_index=np.int32(i))
    r = Render(data, cfg.out / "demo.gif",
               [os.environ["MUJOCO_GL"]] if os.environ.get("MUJOCO_GL") else ["egl", "osmesa"])
    _launch(r)
    return r


def finish_video(r: Render, timeout: float = 900.0) -> str | None:
    """Waits for the render; a backend that fails gives way to the next. Returns the GIF's path, or
    None (after saying how to get a GL backend)."""
    errors = []
    while True:
        try:
            code = r.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            r.proc.kill()
            r.proc.wait()
            code = None
        r.log.seek(0)
        said = r.log.read().strip().splitlines()
        r.log.close()
        if code == 0:
            print(said[-1] if said else f"wrote {r.out}")
            return str(r.out)
        errors.append(f"MUJOCO_GL={r.gl}: " + (f"timed out after {timeout:.0f} s" if code is None else
                                               (said[-1] if said else f"exit code {code}")))
        if not r.backends:
            break
        _launch(r)
    print("No video: rendering needs an offscreen OpenGL and none worked here (" + "; ".join(errors) + "). "
          "On Debian/Ubuntu: `apt-get install libosmesa6`, then `MUJOCO_GL=osmesa bash scripts/demo.sh`; on a GPU "
          f"machine `MUJOCO_GL=egl`. The chain's trace is kept in {r.trace} (render it later with "
          f"`MUJOCO_GL=osmesa python -m tapjax.envs.render --trace {r.trace} --out {r.out}`).")
    return None


if __name__ == "__main__":
    cli.main(run, DemoConfig)
