import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tapjax


def _const(values, h=2, a=3):
    """K constant chunks: chunk i is filled with values[i]."""
    return jnp.asarray(values, jnp.float32)[:, None, None] * jnp.ones((len(values), h, a))


def test_threshold_keeps_and_weights_by_score():
    # kept: 0.1 and 0.3 (> 0.08); action = (0.1 * 1 + 0.3 * 2) / 0.4 = 1.75.
    sel = tapjax.select(_const([1.0, 2.0, 3.0]), jnp.array([0.1, 0.3, 0.05]), 0.08)
    np.testing.assert_array_equal(sel.kept, [True, True, False])
    np.testing.assert_allclose(sel.action, 1.75, rtol=1e-6)
    assert bool(sel.valid)


def test_none_kept_falls_back_to_the_best_valid():
    sel = tapjax.select(_const([1.0, 2.0, 3.0]), jnp.array([0.01, 0.05, -0.2]), 0.08)
    np.testing.assert_array_equal(sel.kept, [False, False, False])
    np.testing.assert_allclose(sel.action, 2.0)
    assert bool(sel.valid)


def test_nan_candidate_or_score_is_never_kept_nor_chosen():
    cands = _const([1.0, 2.0, 3.0, 4.0]).at[0, 1, 2].set(jnp.nan)
    scores = jnp.array([0.9, jnp.nan, 0.2, 0.1])
    sel = tapjax.select(cands, scores, 0.08)
    np.testing.assert_array_equal(sel.kept, [False, False, True, True])
    np.testing.assert_allclose(sel.action, (0.2 * 3 + 0.1 * 4) / 0.3, rtol=1e-6)
    best = tapjax.select(cands, scores.at[2:].set(-1.0), 0.08)  # none kept: best valid is index 2 or 3
    np.testing.assert_allclose(best.action, 3.0)
    inf_score = tapjax.select(_const([1.0, 2.0]), jnp.array([jnp.inf, 0.0]), 0.08, rule="greedy")
    np.testing.assert_allclose(inf_score.action, 2.0)


def test_all_invalid_returns_the_first_candidate_and_valid_false():
    cands = _const([1.0, 2.0]).at[1, 0, 0].set(jnp.inf)
    sel = tapjax.select(cands, jnp.array([jnp.nan, 0.5]), 0.08, gripper_dims=(-1,))
    assert not bool(sel.valid)
    np.testing.assert_array_equal(sel.kept, [False, False])
    np.testing.assert_array_equal(sel.action, cands[0])


def test_greedy_picks_the_argmax():
    sel = tapjax.select(_const([1.0, 2.0, 3.0]), jnp.array([0.1, 0.3, 0.2]), 0.0, rule="greedy")
    np.testing.assert_allclose(sel.action, 2.0)
    np.testing.assert_array_equal(sel.kept, [False, True, False])


def test_mean_is_the_uniform_mean_of_the_valid_candidates_whatever_the_scores():
    # Valid: 1, 2 and 4 (candidate 2 has a NaN score); mean (1 + 2 + 4) / 3 = 7/3; scores and the
    # threshold play no part, and the gripper is signed after the mean: (-1 - 1 + 1) / 3 < 0 -> -1.
    cands = _const([1.0, 2.0, 3.0, 4.0]).at[:, :, -1].set(jnp.array([-1.0, -1.0, 1.0, 1.0])[:, None])
    sel = tapjax.select(cands, jnp.array([-5.0, 0.01, jnp.nan, -0.2]), 1e9, rule="mean", gripper_dims=(-1,))
    np.testing.assert_array_equal(sel.kept, [True, True, False, True])
    np.testing.assert_allclose(sel.action[..., :-1], 7.0 / 3.0, rtol=1e-6)
    np.testing.assert_array_equal(sel.action[..., -1], -1.0)
    assert bool(sel.valid)
    none = tapjax.select(cands, jnp.full((4,), jnp.nan), 0.0, rule="mean")
    assert not bool(none.valid)
    np.testing.assert_array_equal(none.action, cands[0])


def test_softmax_draws_with_softmax_probabilities():
    # scores 0 and T ln 2: probabilities 1/3 and 2/3; 20k draws, binomial sd 0.0033, tolerance 0.015.
    t = 0.1
    n = 20_000
    cands = jnp.broadcast_to(_const([0.0, 1.0]), (n, 2, 2, 3))
    scores = jnp.broadcast_to(jnp.array([0.0, t * np.log(2.0)]), (n, 2))
    sel = tapjax.select(cands, scores, 0.0, rule="softmax", temperature=t, key=jax.random.key(0))
    frac = float(sel.action[:, 0, 0].mean())
    assert abs(frac - 2 / 3) < 0.015
    again = tapjax.select(cands, scores, 0.0, rule="softmax", temperature=t, key=jax.random.key(0))
    np.testing.assert_array_equal(sel.action, again.action)
    with pytest.raises(ValueError, match="key"):
        tapjax.select(cands, scores, 0.0, rule="softmax")


def test_gripper_dims_are_binarised_after_averaging_and_off_by_default():
    cands = jnp.stack([jnp.array([[0.5, 1.0], [0.5, -1.0]]), jnp.array([[0.3, -1.0], [0.3, -1.0]])])
    scores = jnp.array([0.3, 0.1])  # gripper averages: step 0: (0.3 - 0.1)/0.4 = 0.5, step 1: -1
    raw = tapjax.select(cands, scores, 0.0)
    np.testing.assert_allclose(raw.action[:, 1], [0.5, -1.0], rtol=1e-6)
    binar = tapjax.select(cands, scores, 0.0, gripper_dims=(-1,))
    np.testing.assert_array_equal(binar.action[:, 1], [1.0, -1.0])
    np.testing.assert_allclose(binar.action[:, 0], [0.45, 0.45], rtol=1e-6)


def test_leading_batch_axes_match_a_loop_and_jit():
    key = jax.random.key(1)
    cands = jax.random.normal(key, (2, 3, 5, 4, 2))
    scores = jax.random.uniform(jax.random.key(2), (2, 3, 5), minval=-0.2, maxval=0.3)
    sel = jax.jit(tapjax.select, static_argnames=("gripper_dims", "rule"))(cands, scores, 0.08)
    assert sel.action.shape == (2, 3, 4, 2) and sel.kept.shape == (2, 3, 5) and sel.valid.shape == (2, 3)
    for i in range(2):
        for j in range(3):
            one = tapjax.select(cands[i, j], scores[i, j], 0.08)
            np.testing.assert_allclose(sel.action[i, j], one.action, rtol=1e-5, atol=1e-6)
            np.testing.assert_array_equal(sel.kept[i, j], one.kept)
    vm = jax.vmap(lambda c, s: tapjax.select(c, s, 0.08))(cands[0], scores[0])
    np.testing.assert_allclose(vm.action, sel.action[0], rtol=1e-5, atol=1e-6)


def test_bad_selection_inputs_are_named():
    cands, scores = _const([1.0, 2.0]), jnp.array([0.1, 0.2])
    with pytest.raises(ValueError, match="threshold"):
        tapjax.select(cands, scores, -0.1)
    with pytest.raises(ValueError, match="threshold"):
        tapjax.select(cands, scores, float("nan"))
    with pytest.raises(ValueError, match=r"scores: expected shape \(2\)"):
        tapjax.select(cands, jnp.zeros(3), 0.1)
    with pytest.raises(ValueError, match="gripper_dims"):
        tapjax.select(cands, scores, 0.1, gripper_dims=(5,))
    with pytest.raises(ValueError, match="rule"):
        tapjax.select(cands, scores, 0.1, rule="best")
