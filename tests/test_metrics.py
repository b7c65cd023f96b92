import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tapjax


def _mmd_loop(x, y, gamma):
    k = lambda u, v: math.exp(-gamma * sum((a - b) ** 2 for a, b in zip(u, v)))  # noqa: E731
    mean = lambda p, q: sum(k(u, v) for u in p for v in q) / (len(p) * len(q))  # noqa: E731
    return math.sqrt(max(mean(x, x) + mean(y, y) - 2 * mean(x, y), 0.0))


@pytest.mark.parametrize("gamma", [0.5, 2.0, 10.0])
def test_mmd_matches_a_double_loop(gamma):
    x = np.asarray(jax.random.normal(jax.random.key(0), (7, 3)))
    y = np.asarray(jax.random.normal(jax.random.key(1), (5, 3)) + 0.5)
    np.testing.assert_allclose(tapjax.mmd(jnp.asarray(x), jnp.asarray(y), gamma),
                               _mmd_loop(x.tolist(), y.tolist(), gamma),
                               rtol=1e-5)


def test_mmd_hand_checked_and_zero_for_identical_sets():
    # x = {0}, y = {1}, gamma = 1: Kxx = Kyy = 1, Kxy = e^-1, MMD = sqrt(2 - 2/e).
    np.testing.assert_allclose(tapjax.mmd(jnp.zeros((1, 1)), jnp.ones((1, 1)), 1.0), math.sqrt(2 - 2 / math.e),
                               rtol=1e-6)
    x = jax.random.normal(jax.random.key(2), (6, 4))
    assert float(tapjax.mmd(x, x, 3.0)) < 1e-3  # clipped at 0 before the square root: never NaN


def test_bad_mmd_inputs_are_named():
    with pytest.raises(ValueError, match="y: expected shape"):
        tapjax.mmd(jnp.zeros((3, 2)), jnp.zeros((3, 4)), 1.0)
    with pytest.raises(ValueError, match="gamma"):
        tapjax.mmd(jnp.zeros((3, 2)), jnp.zeros((3, 2)), 0.0)
