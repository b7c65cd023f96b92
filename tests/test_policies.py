"""The two base policies: shapes, stochasticity, the token codes (bins, DCT), and use inside sample_and_select."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tapjax
from tapjax import policies
from tapjax.config import PolicyConfig, StateBackboneConfig

BB = StateBackboneConfig(width=32, mlp_dim=64, num_heads=2, num_layers=1)  # the suite's 63-D observation
OBS = BB.obs_dim


def _cfg(kind, **kw):
    kw = {"num_bins": 32, **kw}
    return PolicyConfig(kind=kind, horizon=10, action_dim=7, backbone=BB, width=32, mlp_dim=64, num_heads=2,
                        num_layers=2, flow_steps=4, **kw)


@pytest.fixture(scope="module")
def inputs():
    obs = jax.random.normal(jax.random.key(0), (3, OBS))
    instr = jnp.asarray(tapjax.language.embed(["lift the red block", "open the drawer", "turn off the light"]))
    return obs, instr


@pytest.mark.parametrize("kind", ["flow", "token"])
def test_samples_have_the_chunk_shape_stay_in_range_and_differ(kind, inputs):
    obs, instr = inputs
    m = policies.init_model(_cfg(kind), 1)
    x = np.asarray(policies.sample(m, obs, instr, jax.random.key(2), num_draws=5))
    assert x.shape == (3, 5, 10, 7) and np.all(np.isfinite(x))
    assert x.min() >= -1.0 and x.max() <= 1.0
    assert np.std(x, axis=1).mean() > 1e-3  # different keys, different chunks
    y = np.asarray(policies.sample(m, obs, instr, jax.random.key(2), num_draws=5))
    np.testing.assert_array_equal(x, y)  # same key, same chunks


def test_the_unrolled_flow_draws_what_the_loop_draws(inputs):
    """flow_unroll writes the same Euler steps as straight-line code: the same chunks, and the
    steps' while loop gone from the program."""
    obs, instr = inputs
    m = policies.init_model(_cfg("flow"), 1)
    u = policies.with_setup(m, flow_unroll=True)
    assert u.config.flow_unroll and not m.config.flow_unroll
    key = jax.random.key(3)
    np.testing.assert_array_equal(policies.sample(u, obs, instr, key, num_draws=2),
                                  policies.sample(m, obs, instr, key, num_draws=2))
    text = {k: jax.jit(lambda mm: mm.module().sample(obs, instr, key, 2)).lower(mm).as_text()
            for k, mm in (("loop", m), ("unrolled", u))}
    # one while loop fewer: the Euler steps' (the random draws may lower to loops of their own)
    assert text["loop"].count("stablehlo.while") == text["unrolled"].count("stablehlo.while") + 1
    with pytest.raises(ValueError, match="num_layers"):
        policies.with_setup(m, num_layers=3)
    with pytest.raises(ValueError, match="flow_unroll"):
        _cfg("token", flow_unroll=True)


def test_greedy_token_policy_is_deterministic_across_keys(inputs):
    obs, instr = inputs
    m = policies.init_model(_cfg("token", temperature=0.0), 1)
    a = policies.sample(m, obs, instr, jax.random.key(0), 3)
    b = policies.sample(m, obs, instr, jax.random.key(1), 3)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_bins_round_trip_within_half_a_bin():
    c = _cfg("token")
    a = jnp.linspace(-1.0, 1.0, 101)
    back = policies.from_bins(policies.to_bins(a, c), c)
    assert float(jnp.max(jnp.abs(back - a))) <= 1.0 / c.num_bins + 1e-6  # half of a bin of width 2 / 32
    assert int(policies.to_bins(jnp.float32(5.0), c)) == c.num_bins - 1
    assert int(policies.to_bins(jnp.float32(-5.0), c)) == 0


@pytest.mark.parametrize("kind", ["flow", "token"])
def test_policy_fn_drives_sample_and_select(kind, inputs, models):
    obs, instr = inputs
    m = policies.init_model(_cfg(kind), 3)
    sampler = tapjax.SamplerConfig(num_policy=3, num_samples=5, gripper_dims=(-1,))
    out = tapjax.sample_and_select(models, obs, instr, jax.random.key(4), sampler, policy=policies.policy_fn(m.config),
                                   policy_params=m)
    assert out.candidates.shape == (3, 8, 10, 7) and out.action.shape == (3, 10, 7)


def test_obs_normalisation_in_the_config_equals_normalised_input(inputs):
    obs, instr = inputs
    mean, std = tuple(float(x) for x in np.linspace(-1, 1, OBS)), tuple(float(x) for x in np.linspace(0.5, 2, OBS))
    plain = tapjax.VerifierConfig(backbone=BB, head_width=32, head_mlp_dim=64, head_heads=2, head_layers=1,
                                  num_queries=2)
    normed = dataclasses.replace(plain, backbone=dataclasses.replace(BB, obs_mean=mean, obs_std=std))
    a, b = tapjax.verifier.init_model(plain, 0), tapjax.verifier.init_model(normed, 0)
    cand = jnp.zeros((3, 2, 10, 7))
    x = tapjax.verifier.score(b, obs, instr, cand)
    y = tapjax.verifier.score(a, (obs - jnp.array(mean)) / jnp.array(std), instr, cand)
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="obs_std"):
        dataclasses.replace(BB, obs_mean=mean)
    with pytest.raises(ValueError, match="obs_mean"):
        dataclasses.replace(BB, obs_mean=(0.0,), obs_std=(1.0,))


