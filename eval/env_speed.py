"""The tabletop suite: physics and environment throughput vs batch size, and the experts' success.

    python -m eval.env_speed --batches 1 16 64 --episodes-per-task 0 --chains 0 --out results/env_speed_cpu   # CPU
    python -m eval.env_speed --out results/env_speed_gpu                                                     # GPU
    python -m eval.env_speed --physics mjx ...       # a physics backend (tapjax.envs.physics: mjx, mujoco, warp;
                                                     # default auto)

Physics steps/s: the backend's `env.advance` (one control step = `substeps` physics steps) vmapped
over the batch, 10 control steps per timed call; env steps/s: `vmap(env.step)` with the scripted
expert choosing actions. Compile is outside the timed region; each number is the median of
`repeats` timed calls after two warm-up calls. Expert
success: `episodes_per_task` episodes of every task, and `chains` five-task chains of the
evaluation set (0: skip), and `joint_episodes_per_task` episodes per task of the expert in the
8-D joint-target action mode. Writes <out>.json and <out>.md.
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
from tapjax import files
from tapjax.envs.tabletop import expert_rollout


@dataclasses.dataclass(frozen=True)
class SpeedConfig:
    batches: tuple[int, ...] = (1, 64, 1024, 4096, 16384)  # batch sizes (environments) to time
    episodes_per_task: int = 48  # expert episodes per task for its success rate (0: skip)
    chains: int = 1000  # five-task evaluation chains run by the expert (0: skip)
    joint_episodes_per_task: int = 16  # expert episodes per task in the 8-D joint-target action mode (0: skip)
    repeats: int = 5  # timed calls per batch size after 2 warm-ups (the median is reported)
    physics: str = "auto"  # "mjx", "mujoco", "warp" or "auto" (tapjax.envs.physics)
    out: pathlib.Path = pathlib.Path("results/env_speed")  # output stem: writes <out>.json and <out>.md


def _median_time(fn, arg, repeats):
    arg = fn(arg)
    arg = fn(arg)  # two warm-ups: the first output can differ in weak types from the input
    jax.block_until_ready(arg)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        arg = fn(arg)
        jax.block_until_ready(arg)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def throughput(env, batch: int, repeats: int) -> dict:
    keys = jax.random.split(jax.random.key(0), batch)
    state = jax.jit(jax.vmap(env.reset))(keys)
    physics = jax.jit(lambda d: jax.lax.scan(lambda x, _: (jax.vmap(env.advance)(x), None), d, None, length=10)[0])
    t_phys = _median_time(physics, state.data, repeats) / env.config.substeps

    @jax.jit
    def env_steps(s):
        def body(s, k):
            a = jax.vmap(env.expert)(s, jax.random.split(k, batch))
            return jax.vmap(env.step)(s, a), None
        return jax.lax.scan(body, s, jax.random.split(jax.random.key(1), 10))[0]

    t_env = _median_time(env_steps, state, repeats)
    return {"physics_steps_per_s": 10 * batch / t_phys, "env_steps_per_s": 10 * batch / t_env,
            "physics_steps_per_s_in_env": 10 * batch * env.config.substeps / t_env}


def _rollout(env, keys, task_arg, steps):
    return jax.jit(lambda k, t: expert_rollout(env, k, t, steps)[0])(keys, task_arg)


def _per_task(env, episodes_per_task, seed):
    ids = jnp.repeat(jnp.arange(len(env.tasks)), episodes_per_task)
    last = _rollout(env, jax.random.split(jax.random.key(seed), len(ids)), ids, env.max_steps)
    ok = np.asarray(last.success).reshape(len(env.tasks), episodes_per_task)
    return {"per_task": {n: float(ok[i].mean()) for i, n in enumerate(env.tasks)},
            "episodes_per_task": episodes_per_task, "mean": float(ok.mean())}


def expert_success(episodes_per_task: int, chains: int, joint_episodes_per_task: int = 0,
                   physics: str = "auto") -> dict:
    out = _per_task(envs.make("tabletop", physics=physics), episodes_per_task, 2) if episodes_per_task else {}
    if joint_episodes_per_task:
        out["joint_mode"] = _per_task(envs.make("tabletop", action_mode="joint", physics=physics),
                                      joint_episodes_per_task, 4)
    if chains:
        cenv = envs.make("tabletop-chain", physics=physics)
        last = _rollout(cenv, jax.random.split(jax.random.key(3), chains), jnp.arange(chains), 5 * cenv.max_steps)
        done = np.asarray(last.metrics["completed"])
        failed = [cenv.tasks[cenv.chains[i][c]] for i, c in enumerate(done) if c < 5]
        out["chains"] = {"n": chains, "avg_len": float(done.mean()), "full_rate": float((done == 5).mean()),
                         "success_at": [float((done >= i).mean()) for i in range(1, chains.CHAIN_LENGTH + 1)],
                         "failed_at_task": {t: failed.count(t) for t in sorted(set(failed))}}
    return out


def main(cfg: SpeedConfig) -> dict:
    env = envs.make("tabletop", physics=cfg.physics)
    result = {"device": str(jax.devices()[0].device_kind), "platform": jax.devices()[0].platform,
              "jax": jax.__version__, "substeps": env.config.substeps, "physics": env.physics, "throughput": {}}
    for b in cfg.batches:
        result["throughput"][b] = throughput(env, b, cfg.repeats)
        print(b, result["throughput"][b], flush=True)
    result["expert"] = expert_success(cfg.episodes_per_task, cfg.chains, cfg.joint_episodes_per_task, cfg.physics)
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    files.write_text(cfg.out.with_suffix(".json"), json.dumps(result, indent=2))
    lines = [f"# Tabletop suite: speed and expert success ({result['device']}, {result['platform']}, "
             f"jax {result['jax']}, physics {result['physics']})", "",
             "| environments | physics steps/s | env steps/s | physics steps/s inside env.step |", "|---|---|---|---|"]
    for b, r in result["throughput"].items():
        lines.append(f"| {b} | {r['physics_steps_per_s']:,.0f} | {r['env_steps_per_s']:,.0f} | "
                     f"{r['physics_steps_per_s_in_env']:,.0f} |")
    e = result["expert"]
    if "per_task" in e:
        j = e.get("joint_mode")
        lines += ["", f"Expert success, {e['episodes_per_task']} episodes per task (mean {e['mean']:.1%})"
                  + (f"; joint-target action mode, {j['episodes_per_task']} per task (mean {j['mean']:.1%})"
                     if j else "")
                  + ":", "", "| task | success | joint mode |" if j else "| task | success |",
                  "|---|---|---|" if j else "|---|---|"]
        lines += [f"| {n} | {r:.1%} |" + (f" {j['per_task'][n]:.1%} |" if j else "") for n, r in e["per_task"].items()]
    if "chains" in e:
        c = e["chains"]
        lines += ["", f"Expert on {c['n']} evaluation chains: average length {c['avg_len']:.2f}, all five "
                  f"{c['full_rate']:.1%}, success at 1..5: " + ", ".join(f"{s:.1%}" for s in c["success_at"]),
                  "", "Chains ended at: " + ", ".join(f"{t} {n}" for t, n in c["failed_at_task"].items())]
    files.write_text(cfg.out.with_suffix(".md"), "\n".join(lines) + "\n")
    print("\n".join(lines))
    return result


if __name__ == "__main__":
    from tapjax import cli

    cli.main(main, SpeedConfig)
