import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY_VAE, A, H

import tapjax
from tapjax import inference
from tapjax.config import STRATEGIES

CFG = tapjax.SamplerConfig(num_policy=4, num_samples=6, threshold=0.0, gripper_dims=(-1,))


def _policy(params, obs, instr, key):
    """A stochastic stand-in policy: (B, O) -> (B, H, A), mean from obs, noise from key."""
    mean = jnp.tanh(obs[:, :A] * params)[:, None, :]
    return jnp.clip(mean + 0.3 * jax.random.normal(key, (obs.shape[0], H, A)), -1, 1)


def test_shapes_and_the_candidate_pool(models, batch):
    obs, instr, chunks = batch
    out = tapjax.sample_and_select(models, obs, instr, jax.random.key(0), CFG, policy_chunks=chunks)
    assert out.action.shape == (3, H, A)
    assert out.candidates.shape == (3, 10, H, A) and out.scores.shape == out.kept.shape == (3, 10)
    assert out.valid.shape == (3,) and bool(out.valid.all())
    np.testing.assert_array_equal(out.candidates[:, :4], chunks)  # the N policy chunks come first
    # The M decoded chunks are the VAE's decoding of mixture draws, not copies of the policy chunks.
    assert not np.allclose(out.candidates[:, 4:5], out.candidates[:, :1])
    assert set(np.unique(out.action[..., -1])) <= {-1.0, 1.0}  # gripper binarised


@pytest.mark.slow
def test_jit_and_no_jit_agree(models, batch):
    obs, instr, chunks = batch
    key = jax.random.key(1)
    jitted = tapjax.sample_and_select(models, obs, instr, key, CFG, policy_chunks=chunks)
    with jax.disable_jit():
        eager = tapjax.sample_and_select(models, obs, instr, key, CFG, policy_chunks=chunks)
    for a, b in zip(jitted, eager):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_second_call_with_same_shapes_does_not_retrace(models, batch):
    obs, instr, chunks = batch
    cfg = dataclasses.replace(CFG, num_samples=5)  # a config no other test compiles
    before = inference._jitted._cache_size()
    tapjax.sample_and_select(models, obs, instr, jax.random.key(2), cfg, policy_chunks=chunks)
    tapjax.sample_and_select(models, obs + 1.0, instr, jax.random.key(3), cfg, policy_chunks=chunks * 0.5)
    assert inference._jitted._cache_size() == before + 1


def test_deterministic_per_key(models, batch):
    obs, instr, chunks = batch
    def run(k):
        return tapjax.sample_and_select(models, obs, instr, jax.random.key(k), CFG, policy_chunks=chunks)

    a, b, c = run(4), run(4), run(5)
    np.testing.assert_array_equal(a.candidates, b.candidates)
    np.testing.assert_array_equal(a.action, b.action)
    assert not np.allclose(a.candidates[:, 4:], c.candidates[:, 4:])


def test_policy_callable_and_every_strategy(models, batch):
    """A policy callable with every sampler compiled in (one program): environment i draws its M
    candidates with STRATEGIES[i]; the N policy chunks come first whatever the sampler."""
    obs, instr, _ = batch
    key = jax.random.key(6)
    every = dataclasses.replace(CFG, strategy=STRATEGIES)
    assert len(STRATEGIES) == obs.shape[0] == 3
    out = tapjax.sample_and_select(models, obs, instr, key, every, policy=_policy, policy_params=jnp.float32(2.0),
                                   knobs=tapjax.default_knobs(every, 3, sampler=np.arange(3, dtype=np.int32)))
    k_policy = jax.random.split(key, 3)[0]
    want = tapjax.sample_policy(_policy, jnp.float32(2.0), obs, instr, k_policy, 4)
    np.testing.assert_allclose(out.candidates[:, :4], want, rtol=1e-5, atol=1e-6)
    assert out.candidates.shape == (3, 10, H, A) and bool(jnp.all(jnp.isfinite(out.scores)))
    none = tapjax.sample_and_select(models, obs, instr, key, dataclasses.replace(CFG, num_samples=0),
                                    policy=_policy, policy_params=jnp.float32(2.0))
    assert none.candidates.shape == (3, 4, H, A)


def test_scoring_modes_give_the_same_scores(models, batch):
    obs, instr, chunks = batch
    key = jax.random.key(7)
    shared = tapjax.sample_and_select(models, obs, instr, key, CFG, policy_chunks=chunks)
    per = tapjax.sample_and_select(models, obs, instr, key, dataclasses.replace(CFG, scoring="per_candidate"),
                                   policy_chunks=chunks)
    np.testing.assert_allclose(shared.scores, per.scores, rtol=1e-4, atol=1e-5)


