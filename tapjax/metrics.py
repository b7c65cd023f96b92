"""Distribution metrics."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from tapjax import _checks


def _sq_dists(x: jax.Array, y: jax.Array) -> jax.Array:
    """(n, d), (m, d) -> (n, m) squared Euclidean distances, computed directly (no expansion trick)."""
    return jnp.sum((x[:, None, :] - y[None, :, :]) ** 2, axis=-1)


def mmd(x: jax.Array, y: jax.Array, gamma: float) -> jax.Array:
    """Maximum mean discrepancy with the RBF kernel k(u, v) = exp(-gamma |u - v|^2).

    The square root of the biased estimate mean K_xx + mean K_yy - 2 mean K_xy, clipped at 0.
    Inside jit too: rows with a non-finite entry are left out (NaN when one side has none left),
    and a non-finite or non-positive (traced) gamma gives NaN.

    Args:
      x: (n, d) samples.
      y: (m, d) samples.
      gamma: kernel bandwidth parameter, > 0.
    Returns:
      () scalar.
    """
    _checks.check_array("x", x, ndim=2)
    _checks.check_array("y", y, shape=(None, x.shape[1]))
    if x.shape[0] < 1 or y.shape[0] < 1:
        raise ValueError(f"x, y: expected at least one sample each, got shapes {tuple(x.shape)} and {tuple(y.shape)}")
    if _checks.is_concrete(gamma) and not (float(gamma) > 0 and np.isfinite(float(gamma))):
        raise ValueError(f"gamma: expected a finite number > 0, got {gamma!r}")
    n, m, d = x.shape[0], y.shape[0], x.shape[1]
    _checks.check_memory("mmd", 4.0 * max(n, m) ** 2 * d, f"{n} x {m} samples of {d} dims")
    wx, wy = jnp.all(jnp.isfinite(x), axis=1), jnp.all(jnp.isfinite(y), axis=1)
    x, y = jnp.where(wx[:, None], x, 0.0), jnp.where(wy[:, None], y, 0.0)

    def k(u, wu, v, wv):
        w = wu[:, None] & wv[None, :]
        return jnp.sum(jnp.where(w, jnp.exp(-gamma * _sq_dists(u, v)), 0.0)) / jnp.sum(w)

    out = jnp.sqrt(jnp.maximum(k(x, wx, x, wx) + k(y, wy, y, wy) - 2.0 * k(x, wx, y, wy), 0.0))
    gamma_ok = jnp.isfinite(gamma) & (jnp.asarray(gamma) > 0)
    return jnp.where(gamma_ok & jnp.any(wx) & jnp.any(wy), out, jnp.nan)
