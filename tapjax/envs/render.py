"""Rendering episodes to GIF / MP4 with MuJoCo's own offscreen renderer.

Headless machines need an offscreen GL: `MUJOCO_GL=egl` on a GPU machine, `MUJOCO_GL=osmesa` on a
CPU-only one (Debian: `apt-get install libosmesa6`). Set it before the first `import mujoco`.

    python -m tapjax.envs.render --task open_drawer --out runs/open_drawer.gif            # the scripted expert
    python -m tapjax.envs.render --trace runs/demo/demo_trace.npz --out runs/demo/demo.gif  # a recorded rollout

A trace (what `eval.demo` writes) holds a TapSampling chain's per-step qpos / LED / light / subtask
and per-decision candidate scores; its video shows the scene beside the current instruction and
the latest decision's scores, the kept candidates highlighted against the threshold.
"""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np

from tapjax import files

GL_HINT = ("rendering needs an offscreen OpenGL: on a CPU machine `apt-get install libosmesa6` and "
           "`MUJOCO_GL=osmesa`; on a GPU machine `MUJOCO_GL=egl`")


def check_gl() -> None:
    """Raises SystemExit with how to get an offscreen OpenGL when MUJOCO_GL is unset or fails."""
    import os

    if not os.environ.get("MUJOCO_GL"):
        raise SystemExit(f"render: MUJOCO_GL is not set; {GL_HINT}")
    import mujoco

    try:
        with mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 8, 8):
            pass
    except Exception as e:  # MuJoCo raises bare GL errors (AttributeError, mujoco.FatalError, ...)
        raise SystemExit(f"render: MUJOCO_GL={os.environ['MUJOCO_GL']} does not work here "
                         f"({type(e).__name__}: {e}); {GL_HINT}") from e


def render_frames(qpos: np.ndarray, led: np.ndarray, light: np.ndarray, *, camera: str = "front", width: int = 320,
                  height: int = 240, every: int = 2) -> list[np.ndarray]:
    """RGB frames (H, W, 3) uint8 of a trajectory: qpos (T, nq), led (T,), light (T,)."""
    import mujoco

    from tapjax.envs import scene

    m = scene.mj_model()
    d = mujoco.MjData(m)
    ix = scene.ids()
    led_on, led_off = np.array([1.0, 0.15, 0.1, 1]), np.array([0.3, 0.1, 0.1, 1])
    light_on, light_off = np.array([1.0, 0.95, 0.3, 1]), np.array([0.3, 0.3, 0.1, 1])
    frames = []
    with mujoco.Renderer(m, height=height, width=width) as r:
        for t in range(0, len(qpos), every):
            d.qpos[:] = qpos[t]
            mujoco.mj_forward(m, d)
            m.geom_rgba[ix.geom["led"]] = led_on if led[t] > 0.5 else led_off
            m.geom_rgba[ix.geom["light"]] = light_on if light[t] > 0.5 else light_off
            r.update_scene(d, camera=camera)
            frames.append(r.render().copy())
    return frames


def save_video(frames: list[np.ndarray], path: str | pathlib.Path, fps: float = 25.0) -> pathlib.Path:
    """Writes frames as a GIF (or MP4 when the path ends in .mp4 and imageio-ffmpeg is installed)."""
    import imageio.v3 as iio

    path = pathlib.Path(path)
    with files.replacing(path) as tmp:  # the temporary name keeps the suffix that picks the format
        if path.suffix == ".gif":
            iio.imwrite(tmp, np.stack(frames), duration=1000.0 / fps, loop=0)
        else:
            iio.imwrite(tmp, np.stack(frames), fps=fps)
    return path


