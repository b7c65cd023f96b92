"""Rendering episodes to GIF / MP4 with MuJoCo's own offscreen renderer.

Headless machines need an offscreen GL: `MUJOCO_GL=egl` on a GPU machine, `MUJOCO_GL=osmesa` on a
CPU-only one (Debian: `apt-get install libosmesa6`). Set it before the first `import mujoco`.

    python -m tapjax.envs.render --task open_drawer --out runs/open_drawer.gif
"""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np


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
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":
        iio.imwrite(path, np.stack(frames), duration=1000.0 / fps, loop=0)
    else:
        iio.imwrite(path, np.stack(frames), fps=fps)
    return path


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    task: str = "open_drawer"  # a task name, or a chain index (digits) with --chain
    chain: bool = False
    out: pathlib.Path = pathlib.Path("runs/episode.gif")
    seed: int = 0
    camera: str = "front"


def main(cfg: RenderConfig) -> None:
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
    import tyro

    main(tyro.cli(RenderConfig))
