"""Nothing silently wrong at the library's edges: non-finite inputs and out-of-domain traced values
inside jit are excluded or flagged, shapes and keys are checked at trace time with a named message,
and work too large for the device is refused before it allocates."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import A, H

import tapjax
from tapjax import inference


def test_a_traced_nan_threshold_keeps_nothing_and_flags_the_selection():
    cands = jnp.arange(3.0)[:, None, None] * jnp.ones((3, 2, 2))
    scores = jnp.array([0.1, 0.3, 0.2])
    sel = jax.jit(lambda t: tapjax.select(cands, scores, t))(jnp.float32(jnp.nan))
    assert not bool(sel.valid) and not bool(sel.kept.any())
    np.testing.assert_allclose(sel.action, cands[1])  # the best valid candidate, flagged
    ok = jax.jit(lambda t: tapjax.select(cands, scores, t))(jnp.float32(0.15))
    assert bool(ok.valid) and ok.kept.tolist() == [False, True, True]


def test_the_mixture_never_draws_from_a_non_finite_component():
    mu = jnp.array([[0.0, 0.0], [jnp.nan, 1.0], [10.0, 10.0]])
    logvar = jnp.array([[0.0, 0.0], [0.0, 0.0], [1e4, 1e4]])  # component 2: an overflowing variance
    z = jax.jit(lambda k: tapjax.mixture_posterior_sample(k, mu, logvar, 4000))(jax.random.key(0))
    assert bool(jnp.all(jnp.isfinite(z)))
    # Components 0 and 2 each take about half the draws; component 2's std is clamped to exp(15).
    far = np.asarray(jnp.abs(z[:, 0]) > 50)
    assert 0.45 < far.mean() < 0.55
    none = tapjax.mixture_posterior_sample(jax.random.key(1), jnp.full((2, 2), jnp.nan), jnp.zeros((2, 2)), 5)
    assert bool(jnp.all(jnp.isnan(none)))
    # All components finite: the same draws as before (a component index uniform with replacement).
    mu2, lv2 = jnp.array([[0.0], [5.0]]), jnp.zeros((2, 1))
    z2 = tapjax.mixture_posterior_sample(jax.random.key(2), mu2, lv2, 8)
    k_idx, k_eps = jax.random.split(jax.random.key(2))
    want = mu2[jax.random.randint(k_idx, (8,), 0, 2)] + jax.random.normal(k_eps, (8, 1))
    np.testing.assert_allclose(z2, want, rtol=1e-6)


def test_the_gaussian_fit_leaves_out_a_chunk_with_a_nan():
    chunks = jnp.stack([jnp.zeros((H, A)), jnp.ones((H, A)), jnp.full((H, A), 7.0).at[3, 2].set(jnp.nan)])
    key = jax.random.key(0)
    got = jax.jit(lambda c: tapjax.gaussian_sample(key, c, 16))(chunks)
    np.testing.assert_allclose(got, tapjax.gaussian_sample(key, chunks[:2], 16), rtol=1e-6)
    assert bool(jnp.all(jnp.isnan(tapjax.gaussian_sample(key, chunks[2:], 4))))


def test_a_traced_length_past_the_episode_is_clamped():
    actions = jnp.ones((30, 7))
    s = jax.jit(lambda n: tapjax.progress_samples(actions, jax.random.key(0), num_pairs=500, length=n))(
        jnp.int32(1000))
    start = np.asarray(s.start)
    assert start.min() >= 3 and start.max() <= 30 - 3


def test_mmd_leaves_out_non_finite_rows_and_flags_a_bad_bandwidth():
    x = jax.random.normal(jax.random.key(0), (20, 3))
    y = jax.random.normal(jax.random.key(1), (15, 3)) + 1.0
    ref = tapjax.mmd(x, y, 2.0)
    np.testing.assert_allclose(tapjax.mmd(x.at[4, 1].set(jnp.nan), y, 2.0), tapjax.mmd(jnp.delete(x, 4, 0), y, 2.0),
                               rtol=1e-5)
    assert np.isfinite(float(ref))
    assert np.isnan(float(jax.jit(lambda g: tapjax.mmd(x, y, g))(jnp.float32(-1.0))))
    with pytest.raises(ValueError, match="gamma: expected a finite number > 0"):
        tapjax.mmd(x, y, -1.0)


def _policy(params, obs, instr, key):
    return jnp.tanh(jax.random.normal(key, (obs.shape[0], H, A)))


def test_the_compiled_call_checks_shapes_keys_and_the_policy_when_traced(models, batch):
    obs, instr, chunks = batch
    cfg = tapjax.SamplerConfig(num_policy=4, num_samples=2, gripper_dims=(-1,))
    fn = tapjax.make_sample_and_select(cfg)
    wide = jnp.concatenate([obs, obs[:, :1]], axis=1)  # 64 wide for a verifier of 63
    with pytest.raises(ValueError, match=r"obs: expected shape \(\?, 63\)"):
        fn(models, wide, instr, jax.random.key(0), chunks)
    with pytest.raises(ValueError, match=r"key: expected one jax.random.key\(...\), got keys of shape \(3,\)"):
        fn(models, obs, instr, jax.random.split(jax.random.key(0), 3), chunks)
    with pytest.raises(ValueError, match=r"policy_chunks: expected N = config.num_policy = 4"):
        fn(models, obs, instr, jax.random.key(0), chunks[:, :3])
    with pytest.raises(ValueError, match=rf"instruction: expected shape \(3, {instr.shape[1]}\)"):
        fn(models, obs, instr[:, :-1], jax.random.key(0), chunks)  # an embedding one entry short
    long = lambda p, o, t, k: jnp.zeros((o.shape[0], H + 1, A))  # noqa: E731
    with pytest.raises(ValueError, match=r"policy: returned chunks of shape \(3, 11, 7\); expected \(B, H, A\)"):
        tapjax.make_sample_and_select(cfg, long)(models, obs, instr, jax.random.key(0))
    out = fn(models, obs, instr, jax.random.key(0), chunks)  # the right shapes still run
    assert out.action.shape == (3, H, A)


def test_functions_that_take_a_key_say_what_they_got():
    with pytest.raises(ValueError, match=r"key: expected one jax.random.key\(...\), got int 3"):
        tapjax.gaussian_sample(3, jnp.zeros((2, H, A)), 4)
    with pytest.raises(ValueError, match=r"key: expected one jax.random.key\(...\), got keys of shape \(2,\)"):
        tapjax.mixture_posterior_sample(jax.random.split(jax.random.key(0)), jnp.zeros((2, 3)), jnp.zeros((2, 3)), 4)
    with pytest.raises(ValueError, match=r"key: expected one jax.random.key\(...\), got float"):
        tapjax.progress_samples(jnp.zeros((20, 7)), 0.5)
    tapjax.gaussian_sample(jax.random.PRNGKey(0), jnp.zeros((2, H, A)), 4)  # a legacy raw key is a key


def test_the_policy_the_vae_and_the_rollout_say_what_key_they_got(models):
    from conftest import TINY_VERIFIER

    from tapjax import policies, rollout

    pol = policies.init_model(tapjax.PolicyConfig(backbone=TINY_VERIFIER.backbone, width=16, mlp_dim=16,
                                                  num_heads=2, num_layers=1, flow_steps=2), 0)
    obs = jnp.zeros((2, TINY_VERIFIER.obs_dim))
    emb = jnp.asarray(tapjax.language.embed(["open the drawer"] * 2))
    with pytest.raises(ValueError, match=r"key: expected one jax.random.key\(...\), got int 7"):
        policies.sample(pol, obs, emb, 7)
    with pytest.raises(ValueError, match=r"key: expected one jax.random.key\(...\), got keys of shape \(2,\)"):
        tapjax.vae.loss(models.vae, jnp.zeros((2, H, A)), jax.random.split(jax.random.key(0)))

    def never(*a):  # the checks come first: no environment is reset, nothing is decided
        raise AssertionError("ran")

    def oom(*a):
        raise RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 280000000000 bytes.")

    env = type("Env", (), {"reset": staticmethod(never), "step": staticmethod(never), "config": "never"})()
    run = rollout.make_rollout(env, never, rollout.RolloutConfig("chunk", execute=2, num_cycles=1, loop="host"))
    with pytest.raises(ValueError, match=r"keys: expected a batch of 3 keys \(jax.random.split\(key, 3\)\), "
                                         r"got keys of shape \(2,\)"):
        run(None, jax.random.split(jax.random.key(0), 2), jnp.arange(3), jax.random.key(1))
    with pytest.raises(ValueError, match=r"key: expected one jax.random.key\(...\), got int 1"):
        run(None, jax.random.split(jax.random.key(0), 3), jnp.arange(3), 1)
    with pytest.raises(ValueError, match=r"task_arg: expected one task index"):
        run(None, jax.random.split(jax.random.key(0), 3), 2, jax.random.key(1))
    # An allocation that fails inside the rollout is named with its batch.
    env = type("Env", (), {"reset": staticmethod(oom), "step": staticmethod(never), "config": "oom"})()
    run = rollout.make_rollout(env, never, rollout.RolloutConfig("chunk", execute=2, num_cycles=1, loop="host"))
    with pytest.raises(MemoryError, match=r"rollout: out of device memory with a batch of 3 environments"):
        run(None, jax.random.split(jax.random.key(0), 3), jnp.arange(3), jax.random.key(1))


def test_work_too_large_for_the_device_is_refused_with_its_sizes(models, batch):
    with pytest.raises(ValueError, match=r"M = 1000000000000 latents of D = 24 from N = 4 components needs about "
                                         r".* GiB, more than"):
        tapjax.mixture_posterior_sample(jax.random.key(0), jnp.zeros((4, 24)), jnp.zeros((4, 24)), 10**12)
    big = jax.ShapeDtypeStruct((10**6, 70), jnp.float32)  # shapes only: nothing of that size is made
    with pytest.raises(ValueError, match=r"mmd: 1000000 x 1000000 samples of 70 dims needs about"):
        jax.eval_shape(lambda x: tapjax.mmd(x, x, 2.0), big)
    with pytest.raises(ValueError, match=r"gaussian_sample: M = 1000000000000 chunks of \(10, 7\) needs about"):
        tapjax.gaussian_sample(jax.random.key(0), jnp.zeros((4, H, A)), 10**12)
    obs, instr, chunks = batch
    cfg = tapjax.SamplerConfig(num_policy=4, num_samples=10**9)
    with pytest.raises(ValueError, match=r"sample_and_select: B = 3 environments x K = 1000000004 candidates"):
        inference.sample_and_select(models, obs, instr, jax.random.key(0), cfg, policy_chunks=chunks)
    many = jax.ShapeDtypeStruct((3, 10**9, H, A), jnp.float32)
    with pytest.raises(ValueError, match=r"verifier.score: B = 3 states x K = 1000000000 candidates \(shared\) needs"):
        jax.eval_shape(lambda c: tapjax.verifier.score(models.verifier, obs, instr, c), many)


def test_an_allocation_failure_is_named_with_its_sizes(models, batch, monkeypatch):
    """Where no estimate foresaw it, XLA's out-of-memory error comes back naming the sizes."""
    obs, instr, chunks = batch

    def oom(*a, **k):
        raise RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 280000000000 bytes.")

    monkeypatch.setattr(inference, "_jitted", oom)
    with pytest.raises(MemoryError, match=r"sample_and_select: out of device memory with B = 3 environments x K = 10"):
        inference.sample_and_select(models, obs, instr, jax.random.key(0), tapjax.SamplerConfig(num_samples=6),
                                    policy_chunks=chunks)
