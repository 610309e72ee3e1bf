"""Losses and constants against hand-computed numpy values."""

import numpy as np
import jax.numpy as jnp
import pytest

from qgdp_jax import critic, diffusion, quantile


def test_expectile_loss_hand_values():
    u = np.array([-2.0, -0.5, 0.0, 0.5, 3.0])
    tau = 0.7
    # |tau - 1(u<0)| u^2: negatives weighted 0.3, non-negatives 0.7
    expected = np.array([0.3 * 4.0, 0.3 * 0.25, 0.0, 0.7 * 0.25, 0.7 * 9.0])
    np.testing.assert_allclose(critic.expectile_loss(jnp.asarray(u), tau), expected, rtol=1e-6)


def test_value_loss_is_mean_expectile_of_q_minus_v():
    q = np.array([1.0, 2.0, 3.0])
    v = np.array([1.5, 1.5, 1.5])
    # q - v = [-0.5, 0.5, 1.5]: the negative one weighted 1 - 0.9, the others 0.9
    expected = np.mean([0.1 * 0.25, 0.9 * 0.25, 0.9 * 2.25])
    got = critic.value_loss(jnp.asarray(v), jnp.asarray(q), 0.9)
    assert float(got) == pytest.approx(expected, rel=1e-6)


def test_pinball_loss_hand_values():
    taus = np.array([0.1, 0.5, 0.9])
    u = np.array([[-1.0, -1.0, -1.0], [2.0, 2.0, 2.0]])
    # u (tau - 1(u<0)): u=-1 -> 1 - tau; u=2 -> 2 tau
    expected = np.array([[0.9, 0.5, 0.1], [0.2, 1.0, 1.8]])
    np.testing.assert_allclose(quantile.pinball_loss(jnp.asarray(u), jnp.asarray(taus)), expected,
                               rtol=1e-6)


def test_quantile_regression_loss_sums_over_quantiles_and_averages_over_batch():
    taus = jnp.asarray([0.25, 0.75])
    v = jnp.asarray([[0.0, 1.0], [0.0, 1.0]])
    q = jnp.asarray([0.5, 2.0])
    # sample 0: u = [0.5, -0.5] -> [0.125, 0.125]; sample 1: u = [2, 1] -> [0.5, 0.75]
    expected = (0.25 + 1.25) / 2
    assert float(quantile.quantile_regression_loss(v, q, taus)) == pytest.approx(expected)


def test_q_loss_and_terminal_masking():
    r = jnp.asarray([1.0, 1.0])
    term = jnp.asarray([0.0, 1.0])
    v_next = jnp.asarray([10.0, 10.0])
    target = critic.td_target(r, term, v_next, 0.99)
    np.testing.assert_allclose(target, [1.0 + 9.9, 1.0], rtol=1e-6)
    q = jnp.asarray([[11.0, 0.0], [10.9, 2.0]])  # (E=2, B=2)
    expected = np.mean([(11.0 - 10.9) ** 2 + 0.0, 1.0 + 1.0])
    assert float(critic.q_loss(q, target)) == pytest.approx(expected, rel=1e-5)


def test_ema():
    out = critic.ema({"w": jnp.asarray(0.0)}, {"w": jnp.asarray(1.0)}, 0.005)
    assert float(out["w"]) == pytest.approx(0.005)


def test_vp_betas_match_reference_numbers():
    np.testing.assert_allclose(diffusion.vp_betas(5),
                               [0.19587, 0.45882, 0.63578, 0.75488, 0.83503], atol=1e-5)


def test_quantile_levels_follow_the_paper():
    taus = quantile.quantile_levels(11)
    np.testing.assert_allclose(taus, [1e-4, .1, .2, .3, .4, .5, .6, .7, .8, .9, .9999], rtol=1e-5)
    assert len(quantile.quantile_levels(101)) == 101
    with pytest.raises(ValueError):
        quantile.quantile_levels(1)


def test_schedule_posterior_variance_first_step_is_zero():
    s = diffusion.make_schedule(5)
    assert float(s.posterior_variance[0]) == 0.0
    np.testing.assert_allclose(s.alphas_cumprod, np.cumprod(1 - diffusion.vp_betas(5)), rtol=1e-6)