def test_bad_policy_config_and_inputs_are_named(inputs):
    with pytest.raises(ValueError, match="PolicyConfig.kind"):
        _cfg("diffusion")
    with pytest.raises(ValueError, match="action_high"):
        _cfg("token", action_low=1.0, action_high=1.0)
    m = policies.init_model(_cfg("flow"), 0)
    obs, instr = inputs
    with pytest.raises(ValueError, match="obs"):
        policies.sample(m, obs[:, :9], instr, jax.random.key(0))
    with pytest.raises(ValueError, match="obs"):
        policies.sample(m, obs.at[0, 0].set(jnp.nan), instr, jax.random.key(0))


@pytest.mark.slow
def test_the_token_policy_kv_cache_draws_what_full_passes_draw(inputs):
    """Sampling with a key/value cache is the same computation as H * A full causal passes: the
    same tokens for the same key (greedy and sampled)."""
    obs, instr = inputs
    for temperature in (0.0, 1.0):
        m = policies.init_model(_cfg("token", temperature=temperature), 5)
        a = jax.jit(lambda mm, o, t, k: mm.module().sample(o, t, k, 3))(m, obs, instr, jax.random.key(3))
        b = jax.jit(lambda mm, o, t, k: mm.module().sample_full_passes(o, t, k, 3))(m, obs, instr, jax.random.key(3))
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def _dct(**kw):
    return _cfg("token", **{"tokenizer": "dct", "num_bins": 256, "dct_scale": 10.0, **kw})


def test_dct_tokens_of_a_constant_chunk_by_hand():
    c = _dct()
    a = jnp.zeros((10, 7)).at[:, 0].set(0.3)  # dim 0 held at 0.3: only its zero frequency is non-zero
    tok = np.asarray(policies.tokenize(a, c))
    # orthonormal DCT-II: coefficient 0 = 0.3 * sqrt(10) = 0.949 -> round(9.49) = 9, offset by 256 // 2
    assert tok.shape == (70,) and tok[0] == 128 + 9 and np.all(tok[1:] == 128)
    back = np.asarray(policies.detokenize(jnp.asarray(tok), c))
    np.testing.assert_allclose(back[:, 0], 0.9 / np.sqrt(10), atol=1e-6)  # 9 / 10 / sqrt(10)
    np.testing.assert_allclose(back[:, 1:], 0.0, atol=1e-6)


def test_dct_round_trip_error_is_the_rounding_and_low_frequencies_come_first():
    c = _dct()
    a = jax.random.uniform(jax.random.key(0), (64, 10, 7), minval=-1, maxval=1)
    back = policies.detokenize(policies.tokenize(a, c), c)
    err = np.asarray(back - a)
    # per coefficient at most 1 / (2 dct_scale); the orthonormal inverse keeps the L2 norm per dimension
    assert np.sqrt((err ** 2).sum(axis=1)).max() <= np.sqrt(10) * 0.5 / c.dct_scale + 1e-5
    assert np.sqrt((err ** 2).mean()) < 0.5 / c.dct_scale
    # a smooth chunk (a ramp) is kept by its first 3 frequencies; tokens are frequency-major
    k3 = _dct(dct_keep=3)
    ramp = jnp.broadcast_to(jnp.linspace(-0.5, 0.5, 10)[:, None], (10, 7))
    assert k3.num_tokens == 21 and policies.tokenize(ramp, k3).shape == (21,)
    assert float(jnp.max(jnp.abs(policies.detokenize(policies.tokenize(ramp, k3), k3) - ramp))) < 0.06
    full = np.asarray(policies.tokenize(ramp, c)).reshape(10, 7)  # row f: frequency f of the 7 dims
    assert np.all(full[0] == 128) and np.all(full[1] != 128) and np.all(np.abs(full[3:] - 128) <= 1)


@pytest.mark.slow
def test_a_dct_token_policy_samples_chunks_with_the_cache_and_without():
    obs = jax.random.normal(jax.random.key(0), (2, OBS))
    instr = jnp.asarray(tapjax.language.embed(["lift the red block", "open the drawer"]))
    m = policies.init_model(_dct(dct_keep=4), 1)
    x = policies.sample(m, obs, instr, jax.random.key(2), num_draws=3)
    assert x.shape == (2, 3, 10, 7) and float(jnp.abs(x).max()) <= 1.0
    ref = m.module().sample_full_passes(obs, instr, jax.random.key(2), 3)
    np.testing.assert_allclose(np.asarray(x), np.asarray(ref), atol=1e-5)
    assert np.isfinite(float(m.module().loss(obs, instr, x[:, 0], jax.random.key(3))))


@pytest.mark.parametrize("kw, field", [({"dct_scale": 40.0}, "num_bins"), ({"dct_keep": 11}, "dct_keep"),
                                       ({"dct_scale": 0.0}, "dct_scale"), ({"tokenizer": "fast"}, "tokenizer")])
def test_a_tokenizer_that_does_not_fit_the_action_space_is_refused(kw, field):
    with pytest.raises(ValueError, match=field):
        _dct(**kw)


def test_a_checkpoint_of_another_tokenizer_is_named(tmp_path):
    from tapjax import checkpoint, pretrained

    bins, dct = _cfg("token", num_bins=256), _dct()
    diff = checkpoint.config_diff({"model_config": dataclasses.asdict(bins)}, {"model_config": dataclasses.asdict(dct)})
    assert any(d.startswith("model_config.tokenizer") for d in diff)  # what `--resume` refuses with
    path = pretrained.export(tmp_path / "policy-token.npz", policies.init_model(dct, 0), {})
    back, _ = pretrained.load_file(path)
    assert back.config.tokenizer == "dct" and back.config.num_tokens == 70
