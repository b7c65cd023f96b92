# The GIF path on a synthetic 1200-step trace: scene rendering, the side panel, GIF encoding.
# Run from the repository root: MUJOCO_GL=egl JAX_PLATFORMS=cpu .venv/bin/python results/main_job_cpu_07de808/gif_probe.py
import os, tempfile, time
import numpy as np
from tapjax.envs import render
import mujoco
m = mujoco.MjModel.from_xml_path(str(__import__("pathlib").Path(render.__file__).parent / "tabletop.xml"))
T = 1200
q = np.tile(m.qpos0, (T, 1)).astype(np.float32); q[:, 0] += np.linspace(0, 1, T)
tr = dict(qpos=q, led=np.zeros(T), light=np.zeros(T), subtask=np.minimum(np.arange(T)//300, 4),
          scores=np.random.default_rng(0).normal(size=(100, 24)) * 0.05, kept=np.ones((100, 24), bool),
          decision_steps=np.arange(100) * 12, texts=np.array(["open the drawer"] * 5), threshold=np.float32(0.0))
t = time.perf_counter(); fr = render.render_frames(q, tr["led"], tr["light"]); t1 = time.perf_counter()
print("render", len(fr), t1 - t)
t = time.perf_counter(); out = render.annotated_frames(tr); t2 = time.perf_counter()
print("render+annotate", t2 - t)
t = time.perf_counter(); gif = os.path.join(tempfile.mkdtemp(), "x.gif"); render.save_video(out, gif)
print("gif", time.perf_counter() - t, os.path.getsize(gif) / 1e6, "MB")
