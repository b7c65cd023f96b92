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
    k = lambda u, v: jnp.mean(jnp.exp(-gamma * _sq_dists(u, v)))  # noqa: E731
    return jnp.sqrt(jnp.maximum(k(x, x) + k(y, y) - 2.0 * k(x, y), 0.0))
