"""Why a chunk policy needs open-loop chunk labels: three measurements on the tabletop suite.

    python -m eval.open_loop --out results/open_loop_cpu                      # about 10 min on 2 CPU cores
    python -m eval.open_loop --models tapjax/assets/pretrained/tabletop --episodes-per-task 4

1. "labels": along DART rollouts (noise on every step, and in bursts), how far each chunk label
   a[t + k] is from the expert's own open-loop plan from the same state s_t (a copy of the
   environment stepped ahead k steps with the clean expert), per chunk index k; for bursts also
   over the chunks the trainers keep (`chunk_arrays`'s "open_loop"), which must be 0. The expert's
   own Gaussian noise is off here, so the plan is deterministic.
2. "expert plans": those open-loop plans executed under each protocol (`tapjax.rollout`: hi3, chunk
   10 / 5 / 2): whether open-loop execution of a correct plan is itself a problem.
3. "policy": a trained policy's single-task success under the same protocols (seen instructions).

Writes <out>.json and <out>.md.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

import tapjax.envs as envs
from tapjax import files, pretrained, rollout
from tapjax.envs import wrappers
from tapjax.envs.tabletop import dart_perturb

PROTOCOLS = (("hi3", 5), ("chunk", 10), ("chunk", 5), ("chunk", 2))


@dataclasses.dataclass(frozen=True)
class OpenLoopConfig:
    out: pathlib.Path = pathlib.Path("results/open_loop")  # output stem: writes <out>.json and <out>.md
    models: pathlib.Path | None = pathlib.Path("tapjax/assets/pretrained/tabletop")  # None: skip measurement 3
    policy: str = "flow"  # which policy of --models measurement 3 runs (flow or token)
    episodes_per_task: int = 4  # measurements 2 and 3
    label_episodes_per_task: int = 2  # measurement 1
    label_steps: int = 200  # control steps of each DART rollout (measurement 1)
    dart: float = 0.5  # DART noise scale: U(0, dart) per episode (measurement 1)
    dart_on: int = 5  # noisy steps per burst (measurement 1; noise on every step is measured too)
    dart_off: int = 20  # clean steps between bursts (measurement 1)
    horizon: int = 10  # chunk length H in actions of the labels and plans (measurements 1 and 2)
    seed: int = 0  # base PRNG seed of every measurement


def _plan(env, step, s, horizon: int):
    """The clean expert's next `horizon` actions from states s (B envs): (B, H, A)."""
    b = s.done.shape[0]

    def body(s, _):
        a = jax.vmap(env.expert)(s, jax.random.split(jax.random.key(0), b))
        return step(s, a), a

    return jnp.swapaxes(jax.lax.scan(body, s, None, length=horizon)[1], 0, 1)


def label_gap(cfg: OpenLoopConfig, on: int) -> dict:
    """Measurement 1 for one noise schedule (on = 0: every step)."""
    env = envs.make("tabletop", expert_noise=0.0)
    step, h = wrappers.batch_step(env), cfg.horizon
    ids = jnp.repeat(jnp.arange(len(env.tasks)), cfg.label_episodes_per_task)
    b = len(ids)
    keys = jax.random.split(jax.random.key(cfg.seed), b)

    @jax.jit
    def run():
        s = jax.vmap(env.reset)(keys, ids)
        scale = cfg.dart * jax.random.uniform(jax.random.key(cfg.seed + 1), (b, 1))
        phase = jax.random.randint(jax.random.key(cfg.seed + 2), (b,), 0, on + cfg.dart_off)

        def body(c, xs):
            (s, noise), (k, t) = c, xs
            a = jax.vmap(env.expert)(s, jax.random.split(k, b))
            ex, pushed, noise = dart_perturb(a, noise, scale, phase, t, k, 0.9, on, cfg.dart_off)
            return (step(s, ex), noise), (a, _plan(env, step, s, h), s.done, pushed)

        xs = (jax.random.split(jax.random.key(cfg.seed + 3), cfg.label_steps), jnp.arange(cfg.label_steps))
        return jax.lax.scan(body, (s, jnp.zeros((b, 6))), xs)[1]

    a, plan, done, pushed = map(np.asarray, run())  # (T, B, A), (T, B, H, A), (T, B), (T, B)
    n = cfg.label_steps - h
    starts = np.arange(n)
    # chunk at t is kept by the trainers iff no perturbed step among t .. t + H - 2
    kept = ~np.stack([pushed[starts + j] for j in range(h - 1)]).any(0)
    live = ~done[starts + h - 1]  # the whole chunk inside the episode
    gap = np.stack([np.abs(a[starts + k, :, :6] - plan[starts, :, k, :6]).mean(-1) for k in range(h)])  # (H, n, B)
    out = {"every chunk": gap[:, live].mean(1).round(4).tolist(), "chunks": int(live.sum())}
    if on:
        out["kept chunks"] = gap[:, live & kept].mean(1).round(4).tolist()
        out["kept"] = int((live & kept).sum())
    return out


