import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tapjax


def test_mixture_component_frequencies_and_moments():
    """60k draws from three far-apart components: each is picked 1/3 of the time (binomial sd 0.0019,
    tolerance 0.01) and its draws have the component's mean and variance (tolerance ~5 sd)."""
    mu = jnp.array([[-50.0, 0.0], [0.0, 50.0], [50.0, 0.0]])
    logvar = jnp.log(jnp.array([[1.0, 4.0], [0.25, 1.0], [9.0, 0.5]]))
    n = 60_000
    z = np.asarray(jax.jit(tapjax.mixture_posterior_sample, static_argnums=3)(jax.random.key(0), mu, logvar, n))
    assert z.shape == (n, 2)
    comp = np.argmin(((z[:, None, :] - np.asarray(mu)[None]) ** 2).sum(-1), axis=1)
    for i in range(3):
        zi = z[comp == i]
        assert abs(len(zi) / n - 1 / 3) < 0.01
        var = np.exp(np.asarray(logvar[i]))
        np.testing.assert_allclose(zi.mean(0), mu[i], atol=5 * np.sqrt(var / len(zi)).max())
        np.testing.assert_allclose(zi.var(0), var, rtol=0.05)


def test_mixture_with_one_component_is_that_gaussian():
    z = tapjax.mixture_posterior_sample(jax.random.key(1), jnp.array([[3.0]]), jnp.array([[0.0]]), 20_000)
    assert abs(float(z.mean()) - 3.0) < 0.04 and abs(float(z.std()) - 1.0) < 0.03


def test_gaussian_sampler_moments():
    actions = jax.random.normal(jax.random.key(2), (4, 2, 3)) * jnp.array([1.0, 2.0, 0.5])
    draws = tapjax.gaussian_sample(jax.random.key(3), actions, 50_000)
    assert draws.shape == (50_000, 2, 3)
    std = actions.std(0)
    np.testing.assert_allclose(draws.mean(0), actions.mean(0), atol=float(5 * std.max() / np.sqrt(50_000)))
    np.testing.assert_allclose(draws.std(0), std, rtol=0.03)


def test_gaussian_std_floor_for_identical_chunks():
    actions = jnp.ones((4, 2, 3))
    draws = tapjax.gaussian_sample(jax.random.key(4), actions, 20_000, std_floor=0.01)
    assert np.all(np.isfinite(draws))
    np.testing.assert_allclose(draws.std(0), 0.01, rtol=0.05)
    np.testing.assert_allclose(draws.mean(0), 1.0, atol=1e-3)


def test_sample_policy_draws_with_split_keys():
    def policy(params, obs, instr, key):  # (B, O) -> (B, 2, 1): obs-dependent mean + noise
        return params * obs[:, :2, None] + jax.random.normal(key, (obs.shape[0], 2, 1))

    obs, instr, key = jnp.arange(6.0).reshape(3, 2), jnp.zeros((3, 1), jnp.int32), jax.random.key(5)
    out = tapjax.sample_policy(policy, 2.0, obs, instr, key, 4)
    assert out.shape == (3, 4, 2, 1)
    for i, k in enumerate(jax.random.split(key, 4)):
        np.testing.assert_allclose(out[:, i], policy(2.0, obs, instr, k), rtol=1e-6)
    assert not np.allclose(out[:, 0], out[:, 1])


def test_bad_sampler_inputs_are_named():
    mu = jnp.zeros((4, 8))
    with pytest.raises(ValueError, match="logvar: expected shape"):
        tapjax.mixture_posterior_sample(jax.random.key(0), mu, jnp.zeros((4, 7)), 3)
    with pytest.raises(ValueError, match="mu: expected shape"):
        tapjax.mixture_posterior_sample(jax.random.key(0), jnp.zeros((8,)), jnp.zeros((8,)), 3)
    with pytest.raises(ValueError, match="num_samples"):
        tapjax.mixture_posterior_sample(jax.random.key(0), mu, mu, -1)
    with pytest.raises(ValueError, match="floating dtype"):
        tapjax.gaussian_sample(jax.random.key(0), jnp.zeros((4, 10, 7), jnp.int32), 3)
    with pytest.raises(ValueError, match="N >= 1"):
        tapjax.gaussian_sample(jax.random.key(0), jnp.zeros((0, 10, 7)), 3)


def test_the_mixture_spread_scales_each_draws_distance_from_its_component_mean():
    mu = jnp.array([[0.0, 0.0], [20.0, -20.0]])
    logvar = jnp.log(jnp.array([[1.0, 4.0], [0.25, 1.0]]))
    key = jax.random.key(3)
    one = tapjax.sampling.mixture_posterior_sample(key, mu, logvar, 64)
    half = tapjax.sampling.mixture_posterior_sample(key, mu, logvar, 64, scale=0.5)
    zero = np.asarray(tapjax.sampling.mixture_posterior_sample(key, mu, logvar, 64, scale=0.0))
    # same key: the same components and noise, the deviation from the picked mean halved
    picked = np.where(np.asarray(one)[:, :1] > 10.0, 1, 0)  # the components are 20 std apart in dim 0
    means = np.asarray(mu)[picked[:, 0]]
    np.testing.assert_allclose(np.asarray(half) - means, 0.5 * (np.asarray(one) - means), atol=1e-5)
    np.testing.assert_allclose(zero, means, atol=1e-6)  # spread 0: every draw is a component's mean
    with pytest.raises(ValueError, match="scale"):
        tapjax.sampling.mixture_posterior_sample(key, mu, logvar, 4, scale=-1.0)
    with pytest.raises(ValueError, match="posterior_scale"):
        tapjax.SamplerConfig(posterior_scale=float("nan"))
