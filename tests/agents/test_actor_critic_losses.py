"""rbve.agents.actor_critic_losses: TD3+BC's and CRR's equations on a few numbers, checked against
numpy written out from the papers' formulas."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rbve.agents import actor_critic_losses as ac
from rbve.errors import ConfigError

LO = np.asarray([-1.0, 0.0], np.float32)  # asymmetric bounds: h = [1, 2], mid = [0, 2]
HI = np.asarray([1.0, 4.0], np.float32)


def test_scale_to_bounds_maps_minus_one_to_one_onto_the_bounds():
  x = np.asarray([[-1.0, -1.0], [0.0, 0.5], [1.0, 1.0]], np.float32)
  np.testing.assert_allclose(ac.scale_to_bounds(x, LO, HI), [[-1.0, 0.0], [0.0, 3.0], [1.0, 4.0]])


def test_target_policy_smoothing_clips_the_noise_then_the_action():
  mu = np.asarray([[0.0, 2.0], [0.9, 3.5], [-0.2, 0.1]], np.float32)
  n = np.asarray([[1.0, -1.0], [4.0, 0.5], [-0.5, -10.0]], np.float32)
  half = (HI - LO) / 2
  # sigma h n clipped to +-c h (sigma 0.2, c 0.5), then the sum clipped to the bounds.
  eps = np.clip(0.2 * half * n, -0.5 * half, 0.5 * half)
  expected = np.clip(mu + eps, LO, HI)
  # by hand for row 1: eps = [min(0.8, 0.5), 0.2 * 2 * 0.5] = [0.5, 0.2] -> [min(1.4, 1), 3.7]
  np.testing.assert_allclose(expected[1], [1.0, 3.7], rtol=1e-6)
  got = ac.smoothed_target_actions(jnp.asarray(mu), jnp.asarray(n), LO, HI, 0.2, 0.5)
  np.testing.assert_allclose(got, expected, rtol=1e-6)


def test_clipped_double_q_td_takes_the_smaller_target_critic():
  q_tm1 = np.asarray([[1.0, 2.0], [0.0, -1.0]], np.float32)
  q_t = np.asarray([[3.0, 5.0], [-2.0, 1.0]], np.float32)
  r = np.asarray([0.5, 1.0], np.float32)
  d = np.asarray([0.99, 0.0], np.float32)
  target = r + d * np.minimum(q_t[:, 0], q_t[:, 1])  # [0.5 + 0.99 * 3, 1 + 0]
  td = ac.clipped_double_q_td_error(*map(jnp.asarray, (q_tm1, r, d, q_t)))
  np.testing.assert_allclose(td, target[:, None] - q_tm1, rtol=1e-6)
  np.testing.assert_allclose(td[0], [3.47 - 1.0, 3.47 - 2.0], rtol=1e-6)
  # The target carries no gradient.
  grad = jax.grad(lambda qt: jnp.sum(ac.clipped_double_q_td_error(jnp.asarray(q_tm1), r, d, qt)))(jnp.asarray(q_t))
  np.testing.assert_array_equal(grad, 0.0)


def test_expected_td_averages_the_sampled_next_values():
  q_tm1 = np.asarray([1.0, 2.0], np.float32)
  q_t = np.asarray([[1.0, 2.0, 3.0, 6.0], [0.0, 0.0, 4.0, 4.0]], np.float32)
  r = np.asarray([0.0, 1.0], np.float32)
  d = np.asarray([0.5, 0.9], np.float32)
  td = ac.expected_td_error(*map(jnp.asarray, (q_tm1, r, d, q_t)))
  np.testing.assert_allclose(td, [0.5 * 3.0 - 1.0, 1.0 + 0.9 * 2.0 - 2.0], rtol=1e-6)


def test_td3_bc_actor_loss_and_its_lambda():
  q_pi = np.asarray([2.0, -4.0, 6.0], np.float32)
  pi = np.asarray([[0.5, 0.0], [0.0, 1.0], [-1.0, 1.0]], np.float32)
  a = np.asarray([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0]], np.float32)
  lmbda = 2.5 / np.mean(np.abs(q_pi))  # 2.5 / 4
  bc = np.mean((pi - a) ** 2)  # (0.25 + 1 + 4) / 6
  loss, got_lambda = ac.td3_bc_actor_loss(jnp.asarray(q_pi), jnp.asarray(pi), jnp.asarray(a), 2.5)
  np.testing.assert_allclose(got_lambda, 0.625, rtol=1e-6)
  np.testing.assert_allclose(loss, -lmbda * np.mean(q_pi) + bc, rtol=1e-6)
  np.testing.assert_allclose(loss, -0.625 * 4.0 / 3.0 + 5.25 / 6.0, rtol=1e-6)
  # lambda is a constant of the gradient: d loss / d q_pi = -lambda / B.
  grad = jax.grad(lambda q: ac.td3_bc_actor_loss(q, jnp.asarray(pi), jnp.asarray(a), 2.5)[0])(jnp.asarray(q_pi))
  np.testing.assert_allclose(grad, np.full(3, -0.625 / 3.0), rtol=1e-6)


def test_gaussian_log_prob_is_the_diagonal_normal_density():
  a = np.asarray([[0.5, 1.0], [-1.0, 3.0]], np.float32)
  mean = np.asarray([[0.0, 2.0], [0.0, 2.0]], np.float32)
  std = np.asarray([[0.5, 2.0], [1.0, 0.25]], np.float32)
  density = np.prod(np.exp(-0.5 * ((a - mean) / std) ** 2) / (std * math.sqrt(2 * math.pi)), axis=-1)
  got = ac.gaussian_log_prob(*map(jnp.asarray, (a, mean, std)))
  np.testing.assert_allclose(got, np.log(density), rtol=1e-5)


def test_crr_advantage_weights_and_policy_loss():
  q = np.asarray([3.0, 1.0, 30.0], np.float32)
  q_samples = np.asarray([[1.0, 2.0, 3.0, 2.0], [2.0, 2.0, 1.0, 3.0], [0.0, 0.0, 0.0, 0.0]], np.float32)
  adv = ac.crr_advantage(jnp.asarray(q), jnp.asarray(q_samples))
  np.testing.assert_allclose(adv, [1.0, -1.0, 30.0], rtol=1e-6)
  # exp: min(exp(A / beta), 20), beta = 1 and 2.
  np.testing.assert_allclose(ac.crr_weights(adv, "exp", 1.0, 20.0), [math.e, math.exp(-1.0), 20.0], rtol=1e-6)
  np.testing.assert_allclose(ac.crr_weights(adv, "exp", 2.0, 20.0), [math.exp(0.5), math.exp(-0.5), 20.0], rtol=1e-6)
  np.testing.assert_array_equal(ac.crr_weights(adv, "binary"), [1.0, 0.0, 1.0])
  with pytest.raises(ConfigError, match="exp"):
    ac.crr_weights(adv, "softmax")
  log_prob = jnp.asarray([-1.0, -2.0, -0.5])
  w = ac.crr_weights(adv, "binary")
  np.testing.assert_allclose(ac.crr_policy_loss(log_prob, w), [1.0, 0.0, 0.5])
  # The weights carry no gradient; the log-probabilities do.
  g = jax.grad(lambda lp, w: jnp.sum(ac.crr_policy_loss(lp, w)), argnums=(0, 1))(log_prob, w)
  np.testing.assert_array_equal(g[1], 0.0)
  np.testing.assert_allclose(g[0], -np.asarray(w))