def test_the_backbone_on_its_own_stream_gives_the_same_decision(models, batch):
    """backbone_stream = 1 marks the backbone's call for GPU stream 1 (one op of the lowered program
    carries the mark: none inside it, which XLA would make nested async calls; a CPU runs it in order)
    and changes no number: same candidates, scores and action."""
    obs, instr, chunks = batch
    key = jax.random.key(8)
    cfg = dataclasses.replace(CFG, backbone_stream=1)
    one = tapjax.sample_and_select(models, obs, instr, key, CFG, policy_chunks=chunks)
    two = tapjax.sample_and_select(models, obs, instr, key, cfg, policy_chunks=chunks)
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a, b)
    lowered = {s: inference._jitted.lower(models, obs, instr, key, chunks, None,
                                          inference.default_knobs(c, obs.shape[0]), config=c, policy=None).as_text()
               for s, c in ((0, CFG), (1, cfg))}
    assert "_xla_stream_annotation" not in lowered[0]
    assert lowered[1].count('_xla_stream_annotation = "1"') == 1
    assert lowered[1].count('scheduler_hint = "force_delay_async"') == 1
    with pytest.raises(ValueError, match="backbone_stream"):
        dataclasses.replace(CFG, backbone_stream=-1)
    with pytest.raises(ValueError, match="per_candidate"):
        dataclasses.replace(CFG, backbone_stream=1, scoring="per_candidate")