def expert_plans(cfg: OpenLoopConfig) -> dict:
    """Measurement 2: success per protocol of the expert's open-loop plans (expert noise on)."""
    env = envs.make("tabletop")
    step, h = wrappers.batch_step(env), cfg.horizon
    ids = jnp.repeat(jnp.arange(len(env.tasks)), cfg.episodes_per_task)
    keys = jax.random.split(jax.random.key(cfg.seed + 4), len(ids))
    out = {}
    for proto, ex in PROTOCOLS:
        rc = rollout.RolloutConfig(proto, ex)
        decide_at, cycle = rc.decide_at, rc.cycle

        @jax.jit
        def run(keys, ids):
            s = jax.vmap(env.reset)(keys, ids)

            def one_cycle(s, _):
                chunks = jnp.zeros((len(decide_at), len(ids), h, env.action_dim))
                made = jnp.zeros((len(decide_at),), bool)
                for t in range(cycle):
                    if t in decide_at:
                        j = decide_at.index(t)
                        chunks, made = chunks.at[j].set(_plan(env, step, s, h)), made.at[j].set(True)
                    s = step(s, rollout.planned_action(chunks, made, jnp.int32(t), decide_at, (-1,)))
                return s, None

            return jax.lax.scan(one_cycle, s, None, length=-(-env.max_steps // cycle))[0].success

        t0 = time.perf_counter()
        ok = np.asarray(run(keys, ids)).reshape(len(env.tasks), -1)
        out[f"{proto}-{ex}" if proto == "chunk" else proto] = {"mean": float(ok.mean()),
                                                               "wall_s": time.perf_counter() - t0}
    return out


def policy_protocols(cfg: OpenLoopConfig) -> dict:
    """Measurement 3: a policy's single-task success per protocol (seen instructions)."""
    p = pretrained.load(folder=cfg.models) if (cfg.models / "MANIFEST.json").exists() else None
    model = p.policies[cfg.policy] if p else pretrained.model_dir_or_file(cfg.models, f"policy-{cfg.policy}")[0]
    env = envs.make("tabletop")
    decide = rollout.policy_decider(model.config)
    out = {}
    for proto, ex in PROTOCOLS:
        rates = rollout.single_task_success(env, decide, model, cfg.episodes_per_task, proto, ex, seed=cfg.seed + 5)
        out[f"{proto}-{ex}" if proto == "chunk" else proto] = {"mean": float(np.mean(list(rates.values()))),
                                                               "per_task": rates}
    return out


def report(res: dict, cfg: OpenLoopConfig) -> str:
    lines = [f"# Open-loop chunk labels ({res['device']}, jax {res['jax']})", "",
             f"    {res['command']}", "",
             "## 1. DART chunk labels vs the expert's open-loop plan from the same state",
             f"Mean |label - plan| over the six motion dims (action units; 1 = 1 cm or 0.06 rad per step) per chunk "
             f"index, DART scale U(0, {cfg.dart}) per episode, {cfg.label_episodes_per_task} episodes per task, "
             f"first {cfg.label_steps} steps.", "",
             "| noise | chunks | " + " | ".join(f"k={k}" for k in range(cfg.horizon)) + " |",
             "|---|---|" + "---|" * cfg.horizon]
    for name, r in res["labels"].items():
        lines.append(f"| {name}, every chunk | {r['chunks']} | "
                     + " | ".join(f"{x:.3f}" for x in r["every chunk"]) + " |")
        if "kept chunks" in r:
            lines.append(f"| {name}, kept by the trainers | {r['kept']} | "
                         + " | ".join(f"{x:.3f}" for x in r["kept chunks"]) + " |")
    lines += ["", "## 2-3. Single-task success per execution protocol", "",
              f"{cfg.episodes_per_task} episodes per task (21 tasks); the policy: `{cfg.models}` ({cfg.policy}).", "",
              "| protocol | expert's open-loop plans | policy |", "|---|---|---|"]
    for k, v in res["expert_plans"].items():
        pol = res.get("policy", {}).get(k)
        pol = "" if pol is None else f"{pol['mean']:.1%}"
        lines.append(f"| {k} | {v['mean']:.1%} | {pol} |")
    return "\n".join(lines) + "\n"


def run(cfg: OpenLoopConfig) -> dict:
    import sys

    res = {"device": jax.devices()[0].device_kind, "jax": jax.__version__,
           "command": "python -m eval.open_loop " + " ".join(sys.argv[1:]), "config": dataclasses.asdict(cfg)}
    res["labels"] = {"every step": label_gap(cfg, 0),
                     f"bursts of {cfg.dart_on} every {cfg.dart_on + cfg.dart_off}": label_gap(cfg, cfg.dart_on)}
    res["expert_plans"] = expert_plans(cfg)
    if cfg.models is not None:
        res["policy"] = policy_protocols(cfg)
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    files.write_text(cfg.out.with_suffix(".json"), json.dumps(res, indent=2, default=str))
    md = report(res, cfg)
    files.write_text(cfg.out.with_suffix(".md"), md)
    print(md)
    return res


if __name__ == "__main__":
    from tapjax import cli

    cli.main(run, OpenLoopConfig)
