import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tapjax

T = 20


def _trajectory():
    """a[t] = (t + 1, 100 + t + 1, gripper), gripper +1 for t < 10 and -1 after: every row distinct."""
    t = np.arange(T, dtype=np.float32)
    return jnp.asarray(np.stack([t + 1, 100 + t + 1, np.where(t < 10, 1.0, -1.0)], axis=1))


def test_unresampled_positive_is_the_next_actions_and_negative_the_reversed_previous():
    a = _trajectory()
    s = tapjax.progress_samples(a, jax.random.key(0), num_pairs=64, horizon=4, k_range=(4, 4))
    assert s.positive.shape == s.negative.shape == (64, 4, 3)
    for n in range(64):
        i = int(s.start[n])
        assert 4 <= i <= T - 4
        np.testing.assert_array_equal(s.positive[n], a[i : i + 4])
        rev = np.asarray(a[i - 4 : i][::-1])  # a[i-1], ..., a[i-4]
        np.testing.assert_array_equal(s.negative[n, :, :2], -rev[:, :2])  # motion negated
        np.testing.assert_array_equal(s.negative[n, :, 2], rev[:, 2])  # gripper only reversed
    np.testing.assert_allclose(s.positive_target, 4 / T)
    np.testing.assert_allclose(s.negative_target, -4 / T)


def test_absolute_actions_are_reversed_not_negated():
    a = _trajectory()
    s = tapjax.progress_samples(a, jax.random.key(1), num_pairs=16, horizon=3, k_range=(3, 3), action_type="absolute")
    for n in range(16):
        i = int(s.start[n])
        np.testing.assert_array_equal(s.negative[n], a[i - 3 : i][::-1])


def test_delta_resampling_keeps_the_total_motion_and_takes_the_nearest_gripper():
    # Constant motion (1, 2) per step: k = 5 steps over horizon 10 are 10 steps of (0.5, 1).
    grip = np.where(np.arange(T) % 2 == 0, 1.0, -1.0)
    a = jnp.asarray(np.stack([np.ones(T), 2 * np.ones(T), grip], 1), jnp.float32)
    s = tapjax.progress_samples(a, jax.random.key(2), num_pairs=8, horizon=10, k_range=(5, 5))
    np.testing.assert_allclose(s.positive[:, :, 0], 0.5, rtol=1e-6)
    np.testing.assert_allclose(s.positive[:, :, 1], 1.0, rtol=1e-6)
    np.testing.assert_allclose(s.negative[:, :, :2].sum(1), [[-5.0, -10.0]] * 8, rtol=1e-6)
    for n in range(8):
        i = int(s.start[n])
        np.testing.assert_array_equal(s.positive[n, :, 2], np.repeat(grip[i : i + 5], 2))  # nearest step
    np.testing.assert_allclose(s.positive_target, 5 / T)


def test_delta_resampling_of_varying_motion_keeps_the_sum():
    a = jax.random.normal(jax.random.key(3), (T, 4))
    s = tapjax.progress_samples(a, jax.random.key(4), num_pairs=32, horizon=10, k_range=(3, 8))
    k = np.round(np.asarray(s.positive_target) * T).astype(int)
    assert k.min() >= 3 and k.max() <= 8
    for n in range(32):
        i = int(s.start[n])
        assert k[n] <= i <= T - k[n]
        np.testing.assert_allclose(s.positive[n, :, :3].sum(0), a[i : i + k[n], :3].sum(0), rtol=1e-4, atol=1e-5)


def test_padded_trajectories_use_their_true_length_under_vmap():
    a = jnp.concatenate([_trajectory(), jnp.zeros((12, 3))])  # 20 real steps + 12 padding rows
    batch = jnp.stack([a, a])
    lengths = jnp.array([20, 10])
    fn = jax.vmap(lambda x, n, k: tapjax.progress_samples(x, k, num_pairs=50, horizon=4, k_range=(3, 4), length=n))
    s = fn(batch, lengths, jax.random.split(jax.random.key(5), 2))
    for b, n in enumerate([20, 10]):
        k = np.round(np.asarray(s.positive_target[b]) * n).astype(int)
        assert np.all((k >= 3) & (k <= min(4, n // 2)))
        assert np.all(np.asarray(s.start[b]) + k <= n) and np.all(np.asarray(s.start[b]) - k >= 0)


def test_ood_variants_are_built_from_the_progress_samples():
    a = _trajectory()
    s = tapjax.progress_samples(a, jax.random.key(6), num_pairs=10, horizon=4, k_range=(4, 4))
    pool = jnp.arange(30 * 3, dtype=jnp.float32).reshape(30, 3)
    o = tapjax.ood_variants(s, jax.random.key(7), pool)
    np.testing.assert_array_equal(o.forward, s.positive)
    np.testing.assert_array_equal(o.backward, s.negative)
    np.testing.assert_array_equal(o.half_speed[..., :2], 0.5 * s.positive[..., :2])
    np.testing.assert_array_equal(o.half_speed[..., 2], s.positive[..., 2])
    np.testing.assert_array_equal(o.corrupted[..., :2], s.positive[..., :2])
    np.testing.assert_array_equal(o.corrupted[..., 2], -s.positive[..., 2])
    for n in range(10):  # each random chunk is a contiguous window of the pool
        j = int(o.random[n, 0, 0]) // 3
        np.testing.assert_array_equal(o.random[n], pool[j : j + 4])


def test_bad_progress_inputs_are_named():
    a = _trajectory()
    with pytest.raises(ValueError, match="need at least 6"):
        tapjax.progress_samples(a[:5], jax.random.key(0), k_range=(3, 12))
    with pytest.raises(ValueError, match="k_range"):
        tapjax.progress_samples(a, jax.random.key(0), k_range=(5, 3))
    with pytest.raises(ValueError, match="non-finite"):
        tapjax.progress_samples(a.at[3, 0].set(jnp.nan), jax.random.key(0))
    with pytest.raises(ValueError, match="action_type"):
        tapjax.progress_samples(a, jax.random.key(0), action_type="joint")
    with pytest.raises(ValueError, match="length"):
        tapjax.progress_samples(a, jax.random.key(0), length=40)
