"""The suite's physics backends: the same MJCF stepped by MJX (any device) or by C MuJoCo (CPU).

    step = physics.make_stepper(mj_model, mjx_model, substeps, backend)   # "mjx", "mujoco" or "auto"
    d = step(d)    # d: mjx.Data with ctrl set; returns d after `substeps` physics steps, kinematics current
    kin = physics.make_kinematics(mj_model, mjx_model, backend)
    d = kin(d)     # d with the kinematics of its qpos current (`kinematics` below, in JAX or in C)

"mjx" scans `mjx.step` (the vectorised path of GPUs and TPUs). "warp" scans MJX's Warp
implementation (MJX's bundled MuJoCo Warp on `warp-lang`, the optional extra `warp`; a CUDA GPU,
or slowly a CPU) on a Warp copy of the state: time, qpos, qvel and ctrl go in, time, qpos and qvel come back,
and the kinematics are recomputed in JAX (`kinematics`). "mujoco" runs the substeps in C
MuJoCo's threaded `mujoco.rollout` through `jax.pure_callback` (under `vmap` the whole batch goes
to C in one call) and computes the kinematics the suite reads (positions, frames, com, the
Jacobian's dofs) in C in the same call: `mjx.kinematics` is cheap to run but took about 18 s of XLA
CPU compile time in every program that held it (a reset, a step), so on a CPU `make_kinematics`
gives the reset the same C path. On this project's 2-core CPU the C path ran about 85x the MJX physics
rate at 64 environments, so everything that runs on a CPU (tests, CI, the main job) uses it;
`"auto"` picks it when JAX's default backend is the CPU. Both integrate the same model with the same
solver settings; they agree within the MJX-vs-MuJoCo tolerance of the suite's tests.
"""

from __future__ import annotations

import concurrent.futures
import os
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx, rollout as mj_rollout

BACKENDS = ("auto", "mjx", "mujoco", "warp")
WARP_CONTACTS_PER_WORLD = 64  # Warp preallocates contacts and constraint rows: generous for the tabletop scene
WARP_CONSTRAINTS_PER_WORLD = 256


def resolve(backend: str) -> str:
    """'auto' -> 'mujoco' on a CPU, 'mjx' elsewhere; other names are checked and returned."""
    if backend not in BACKENDS:
        raise ValueError(f"physics: expected one of {BACKENDS}, got {backend!r}")
    if backend == "auto":
        return "mujoco" if jax.default_backend() == "cpu" else "mjx"
    return backend


class _CRollout:
    """Host side of the C backend: B states (time, qpos, qvel) + ctrl -> the states `substeps` later."""

    def __init__(self, model: mujoco.MjModel, substeps: int):
        self.model, self.substeps = model, substeps
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        n = mujoco.mj_stateSize(model, self.spec)
        if n != 1 + model.nq + model.nv:  # time, qpos, qvel: no activations, mocap bodies or plugins
            raise ValueError(f"physics 'mujoco': the model's physics state has {n} entries; this backend supports "
                             f"time + qpos + qvel ({1 + model.nq + model.nv}) only")
        self.datas = [mujoco.MjData(model) for _ in range(max(1, os.cpu_count() or 1))]

    def __call__(self, time, qpos, qvel, ctrl):
        time, qpos, qvel, ctrl = (np.asarray(x) for x in (time, qpos, qvel, ctrl))
        lead = qpos.shape[:-1]
        b = int(np.prod(lead, dtype=np.int64))
        state = np.concatenate([np.reshape(time, (b, 1)), np.reshape(qpos, (b, -1)), np.reshape(qvel, (b, -1))],
                               axis=1).astype(np.float64)
        control = np.repeat(np.reshape(ctrl, (b, 1, -1)).astype(np.float64), self.substeps, axis=1)
        out, _ = mj_rollout.rollout(self.model, self.datas, state, control, persistent_pool=True)
        last = out[:, -1].copy()
        # MuJoCo resets a diverged simulation (NaN / huge qvel) to its initial state and goes on: a
        # silent "healing" that the JAX side must see. A reset shows as time not advancing by
        # `substeps` steps; such a state (and a non-finite input) comes back as NaN, so the suite
        # flags it and ends the episode.
        advanced = np.abs(last[:, 0] - (state[:, 0] + self.substeps * self.model.opt.timestep)) < 1e-6 * self.substeps
        bad = ~advanced | ~np.all(np.isfinite(state), axis=1)
        last[bad, 1:] = np.nan
        nq = self.model.nq
        return (last[:, 0].reshape(lead).astype(time.dtype), last[:, 1 : 1 + nq].reshape(qpos.shape).astype(qpos.dtype),
                last[:, 1 + nq :].reshape(qvel.shape).astype(qvel.dtype))