def test_selected_action_follows_select(models, batch):
    obs, instr, chunks = batch
    out = tapjax.sample_and_select(models, obs, instr, jax.random.key(8), CFG, policy_chunks=chunks)
    sel = tapjax.select(out.candidates, out.scores, CFG.threshold, gripper_dims=CFG.gripper_dims)
    np.testing.assert_allclose(out.action, sel.action, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(out.kept, sel.kept)
    # sign_gripper=False (for executors that average overlapping chunks, then sign): the same
    # selection with the gripper left as the weighted average; only the gripper dim differs.
    raw = tapjax.sample_and_select(models, obs, instr, jax.random.key(8), dataclasses.replace(CFG, sign_gripper=False),
                                   policy_chunks=chunks)
    unsigned = tapjax.select(out.candidates, out.scores, CFG.threshold)
    np.testing.assert_allclose(raw.action, unsigned.action, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(raw.action[..., :-1], out.action[..., :-1], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.where(raw.action[..., -1] >= 0, 1.0, -1.0), out.action[..., -1])
    assert not set(np.unique(raw.action[..., -1])) <= {-1.0, 1.0}


def test_factory_matches_the_function(models, batch):
    obs, instr, chunks = batch
    fn = tapjax.make_sample_and_select(CFG)
    a = fn(models, obs, instr, jax.random.key(9), chunks)
    b = tapjax.sample_and_select(models, obs, instr, jax.random.key(9), CFG, policy_chunks=chunks)
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)


def test_bad_inputs_are_named(models, batch):
    obs, instr, chunks = batch
    key = jax.random.key(0)
    call = lambda **kw: tapjax.sample_and_select(  # noqa: E731
        kw.pop("models", models), kw.pop("obs", obs), kw.pop("instr", instr), kw.pop("key", key),
        kw.pop("config", CFG), **{"policy_chunks": chunks, **kw})
    with pytest.raises(ValueError, match="policy_chunks: expected N = config.num_policy = 4 chunks per env, got 3"):
        call(policy_chunks=chunks[:, :3])
    with pytest.raises(ValueError, match=r"policy_chunks: expected shape \(3, \?, 10, 7\)"):
        call(policy_chunks=chunks[..., :6])
    with pytest.raises(ValueError, match="policy_chunks: expected a floating dtype"):
        call(policy_chunks=chunks.astype(jnp.int32))
    with pytest.raises(ValueError, match="obs: expected a floating dtype"):
        call(obs=obs.astype(jnp.int32))
    with pytest.raises(ValueError, match="obs: contains"):
        call(obs=obs.at[0, 0].set(jnp.inf))
    with pytest.raises(ValueError, match="policy: a policy callable is needed"):
        call(policy_chunks=None)
    with pytest.raises(ValueError, match="num_policy"):
        tapjax.SamplerConfig(num_policy=0)
    with pytest.raises(ValueError, match="num_samples"):
        tapjax.SamplerConfig(num_samples=-1)
    with pytest.raises(ValueError, match="threshold"):
        tapjax.SamplerConfig(threshold=-0.1)
    with pytest.raises(ValueError, match="threshold"):
        tapjax.SamplerConfig(threshold=float("inf"))
    with pytest.raises(ValueError, match=r"key: expected one jax.random.key\(...\), got an array of dtype float32"):
        call(key=jnp.zeros(3))
    with pytest.raises(ValueError, match=r"key: expected one jax.random.key\(...\), got int 0"):
        call(key=0)
    with pytest.raises(ValueError, match=r"key: expected one jax.random.key\(...\), got keys of shape \(3,\)"):
        call(key=jax.random.split(key, 3))
    with pytest.raises(ValueError, match="gripper_dims"):
        call(config=dataclasses.replace(CFG, gripper_dims=(7,)))


def test_config_and_params_mismatch_are_named(models, batch):
    obs, instr, chunks = batch
    key = jax.random.key(0)
    # Params of a latent-8 VAE under a config that says latent 16.
    wrong = models.vae.replace(config=dataclasses.replace(TINY_VAE, latent_dim=16))
    with pytest.raises(ValueError, match="models.vae: params do not match its config"):
        tapjax.sample_and_select(tapjax.TapModels(models.verifier, wrong), obs, instr, key, CFG, policy_chunks=chunks)
    other_h = tapjax.vae.init_model(dataclasses.replace(TINY_VAE, horizon=8), 0)
    with pytest.raises(ValueError, match=r"the VAE reads chunks of \(H, A\) = \(8, 7\)"):
        tapjax.sample_and_select(tapjax.TapModels(models.verifier, other_h), obs, instr, key, CFG, policy_chunks=chunks)
    with pytest.raises(ValueError, match="models.vae: the 'posterior' strategy needs"):
        tapjax.sample_and_select(tapjax.TapModels(models.verifier), obs, instr, key, CFG, policy_chunks=chunks)
    gauss = tapjax.sample_and_select(tapjax.TapModels(models.verifier), obs, instr, key,
                                     dataclasses.replace(CFG, strategy="gaussian"), policy_chunks=chunks)
    assert gauss.candidates.shape == (3, 10, H, A)  # no VAE needed for the Gaussian baseline


def test_nan_policy_chunk_is_never_selected(models, batch):
    obs, instr, chunks = batch
    bad = chunks.at[:, 0].set(jnp.nan)
    cfg = dataclasses.replace(CFG, strategy="gaussian", num_samples=0)
    out = tapjax.sample_and_select(models, obs, instr, jax.random.key(0), cfg, policy_chunks=bad)
    assert not bool(out.kept[:, 0].any()) and bool(jnp.all(jnp.isfinite(out.action)))


def test_knobs_are_per_environment_and_default_to_the_config(models, batch):
    obs, instr, chunks = batch
    key = jax.random.key(11)
    cfg = dataclasses.replace(CFG, threshold=0.0)
    plain = tapjax.sample_and_select(models, obs, instr, key, cfg, policy_chunks=chunks)
    same = tapjax.sample_and_select(models, obs, instr, key, cfg, policy_chunks=chunks,
                                    knobs=tapjax.default_knobs(cfg, 3))
    np.testing.assert_array_equal(plain.action, same.action)
    # Env 0: nothing passes (the best candidate); env 1: only the first (policy) candidate counts;
    # env 2: the lowest-scoring candidate (sign -1, nothing passes).
    kn = tapjax.default_knobs(cfg, 3, threshold=np.array([1e9, 1e9, 1e9], np.float32),
                              active=np.array([10, 1, 10], np.int32), sign=np.array([1, 1, -1], np.float32))
    out = tapjax.sample_and_select(models, obs, instr, key, cfg, policy_chunks=chunks, knobs=kn)
    sc = np.asarray(plain.scores)
    binar = lambda x: tapjax.selection.binarize(x, (-1,))  # noqa: E731
    np.testing.assert_allclose(out.action[0], binar(plain.candidates[0, sc[0].argmax()]), atol=1e-6)
    np.testing.assert_allclose(out.action[1], binar(plain.candidates[1, 0]), atol=1e-6)
    np.testing.assert_allclose(out.action[2], binar(plain.candidates[2, sc[2].argmin()]), atol=1e-6)
    assert np.isnan(np.asarray(out.scores)[1, 1:]).all() and not np.isnan(np.asarray(out.scores)[1, 0])
    with pytest.raises(ValueError, match=r"knobs.active: expected values in \[1, 10\]"):
        tapjax.sample_and_select(models, obs, instr, key, cfg, policy_chunks=chunks,
                                 knobs=tapjax.default_knobs(cfg, 3, active=11))
    with pytest.raises(ValueError, match="knobs.sign"):
        tapjax.sample_and_select(models, obs, instr, key, cfg, policy_chunks=chunks,
                                 knobs=tapjax.default_knobs(cfg, 3, sign=0.5))


def test_only_the_configured_samplers_are_compiled_and_knobs_pick_among_them(models, batch):
    obs, instr, chunks = batch
    key = jax.random.key(12)
    both = dataclasses.replace(CFG, strategy=("gaussian", "posterior"))
    g = tapjax.sample_and_select(models, obs, instr, key, dataclasses.replace(CFG, strategy="gaussian"),
                                 policy_chunks=chunks)
    p = tapjax.sample_and_select(models, obs, instr, key, CFG, policy_chunks=chunks)
    mix = tapjax.sample_and_select(models, obs, instr, key, both, policy_chunks=chunks,
                                   knobs=tapjax.default_knobs(both, 3, sampler=np.array([0, 1, 0], np.int32)))
    np.testing.assert_allclose(mix.candidates[0], g.candidates[0], atol=1e-6)
    np.testing.assert_allclose(mix.candidates[1], p.candidates[1], atol=1e-6)
    # The Gaussian baseline compiled alone reads no VAE (it runs without one); compiled beside the
    # posterior sampler, the VAE is required.
    gauss_only = tapjax.TapModels(verifier=models.verifier, vae=None)
    alone = tapjax.sample_and_select(gauss_only, obs, instr, key, dataclasses.replace(CFG, strategy="gaussian"),
                                     policy_chunks=chunks)
    np.testing.assert_allclose(alone.candidates, g.candidates, atol=1e-6)
    with pytest.raises(ValueError, match="needs an Action-VAE"):
        tapjax.sample_and_select(gauss_only, obs, instr, key, both, policy_chunks=chunks)
    with pytest.raises(ValueError, match="not compiled in"):
        tapjax.default_knobs(CFG, 3, sampler="gaussian")


def test_the_rule_knob_picks_a_compiled_rule_per_environment(models, batch):
    """One compiled call, three arms: env 0 the threshold rule, env 1 the policy ensemble (the mean of
    the N = 4 policy chunks), env 2 the top-scored candidate; each equals `select` with that rule."""
    obs, instr, chunks = batch
    key = jax.random.key(13)
    cfg = dataclasses.replace(CFG, rule=("threshold", "mean", "greedy"), sign_gripper=False)
    kn = tapjax.default_knobs(cfg, 3, rule=np.array([0, 1, 2], np.int32), active=np.array([10, 4, 10], np.int32))
    out = tapjax.sample_and_select(models, obs, instr, key, cfg, policy_chunks=chunks, knobs=kn)
    np.testing.assert_allclose(out.action[1], np.mean(np.asarray(chunks[1]), axis=0), atol=1e-6)
    np.testing.assert_array_equal(out.kept[1], [True] * 4 + [False] * 6)
    for env, rule in ((0, "threshold"), (2, "greedy")):
        ref = tapjax.select(out.candidates[env], out.scores[env], 0.0, rule=rule)
        np.testing.assert_allclose(out.action[env], ref.action, atol=1e-6)
    assert tapjax.default_knobs(cfg, 2, rule="greedy").rule.tolist() == [2, 2]
    with pytest.raises(ValueError, match="not compiled in"):
        tapjax.default_knobs(CFG, 3, rule="mean")
    with pytest.raises(ValueError, match=r"knobs.rule: expected values in \[0, 2\]"):
        tapjax.sample_and_select(models, obs, instr, key, cfg, policy_chunks=chunks,
                                 knobs=tapjax.default_knobs(cfg, 3, rule=3))
    with pytest.raises(ValueError, match="SamplerConfig.rule"):
        tapjax.SamplerConfig(rule=("mean", "mean"))


def test_the_gaussian_baseline_votes_the_gripper():
    """RoboMonkey: the gripper of every Gaussian sample is the majority of the N chunks' (ties -> +1)."""
    chunks = jnp.zeros((3, 4, 2)).at[:, :, 1].set(jnp.array([[1.0, -1, -1, 1], [-1, -1, 1, 1], [1, 1, -1, -1]]))
    out = tapjax.gaussian_sample(jax.random.key(0), chunks, 50, gripper_dims=(-1,))
    np.testing.assert_array_equal(out[:, :, 1], np.broadcast_to([1.0, -1.0, -1.0, 1.0], (50, 4)))
    assert float(jnp.std(out[:, :, 0])) > 0  # the motion dims are still sampled (std floor)