def annotated_frames(trace: dict, every: int = 2, camera: str = "front") -> list[np.ndarray]:
    """Frames (H, 2W, 3) of a trace: the scene, and beside it a panel with the subtask's instruction
    and the latest decision's K candidate scores (bars; kept ones in blue, the threshold dashed).

    The panel changes only at a decision or a new subtask, so it is drawn once per (decision,
    subtask) and reused for the frames between (matplotlib's draw is most of a frame's cost)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = render_frames(trace["qpos"], trace["led"], trace["light"], camera=camera, every=every)
    steps = np.arange(0, len(trace["qpos"]), every)
    dsteps = np.asarray(trace["decision_steps"])
    scores, kept = np.asarray(trace["scores"]), np.asarray(trace["kept"])
    texts = [str(t) for t in trace["texts"]]
    k = scores.shape[1]
    h, w = scenes[0].shape[:2]
    fig = plt.figure(figsize=(w / 80.0, h / 80.0), dpi=80)  # the panel: the scene's size
    ax_bar = fig.add_axes([0.2, 0.17, 0.76, 0.6])
    title = fig.text(0.02, 0.93, "", fontsize=8, wrap=True)
    bars = ax_bar.bar(np.arange(k), np.zeros(k), color="#bbbbbb")
    ax_bar.axhline(float(trace["threshold"]), ls="--", color="k", lw=0.8)
    lo, hi = np.percentile(scores[scores > -1e8], [1, 99]) if np.any(scores > -1e8) else (-0.1, 0.1)
    ax_bar.set_ylim(min(lo, -0.02), max(hi, float(trace["threshold"]) + 0.02))
    ax_bar.set_xlabel("candidate (N policy, then M sampled)", fontsize=7)
    ax_bar.set_ylabel("predicted progress", fontsize=7)
    ax_bar.tick_params(labelsize=6)
    sub = ax_bar.set_title("", fontsize=7)
    panels: dict[tuple[int, int], np.ndarray] = {}
    out = []
    for frame, t in zip(scenes, steps):
        j = max(int(np.searchsorted(dsteps, t, side="right")) - 1, 0)  # the latest decision at or before step t
        st = int(trace["subtask"][t])
        if (j, st) not in panels:
            title.set_text(f"subtask {st + 1}/5: \"{texts[st]}\"")
            s, kp = scores[j], kept[j]
            for b, v, kk in zip(bars, s, kp):
                b.set_height(max(v, -1.0))
                b.set_color("#3b6fb6" if kk else "#bbbbbb")
            sub.set_text(f"decision {j + 1}: {int(kp.sum())} of {k} kept (score > threshold)")
            fig.canvas.draw()
            panels[(j, st)] = np.asarray(fig.canvas.buffer_rgba())[:h, :w, :3].copy()
        out.append(np.concatenate([frame, panels[(j, st)]], axis=1))
    plt.close(fig)
    return out


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    task: str = "open_drawer"  # a task name, or a chain index (digits) with --chain
    trace: pathlib.Path | None = None  # render a recorded rollout (eval.demo's trace) instead of the expert
    chain: bool = False  # render a five-task evaluation chain (--task its index) instead of one task
    out: pathlib.Path = pathlib.Path("runs/episode.gif")  # the video: .gif, or .mp4 (needs imageio-ffmpeg)
    seed: int = 0  # PRNG seed of the scene and the expert's noise
    camera: str = "front"  # the scene's camera: "front" or "side"


def main(cfg: RenderConfig) -> None:
    check_gl()
    if cfg.trace is not None:
        if not pathlib.Path(cfg.trace).is_file():
            raise SystemExit(f"render: no trace file {cfg.trace} (eval.demo writes one)")
        with np.load(cfg.trace, allow_pickle=False) as z:
            trace = {k: z[k] for k in z.files}
        frames = annotated_frames(trace, camera=cfg.camera)
        save_video(frames, cfg.out)
        print(f"wrote {cfg.out}: {len(frames)} frames of chain {int(trace['chain_index'])} "
              f"({int(trace['completed'])} of 5 subtasks)")
        return
    import jax

    import tapjax.envs as envs

    env = envs.make("tabletop-chain" if cfg.chain else "tabletop")
    task = int(cfg.task) if cfg.chain else cfg.task

    @jax.jit
    def roll(key):
        s0 = env.reset(key, task)
        steps = env.max_steps * (5 if cfg.chain else 1)

        def body(s, k):
            s2 = env.step(s, env.expert(s, k))
            s2 = jax.tree.map(lambda a, b: jax.numpy.where(s.done, a, b), s, s2)
            return s2, (s2.data.qpos, s2.info["led"], s2.info["light"], s2.done)

        return jax.lax.scan(body, s0, jax.random.split(key, steps))

    last, (qpos, led, light, done) = roll(jax.random.key(cfg.seed))
    qpos, led, light, done = map(np.asarray, (qpos, led, light, done))
    n = int(np.argmax(done)) + 1 if done.any() else len(done)
    frames = render_frames(qpos[:n], led[:n], light[:n], camera=cfg.camera)
    save_video(frames, cfg.out)
    print(f"{cfg.out}: {len(frames)} frames, success={bool(last.success)}, completed={int(last.metrics['completed'])}")


if __name__ == "__main__":
    from tapjax import cli

    cli.main(main, RenderConfig)