def kinematics(mjx_model: mjx.Model, d: mjx.Data) -> mjx.Data:
    """The derived quantities the suite reads, from d's qpos: body / geom / site frames, com and the
    Jacobian's dofs (`KINEMATIC_FIELDS`, and `cinert`). What a reset and the "warp" stepper compute, not a full
    `mjx.forward` (which also builds contacts and solves constraints, and on a CPU took about
    half of a closed-loop rollout's compile time: `mjx.step` recomputes all of that anyway)."""
    return mjx.com_pos(mjx_model, mjx.kinematics(mjx_model, d))


# What `kinematics` sets (besides the normalised qpos and `_impl.cinert`), by mjx.Data name.
KINEMATIC_FIELDS = ("xanchor", "xaxis", "xpos", "xquat", "xmat", "xipos", "ximat", "geom_xpos", "geom_xmat",
                    "site_xpos", "site_xmat", "subtree_com", "cdof")


class _CKinematics:
    """Host side of the C kinematics: qpos (B, nq) -> the normalised qpos and, per state,
    `KINEMATIC_FIELDS` + cinert as C MuJoCo's mj_kinematics + mj_comPos compute them (float64).

    The work runs on a thread of its own: XLA calls a CPU callback on one of its worker threads, and
    MuJoCo's kinematics called there crashed the process (a segfault after the call returned; the
    same call on a thread of Python's made no trouble). One thread also serialises the devices'
    calls to the one MjData."""

    def __init__(self, model: mujoco.MjModel):
        self.model, self.data = model, mujoco.MjData(model)
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="tapjax-kinematics")
        d = self.data
        self._shapes = {f: (getattr(d, f).shape[0], 3, 3) if f.endswith("mat") else getattr(d, f).shape
                        for f in ("qpos", *KINEMATIC_FIELDS, "cinert")}

    def shapes(self) -> dict[str, tuple[int, ...]]:
        """Each field's shape for one state: the mjx.Data shapes (frames as 3 x 3 matrices)."""
        return self._shapes

    def struct(self, lead: tuple[int, ...], dtype) -> dict[str, jax.ShapeDtypeStruct]:
        """What a call returns for states of batch shape `lead`: a callback's result shapes."""
        return {f: jax.ShapeDtypeStruct(lead + s, dtype) for f, s in self._shapes.items()}

    def __call__(self, qpos) -> dict[str, np.ndarray]:
        """qpos (...lead, nq) -> each field (...lead, *shape) in qpos's dtype."""
        out = self._pool.submit(self._compute, np.array(qpos, np.float64)).result()
        lead, dtype = tuple(qpos.shape[:-1]), np.dtype(qpos.dtype)
        return {f: v.reshape(lead + self._shapes[f]).astype(dtype) for f, v in out.items()}

    def _compute(self, qpos: np.ndarray) -> dict[str, np.ndarray]:
        m, d = self.model, self.data
        flat = np.reshape(qpos, (-1, m.nq))
        out = {f: np.empty((flat.shape[0], *s)) for f, s in self._shapes.items()}
        for i, q in enumerate(flat):
            d.qpos[:] = q
            mujoco.mj_normalizeQuat(m, d.qpos)
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            for f, s in self._shapes.items():
                out[f][i] = np.reshape(getattr(d, f), s)
        return out


def _with_kinematics(d: mjx.Data, fields: dict) -> mjx.Data:
    d = d.replace(qpos=fields["qpos"], **{f: fields[f] for f in KINEMATIC_FIELDS})
    return d.tree_replace({"_impl.cinert": fields["cinert"]}) if hasattr(d._impl, "cinert") else d


def make_kinematics(mj_model: mujoco.MjModel, mjx_model: mjx.Model, backend: str) -> Callable:
    """`kin(d: mjx.Data) -> mjx.Data` with the kinematics of d.qpos current (pure, vmappable): C
    MuJoCo's through a callback for "mujoco" (no XLA compile of `mjx.kinematics`), else `kinematics`."""
    if resolve(backend) != "mujoco":
        return lambda d: kinematics(mjx_model, d)
    host = _CKinematics(mj_model)
    # Under vmap the callback sees the batch axes in front; `host` reads the lead from what arrives.
    return lambda d: _with_kinematics(d, jax.pure_callback(host, host.struct(d.qpos.shape[:-1], d.qpos.dtype), d.qpos,
                                                           vmap_method="broadcast_all"))


def make_stepper(mj_model: mujoco.MjModel, mjx_model: mjx.Model, substeps: int, backend: str) -> Callable:
    """`step(d: mjx.Data) -> mjx.Data` after `substeps` physics steps with `d.ctrl` held (pure, vmappable)."""
    backend = resolve(backend)
    if backend == "mjx":
        def step_mjx(d):
            return jax.lax.scan(lambda x, _: (mjx.step(mjx_model, x), None), d, None, length=substeps)[0]

        return step_mjx

    if backend == "warp":
        return _warp_stepper(mj_model, mjx_model, substeps)
    host, kin = _CRollout(mj_model, substeps), _CKinematics(mj_model)

    def host_fn(time, qpos, qvel, ctrl):  # the substeps, then the kinematics of the last state
        t, q, v = host(time, qpos, qvel, ctrl)
        return t, v, kin(q)

    def step_c(d):
        struct = (jax.ShapeDtypeStruct(d.time.shape, d.time.dtype), jax.ShapeDtypeStruct(d.qvel.shape, d.qvel.dtype),
                  kin.struct(d.qpos.shape[:-1], d.qpos.dtype))
        t, qvel, fields = jax.pure_callback(host_fn, struct, d.time, d.qpos, d.qvel, d.ctrl,
                                            vmap_method="broadcast_all")
        return _with_kinematics(d.replace(time=t, qvel=qvel), fields)

    return step_c


def _warp_stepper(mj_model: mujoco.MjModel, mjx_model: mjx.Model, substeps: int) -> Callable:
    from mujoco.mjx import warp as mjxw  # MJX's bundled MuJoCo Warp; needs warp-lang

    if not mjxw.WARP_INSTALLED:
        raise ImportError("physics 'warp': needs warp-lang (pip install 'tapjax[warp]', i.e. mujoco-mjx[warp])")
    mw = mjx.put_model(mj_model, device=jax.local_devices()[0], impl="warp")

    def run(n, time, qpos, qvel, ctrl):
        """n worlds (leading axis) -> their (time, qpos, qvel) `substeps` steps later."""
        def world(t, q, v, c):
            # naconmax bounds the contacts of all worlds together (MJX's Warp data shares one pool).
            w = mjx.make_data(mj_model, impl="warp", naconmax=WARP_CONTACTS_PER_WORLD * n,
                              njmax=WARP_CONSTRAINTS_PER_WORLD)
            return w.replace(time=t, qpos=q, qvel=v, ctrl=c)

        w = jax.vmap(world)(time, qpos, qvel, ctrl)
        step = jax.vmap(mjx.step, in_axes=(None, 0))
        w = jax.lax.scan(lambda x, _: (step(mw, x), None), w, None, length=substeps)[0]
        return w.time, w.qpos, w.qvel

    @jax.custom_batching.custom_vmap
    def advance(time, qpos, qvel, ctrl):  # one world
        return jax.tree.map(lambda x: x[0], run(1, time[None], qpos[None], qvel[None], ctrl[None]))

    @advance.def_vmap
    def _(axis_size, in_batched, time, qpos, qvel, ctrl):  # the batch size fixes the contact pool
        args = [x if b else jnp.broadcast_to(x, (axis_size,) + x.shape)
                for x, b in zip((time, qpos, qvel, ctrl), in_batched)]
        return run(axis_size, *args), (True, True, True)

    def step_warp(d):
        t, qpos, qvel = advance(d.time, d.qpos, d.qvel, d.ctrl)
        return kinematics(mjx_model, d.replace(time=t, qpos=qpos, qvel=qvel))

    return step_warp
