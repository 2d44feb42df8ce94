"""rbve.agents.losses against numbers worked out by hand on tiny inputs (B = 2, A = 3)."""

import math
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rbve.agents import losses
from rbve.errors import ConfigError

F = np.float32


def _close(actual, expected, rtol=1e-6, atol=1e-6):
  np.testing.assert_allclose(np.asarray(actual), np.asarray(expected, dtype=np.float64), rtol=rtol, atol=atol)


# A shared tiny batch: B = 2, A = 3.
Q_TM1 = jnp.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
A_TM1 = jnp.array([0, 2])
R_T = jnp.array([1.0, -1.0])
D_T = jnp.array([0.5, 0.9])
Q_T = jnp.array([[10.0, 20.0, 30.0], [7.0, 8.0, 9.0]])
A_T = jnp.array([1, 0])


# ------------------------------------------------------------------------------------------------
# TD backups.


def test_select():
  _close(losses.select(Q_TM1, A_TM1), [1.0, 6.0])  # q[0, 0] = 1, q[1, 2] = 6


def test_sarsa_td_error_by_hand():
  td = losses.sarsa_td_error(Q_TM1, A_TM1, R_T, D_T, Q_T, A_T)
  _close(
    td,
    [
      10.0,  # 1 + 0.5 * q_t[0, 1]=20 - q_tm1[0, 0]=1  = 1 + 10 - 1
      -0.7,
    ],
  )  # -1 + 0.9 * q_t[1, 0]=7 - q_tm1[1, 2]=6 = -1 + 6.3 - 6
  assert td.shape == (2,)
  _close(jax.jit(losses.sarsa_td_error)(Q_TM1, A_TM1, R_T, D_T, Q_T, A_T), td)


def test_q_learning_td_error_by_hand():
  td = losses.q_learning_td_error(Q_TM1, A_TM1, R_T, D_T, Q_T)
  _close(
    td,
    [
      15.0,  # 1 + 0.5 * max(10, 20, 30) - 1 = 1 + 15 - 1
      1.1,
    ],
  )  # -1 + 0.9 * max(7, 8, 9) - 6 = -1 + 8.1 - 6
  # Terminal transition (discount 0): the bootstrap vanishes.
  td0 = losses.q_learning_td_error(Q_TM1, A_TM1, R_T, jnp.zeros(2), Q_T)
  _close(td0, [0.0, -7.0])  # 1 - 1; -1 - 6


def test_double_q_learning_td_error_by_hand():
  q_t_online = jnp.array([[3.0, 2.0, 1.0], [0.0, 5.0, 0.0]])  # argmax: 0 and 1
  td = losses.double_q_learning_td_error(Q_TM1, A_TM1, R_T, D_T, Q_T, q_t_online)
  _close(
    td,
    [
      5.0,  # 1 + 0.5 * q_target[0, 0]=10 - 1
      0.2,
    ],
  )  # -1 + 0.9 * q_target[1, 1]=8 - 6 = -1 + 7.2 - 6


def test_monte_carlo_error_by_hand():
  g = jnp.array([2.5, 4.0])
  _close(losses.monte_carlo_error(Q_TM1, A_TM1, g), [1.5, -2.0])  # 2.5 - 1; 4 - 6
  # d/dq of sum 0.5 (G - Q)^2 is -(G - Q) at the dataset action; the return is a constant.
  mc = lambda q, g: jnp.sum(losses.td_loss(losses.monte_carlo_error(q, A_TM1, g)))
  gq, gg = jax.grad(mc, argnums=(0, 1))(Q_TM1, g)
  _close(gq, [[-1.5, 0.0, 0.0], [0.0, 0.0, 2.0]])
  _close(gg, [0.0, 0.0])


def test_td_targets_have_stopped_gradients():
  # d/dq_t of the mean squared SARSA loss is zero: the bootstrap is a constant (theta').
  g = jax.grad(lambda qt: jnp.mean(losses.td_loss(losses.sarsa_td_error(Q_TM1, A_TM1, R_T, D_T, qt, A_T))))(Q_T)
  _close(g, np.zeros((2, 3)))


def test_td_loss_by_hand():
  td = jnp.array([0.5, -3.0])
  _close(losses.td_loss(td), [0.125, 4.5])  # 0.5 * 0.25; 0.5 * 9
  _close(losses.td_loss(td, "huber"), [0.125, 2.5])  # 0.5 * 0.25; 1 * (3 - 0.5)
  _close(losses.td_loss(td, "huber", huber_delta=2.0), [0.125, 4.0])  # 2 * (3 - 1)
  with pytest.raises(ConfigError, match="squared"):
    losses.td_loss(td, "l1")
  with pytest.raises(ConfigError, match="huber_delta"):
    losses.td_loss(td, "huber", huber_delta=0.0)


# ------------------------------------------------------------------------------------------------
# Ranking regulariser and its weights (eqs. 4, 5).


def test_ranking_regularizer_by_hand():
  q = jnp.array([[1.0, 0.98, 0.5], [0.2, 0.3, 0.1]])
  a = jnp.array([0, 0])
  # Row 0: i=1: 0.98 - 1 + 0.05 = 0.03 -> 9e-4; i=2: 0.5 - 1 + 0.05 < 0 -> 0.   total 9e-4
  # Row 1: i=1: 0.3 - 0.2 + 0.05 = 0.15 -> 0.0225; i=2: 0.1 - 0.2 + 0.05 < 0.   total 0.0225
  _close(losses.ranking_regularizer(q, a), [9e-4, 0.0225], rtol=1e-4)
  # Eq. 5: times the weights [2, 0.5] -> [1.8e-3, 0.01125].
  _close(losses.ranking_regularizer(q, a, weights=jnp.array([2.0, 0.5])), [1.8e-3, 0.01125], rtol=1e-4)
  _close(jax.jit(losses.ranking_regularizer)(q, a, jnp.array([2.0, 0.5])), [1.8e-3, 0.01125], rtol=1e-4)


def test_ranking_regularizer_excludes_the_dataset_action():
  # All equal: each of the A - 1 = 2 other actions contributes 0.05^2; the dataset action's own
  # hinge (0.05) is not counted: 2 * 0.0025 = 0.005, not 3 * 0.0025.
  _close(losses.ranking_regularizer(jnp.zeros((1, 3)), jnp.array([1])), [0.005], rtol=1e-5)


def test_ranking_zero_once_dataset_action_leads_by_the_margin():
  a = jnp.array([0, 0])
  # Dyadic numbers: 0.75 - 1 + 0.25 = 0 exactly, so the hinge is exactly at its kink.
  at_margin = jnp.array([[1.0, 0.75, 0.5], [1.0, 0.25, -3.0]])
  assert np.all(np.asarray(losses.ranking_regularizer(at_margin, a, margin=0.25)) == 0.0)
  _close(losses.ranking_violations(at_margin, a, margin=0.25), [0.0, 0.0])  # a lead of nu is enough
  # Default margin 0.05: a lead of 0.06 gives exactly 0, a lead of 0.04 (just inside) gives 0.01^2.
  outside = jnp.array([[1.0, 0.94, 0.2], [0.0, -0.06, -1.0]])
  assert np.all(np.asarray(losses.ranking_regularizer(outside, a)) == 0.0)
  inside = jnp.array([[1.0, 0.96, 0.2], [0.0, -0.04, -1.0]])
  _close(losses.ranking_regularizer(inside, a), [1e-4, 1e-4], rtol=1e-3)  # (0.96 - 1 + 0.05)^2
  # Metrics agree: no violations where the loss is zero, one of two others violated just inside.
  _close(losses.ranking_violations(outside, a), [0.0, 0.0])
  _close(losses.ranking_violations(inside, a), [0.5, 0.5])


def test_ranking_gradient_by_hand():
  q = jnp.array([[1.0, 0.98, 0.5]])
  g = jax.grad(lambda x: jnp.sum(losses.ranking_regularizer(x, jnp.array([0]))))(q)
  # d/dq_1 h^2 = 2 h = 0.06; d/dq_0 = -2 h = -0.06 (h = 0.03); inactive q_2 gets 0.
  _close(g, [[-0.06, 0.06, 0.0]], rtol=1e-4, atol=1e-6)
  # Weights are constants: no gradient reaches them.
  gw = jax.grad(lambda w: jnp.sum(losses.ranking_regularizer(q, jnp.array([0]), w)))(jnp.array([3.0]))
  _close(gw, [0.0])


def test_return_weights_by_hand():
  w = losses.return_weights(jnp.array([1.0, 2.0, 3.0]))
  # Mean 2, beta 0.5: exp([-1, 0, 1] / 0.5) = [e^-2, 1, e^2].
  _close(w, [math.exp(-2), 1.0, math.exp(2)], rtol=1e-6)
  _close(jax.jit(losses.return_weights)(jnp.array([1.0, 2.0, 3.0])), w, rtol=1e-6)
  # beta = 2: exp([-0.5, 0, 0.5]).
  _close(losses.return_weights(jnp.array([1.0, 2.0, 3.0]), beta=2.0), [math.exp(-0.5), 1.0, math.exp(0.5)], rtol=1e-6)
  with pytest.raises(ConfigError, match="beta"):
    losses.return_weights(jnp.array([1.0, 2.0]), beta=0.0)


def test_return_weights_standardised_by_hand():
  g = jnp.array([1.0, 2.0, 3.0])
  # Mean 2, population std sqrt(2/3): exponents [-1, 0, 1] / (0.5 sqrt(2/3)).
  z = 1.0 / (0.5 * math.sqrt(2.0 / 3.0))
  _close(losses.return_weights(g, standardise=True), [math.exp(-z), 1.0, math.exp(z)], rtol=1e-5)
  # Scale-free: the same weights for returns 100 times larger, where eq. 5 as written hits the guard.
  _close(losses.return_weights(100.0 * g, standardise=True), [math.exp(-z), 1.0, math.exp(z)], rtol=1e-5)
  _close(losses.return_weights(100.0 * g), [0.0, 1.0, math.exp(20)], rtol=1e-5)
  # Equal returns: std floored, every exponent 0.
  _close(losses.return_weights(jnp.full(4, 7.0), standardise=True), np.ones(4))
  # A mask leaves padded rows out of mean and std: mean 2, std 1 over [1, 3].
  w = losses.return_weights(jnp.array([1.0, 3.0, 500.0]), mask=jnp.array([True, True, False]), standardise=True)
  _close(w, [math.exp(-2), math.exp(2), 0.0], rtol=1e-5)
  np.testing.assert_array_equal(
    np.asarray(losses.return_weight_exponents(g)), np.log(np.asarray(losses.return_weights(g))).round(5)
  )


def test_return_weights_mask():
  w = losses.return_weights(jnp.array([1.0, 3.0, 100.0]), mask=jnp.array([True, True, False]))
  # Mean over the two real examples is 2: [e^-2, e^2], padded example 0.
  _close(w, [math.exp(-2), math.exp(2), 0.0], rtol=1e-6)


@pytest.mark.parametrize("scale", [1e3, 1e5])
def test_return_weights_finite_for_huge_returns(scale):
  g = jnp.array([0.0, 0.5, 1.0, -1.0]) * scale
  # The unguarded eq. 5 overflows: exp((1e3 - 125) / 0.5) = exp(1750) = inf in float32.
  assert np.isinf(np.asarray(losses.return_weights(g, max_exponent=None))).any()
  w = np.asarray(losses.return_weights(g))
  assert np.all(np.isfinite(w))
  # Exponents (G - mean) / beta = [-250, 750, 1750, -2250] * scale / 1e3 -> e^20 (clip) or 0.
  _close(w, [0.0, math.exp(20), math.exp(20), 0.0], rtol=1e-6)
  # Returns of that size but close together: exact eq. 5 is finite, and the guard equals it.
  near = jnp.array([scale, scale + 1.0, scale - 1.5, scale + 0.5])
  exact = np.exp((np.asarray(near, np.float64) - np.asarray(near, np.float64).mean()) / 0.5)
  _close(losses.return_weights(near), exact, rtol=2e-2 if scale == 1e5 else 1e-3)


def test_return_weights_equal_exact_formula_where_exact_is_moderate():
  g = np.random.default_rng(0).normal(0.0, 2.0, size=64).astype(F)
  x = (g.astype(np.float64) - g.astype(np.float64).mean()) / 0.5
  assert x.max() <= 20.0  # inside the guard's exact region
  _close(losses.return_weights(jnp.asarray(g)), np.exp(x), rtol=1e-5)
  # And where some exponents exceed 20, only those are changed (to e^20).
  g2 = np.array([0.0, 0.0, 0.0, 40.0], F)  # mean 10: exponents [-20, -20, -20, 60]
  _close(losses.return_weights(jnp.asarray(g2)), [math.exp(-20)] * 3 + [math.exp(20)], rtol=1e-5)


def test_return_weights_stop_gradient():
  # Moderate returns (unclipped, not underflowing: the exact weights have non-zero derivatives) and
  # huge ones (clipped).
  for g in (jnp.array([1.0, 2.0, 3.5, 0.0]), jnp.array([1.0, 2.0, 30.0, 1e4])):
    grad = jax.grad(lambda x: jnp.sum(losses.return_weights(x)))(g)
    _close(grad, np.zeros(4))
  # Through the full eq. 5 term too: only Q gets a gradient, G none.
  q = jnp.array([[1.0, 1.02, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
  a = jnp.zeros(4, jnp.int32)
  eq5 = lambda x: jnp.sum(losses.ranking_regularizer(q, a, losses.return_weights(x)))
  grad_g = jax.grad(eq5)(jnp.array([1.0, 2.0, 3.5, 0.0]))
  _close(grad_g, np.zeros(4))


# ------------------------------------------------------------------------------------------------
# Reparametrisation (eqs. 6, 7).

QHAT_TM1 = jnp.array([[0.5, -0.5], [0.1, 0.2]])  # B = 2, A = 2
QHAT_T = jnp.array([[0.2, 0.8], [-0.4, 0.6]])
RA_TM1 = jnp.array([1, 0])
RR_T = jnp.array([1.0, 0.0])
RD_T = jnp.array([0.5, 1.0])


def test_reparametrized_td_error_max_backup_by_hand():
  td = losses.reparametrized_td_error(QHAT_TM1, RA_TM1, RR_T, RD_T, QHAT_T, 2.0, 4.0)
  _close(
    td,
    [
      3.6,  # 1 + 0.5 * 4 * max(0.2, 0.8) - 2 * (-0.5) = 1 + 1.6 + 1
      2.2,
    ],
  )  # 0 + 1 * 4 * max(-0.4, 0.6) - 2 * 0.1 = 2.4 - 0.2
  jitted = jax.jit(losses.reparametrized_td_error)
  _close(jitted(QHAT_TM1, RA_TM1, RR_T, RD_T, QHAT_T, 2.0, 4.0), td, rtol=1e-6)
  # Same as Q-learning on Q = alpha * Qhat (alpha > 0 commutes with max).
  _close(td, losses.q_learning_td_error(2.0 * QHAT_TM1, RA_TM1, RR_T, RD_T, 4.0 * QHAT_T), rtol=1e-6)


def test_reparametrized_td_error_sarsa_backup_by_hand():
  a_t = jnp.array([0, 0])
  td = losses.reparametrized_td_error(QHAT_TM1, RA_TM1, RR_T, RD_T, QHAT_T, 2.0, 4.0, a_t=a_t)
  _close(
    td,
    [
      2.4,  # 1 + 0.5 * 4 * 0.2 + 2 * 0.5 = 1 + 0.4 + 1
      -1.8,
    ],
  )  # 0 + 4 * (-0.4) - 0.2
  _close(td, losses.sarsa_td_error(2.0 * QHAT_TM1, RA_TM1, RR_T, RD_T, 4.0 * QHAT_T, a_t), rtol=1e-6)


def test_reparametrized_gradients_reach_alpha_not_alpha_target():
  def loss(alpha, alpha_target):
    return jnp.sum(
      losses.td_loss(losses.reparametrized_td_error(QHAT_TM1, RA_TM1, RR_T, RD_T, QHAT_T, alpha, alpha_target))
    )

  g_alpha, g_target = jax.grad(loss, argnums=(0, 1))(2.0, 4.0)
  # d/dalpha 0.5 td^2 = -td * Qhat(s, a): -(3.6 * -0.5) - (2.2 * 0.1) = 1.8 - 0.22 = 1.58
  _close(g_alpha, 1.58, rtol=1e-5)
  _close(g_target, 0.0)


def test_alpha_regularizer_zero_below_and_positive_above():
  q = jnp.array([1.0, 3.0, 2.0, -5.0])
  g = jnp.array([2.0, 1.0, 2.0, -6.0])
  # relu(q - G)^2: relu(-1)^2 = 0; relu(2)^2 = 4; relu(0)^2 = 0; relu(1)^2 = 1.
  _close(losses.alpha_regularizer(q, g), [0.0, 4.0, 0.0, 1.0])
  grad = jax.grad(lambda x: jnp.sum(losses.alpha_regularizer(x, g)))(q)
  _close(grad, [0.0, 4.0, 0.0, 2.0])  # 2 * relu(q - G)
  # With q = alpha * Qhat: zero while alpha * 0.5 <= G = 1 (alpha <= 2), positive above.
  qhat = jnp.array([0.5])
  c = lambda alpha: float(losses.alpha_regularizer(alpha * qhat, jnp.array([1.0]))[0])
  assert c(1.0) == 0.0 and c(2.0) == 0.0
  _close(c(3.0), 0.25)  # (1.5 - 1)^2


# ------------------------------------------------------------------------------------------------
# Baselines.


def test_cql_regularizer_by_hand():
  _close(losses.cql_regularizer(jnp.zeros((1, 4)), jnp.array([0])), [math.log(4.0)], rtol=1e-6)
  # log(e^1 + e^2) - 2 = log(1 + e) - 1 = 0.31326...
  _close(losses.cql_regularizer(jnp.array([[1.0, 2.0]]), jnp.array([1])), [math.log(1 + math.e) - 1], rtol=1e-5)
  # Stable for large values: log(2 e^1000) - 1000 = log 2.
  _close(losses.cql_regularizer(jnp.array([[1000.0, 1000.0]]), jnp.array([0])), [math.log(2.0)], rtol=1e-5)


def test_rem_weights_and_mixture():
  w = losses.random_convex_weights(jax.random.PRNGKey(0), 4)
  assert w.shape == (4,)
  assert np.all(np.asarray(w) > 0.0)
  _close(jnp.sum(w), 1.0, rtol=1e-6)
  w_other = losses.random_convex_weights(jax.random.PRNGKey(1), 4)
  assert not np.allclose(w, w_other)
  _close(losses.random_convex_weights(jax.random.PRNGKey(0), 4), w)  # deterministic in the key
  q_heads = jnp.array([[[1.0, 2.0, 3.0], [3.0, 2.0, 1.0]]])  # B = 1, H = 2, A = 3
  # 0.25 * [1, 2, 3] + 0.75 * [3, 2, 1] = [0.25 + 2.25, 0.5 + 1.5, 0.75 + 0.75]
  _close(losses.rem_mixture(q_heads, jnp.array([0.25, 0.75])), [[2.5, 2.0, 1.5]])
  with pytest.raises(ConfigError, match="num_heads"):
    losses.random_convex_weights(jax.random.PRNGKey(0), 0)


def test_bcq_filter_and_greedy_actions_by_hand():
  logits = jnp.log(jnp.array([[0.5, 0.2, 0.3]]))  # ratios to the max: [1, 0.4, 0.6]
  np.testing.assert_array_equal(losses.bcq_filter_mask(logits, 0.5), [[True, False, True]])
  np.testing.assert_array_equal(losses.bcq_filter_mask(logits, 0.3), [[True, True, True]])
  # Logits shifted by a constant (unnormalised) give the same mask.
  np.testing.assert_array_equal(losses.bcq_filter_mask(logits + 7.0, 0.5), [[True, False, True]])
  q = jnp.array([[1.0, 10.0, 5.0]])
  np.testing.assert_array_equal(losses.bcq_greedy_actions(q, logits, 0.5), [2])  # 1 excluded
  np.testing.assert_array_equal(losses.bcq_greedy_actions(q, logits, 0.3), [1])
  # A ratio exactly at the threshold passes (>=): 0.25 / 0.5 = 0.5.
  np.testing.assert_array_equal(losses.bcq_filter_mask(jnp.log(jnp.array([[0.5, 0.25]])), 0.5), [[True, True]])
  with pytest.raises(ConfigError, match="threshold"):
    losses.bcq_filter_mask(logits, 1.5)


def test_bc_cross_entropy_by_hand():
  _close(losses.bc_cross_entropy(jnp.zeros((1, 3)), jnp.array([2])), [math.log(3.0)], rtol=1e-6)
  # probs [0.25, 0.75]: -log 0.75 = 0.28768...
  _close(losses.bc_cross_entropy(jnp.log(jnp.array([[1.0, 3.0]])), jnp.array([1])), [-math.log(0.75)], rtol=1e-5)


def test_quantile_huber_loss_by_hand():
  # N = N' = 2: theta = [0, 1], tau = [0.25, 0.75], targets [0.5, 3].
  # delta_ij = target_j - theta_i: row 0 [0.5, 3]; row 1 [-0.5, 2].
  # |tau - 1{delta<0}|: row 0 [0.25, 0.25]; row 1 [0.25, 0.75].
  dist, tau, target = jnp.array([[0.0, 1.0]]), jnp.array([[0.25, 0.75]]), jnp.array([[0.5, 3.0]])
  # kappa = 1: L = [0.125, 2.5; 0.125, 1.5].
  # row 0: (0.25*0.125 + 0.25*2.5)/2 = 0.328125; row 1: (0.25*0.125 + 0.75*1.5)/2 = 0.578125.
  _close(losses.quantile_huber_loss(dist, tau, target), [0.90625])
  # kappa = 2: L = [0.125, 4; 0.125, 2]; rows (0.03125 + 1)/2 + (0.03125 + 1.5)/2 = 1.28125; / 2.
  _close(losses.quantile_huber_loss(dist, tau, target, kappa=2.0), [0.640625])
  # kappa = 0: |delta|; rows (0.125 + 0.75)/2 + (0.125 + 1.5)/2 = 0.4375 + 0.8125.
  _close(losses.quantile_huber_loss(dist, tau, target, kappa=0.0), [1.25])
  # Target gradients are stopped.
  g = jax.grad(lambda t: jnp.sum(losses.quantile_huber_loss(dist, tau, t)))(target)
  _close(g, [[0.0, 0.0]])


def test_quantile_double_q_target_by_hand():
  dist_t = jnp.array([[[1.0, 10.0], [3.0, 20.0]]])  # B = 1, N' = 2, A = 2
  selector = jnp.array([[5.0, 0.0]])  # online mean picks action 0 although the target prefers 1
  # 1 + 0.5 * [1, 3] = [1.5, 2.5]
  _close(losses.quantile_double_q_target(jnp.array([1.0]), jnp.array([0.5]), dist_t, selector), [[1.5, 2.5]])


def test_action_gap_and_violations_by_hand():
  q = jnp.array([[1.0, 3.0, 2.0], [0.0, 0.0, -1.0]])
  _close(losses.action_gap(q), [1.0, 0.0])  # 3 - 2; 0 - 0
  # margin 0.5, a = 0: row 0: 3 - 1 + .5 > 0 and 2 - 1 + .5 > 0 -> 2/2;
  #                    row 1: 0 - 0 + .5 > 0, -1 - 0 + .5 < 0 -> 1/2.
  _close(losses.ranking_violations(q, jnp.array([0, 0]), 0.5), [1.0, 0.5])
  _close(losses.action_gap(jnp.ones((2, 1))), [0.0, 0.0])


def test_action_gap_equals_the_sorted_difference_exactly():
  """The two-reduction form gives the top-two difference of a sort, bit for bit, ties included."""
  rng = np.random.default_rng(0)
  q = rng.normal(size=(64, 5)).astype(np.float32)
  q[:8, 1] = q[:8, 3] = q[:8].max(axis=1) + 1.0  # tied best actions: gap 0
  q[8:12, 2] = -np.inf
  top = np.sort(q, axis=1)[:, ::-1]
  np.testing.assert_array_equal(np.asarray(jax.jit(losses.action_gap)(jnp.asarray(q))), top[:, 0] - top[:, 1])


# ------------------------------------------------------------------------------------------------
# Gradients, jit, vmap, shape checks.


def _total_loss(q_tm1, q_t, g):
  td = losses.sarsa_td_error(q_tm1, A_TM1, R_T, D_T, q_t, A_T)
  rank = losses.ranking_regularizer(q_tm1, A_TM1, losses.return_weights(g))
  cql = losses.cql_regularizer(q_tm1, A_TM1)
  return jnp.mean(losses.td_loss(td, "huber") + 0.5 * rank + 0.1 * cql)


def test_gradient_is_finite_and_matches_finite_differences():
  q_tm1 = jnp.array([[1.0, 1.02, 0.3], [0.2, -0.1, 0.21]])
  g = jnp.array([1.0, 5.0])
  grad = jax.jit(jax.grad(_total_loss))(q_tm1, Q_T, g)
  loss = jax.jit(_total_loss)
  assert np.all(np.isfinite(np.asarray(grad)))
  eps = 1e-3
  # Central difference on entry (0, 1) (no hinge or Huber kink within eps of it).
  e = jnp.zeros_like(q_tm1).at[0, 1].set(eps)
  fd = (loss(q_tm1 + e, Q_T, g) - loss(q_tm1 - e, Q_T, g)) / (2 * eps)
  _close(grad[0, 1], fd, rtol=2e-2)
  # And on the dataset action of row 1 (gets TD, ranking and CQL gradients).
  e = jnp.zeros_like(q_tm1).at[1, 2].set(eps)
  fd = (loss(q_tm1 + e, Q_T, g) - loss(q_tm1 - e, Q_T, g)) / (2 * eps)
  _close(grad[1, 2], fd, rtol=2e-2)


def test_vmap_over_seeds_matches_per_seed_runs():
  key = jax.random.PRNGKey(3)
  k1, k2, k3 = jax.random.split(key, 3)
  seeds, b, a = 3, 5, 4
  q_tm1 = jax.random.normal(k1, (seeds, b, a))
  q_t = jax.random.normal(k2, (seeds, b, a))
  acts = jax.random.randint(k3, (seeds, b), 0, a)
  r = jnp.arange(seeds * b, dtype=jnp.float32).reshape(seeds, b) * 7.0  # large returns too
  d = jnp.full((seeds, b), 0.99)

  def per_seed(q_tm1, q_t, acts, r, d):
    return jnp.stack(
      [
        losses.sarsa_td_error(q_tm1, acts, r, d, q_t, acts),
        losses.q_learning_td_error(q_tm1, acts, r, d, q_t),
        losses.double_q_learning_td_error(q_tm1, acts, r, d, q_t, q_tm1),
        losses.ranking_regularizer(q_tm1, acts, losses.return_weights(r)),
        losses.reparametrized_td_error(jnp.tanh(q_tm1), acts, r, d, jnp.tanh(q_t), 1.5, 2.0),
        losses.alpha_regularizer(losses.select(q_tm1, acts), r),
        losses.cql_regularizer(q_tm1, acts),
        losses.bc_cross_entropy(q_tm1, acts),
        losses.action_gap(q_tm1),
        losses.bcq_greedy_actions(q_tm1, q_t, 0.3).astype(jnp.float32),
      ]
    )

  # Reference: each seed on its own (jit vs eager is checked on the hand-worked cases above, where
  # eager op-by-op runs are cheap).
  single = jax.jit(per_seed)
  reference = np.stack([np.asarray(single(q_tm1[i], q_t[i], acts[i], r[i], d[i])) for i in range(seeds)])
  vmapped = jax.jit(jax.vmap(per_seed))(q_tm1, q_t, acts, r, d)
  # Equal up to float32 rounding (XLA may fuse and reorder the batch mean and exp differently).
  _close(vmapped, reference, rtol=5e-5, atol=1e-5)
  # REM weights vmapped over seed keys equal per-key draws.
  keys = jax.random.split(key, seeds)
  w = jax.jit(jax.vmap(lambda k: losses.random_convex_weights(k, 4)))(keys)
  _close(w, np.stack([losses.random_convex_weights(k, 4) for k in keys]), rtol=1e-6)


def test_shape_assertions_fire():
  with pytest.raises(AssertionError):  # q_tm1 rank 1
    losses.sarsa_td_error(Q_TM1[0], A_TM1, R_T, D_T, Q_T, A_T)
  with pytest.raises(AssertionError):  # batch sizes differ
    losses.q_learning_td_error(Q_TM1, A_TM1, R_T[:1], D_T, Q_T)
  with pytest.raises(AssertionError):  # actions [B, 1]
    losses.ranking_regularizer(Q_TM1, A_TM1[:, None])
  with pytest.raises(AssertionError):  # float actions
    losses.select(Q_TM1, jnp.array([0.0, 1.0]))
  with pytest.raises(AssertionError):  # alpha must be a scalar
    losses.reparametrized_td_error(QHAT_TM1, RA_TM1, RR_T, RD_T, QHAT_T, jnp.ones(2), 1.0)
  with pytest.raises(AssertionError):  # returns [B, 1]
    losses.return_weights(jnp.ones((3, 1)))
  with pytest.raises(AssertionError):  # weights of the wrong batch size
    losses.ranking_regularizer(Q_TM1, A_TM1, weights=jnp.ones(3))
  with pytest.raises(AssertionError):  # heads do not match the weights
    losses.rem_mixture(jnp.ones((2, 3, 4)), jnp.ones(2))
  with pytest.raises(AssertionError):  # tau shape differs from the online quantiles
    losses.quantile_huber_loss(jnp.ones((2, 3)), jnp.ones((2, 4)), jnp.ones((2, 5)))
  with pytest.raises(AssertionError):  # td_loss takes [B]
    losses.td_loss(jnp.ones((2, 2)))
  # Under jit the checks fire at trace time too.
  with pytest.raises(AssertionError):
    jax.jit(losses.cql_regularizer)(Q_TM1, A_TM1[:1])


# ------------------------------------------------------------------------------------------------
# Appendix A, eq. 8, with the losses above (one-hot a_i = e_i, so that eq. 9 holds).


def _eq8_q(params, s):
  """Q(s, a_i) for i = 0, 1, 2 by eq. 8; s [B] -> [B, 3]."""
  w, u1, u2, u3 = params
  eye = jnp.eye(3)

  def q_one(a):
    return (
      w * jax.nn.relu(s)
      + u1 * jax.nn.relu(a[0] - 2 * s)
      + u2 * jax.nn.relu(a[1] - 2 * s)
      + u3 * jax.nn.relu(-2 * s - a[2])
    )

  return jnp.stack([q_one(eye[i]) for i in range(3)], axis=-1)


def _eq8_run(backup, extra_s3_transition, steps=50, gamma=0.9, beta=2.0, lr=0.1):
  # D = {(s1, a0, 1, s4), (s1, a1, 0, s2), (s2, a2, 0, s3)}; s1 = 0, s2 = 1, s3 = beta; s4 terminal.
  s = [0.0, 0.0, 1.0]
  a, r, s_next, d, a_next = [0, 1, 2], [1.0, 0.0, 0.0], [0.0, 1.0, beta], [0.0, gamma, gamma], [0, 2, 0]
  if extra_s3_transition:  # (s3, a0, 0, s4): the behaviour episode continues to the terminal state
    s, a, r, s_next = s + [beta], a + [0], r + [0.0], s_next + [0.0]
    d, a_next = d + [0.0], a_next + [0]
  s, s_next, r, d = (jnp.array(x) for x in (s, s_next, r, d))
  a, a_next = jnp.array(a), jnp.array(a_next)

  def loss(params, target_params):  # theta' = theta numerically, not differentiated
    q_tm1, q_t = _eq8_q(params, s), _eq8_q(target_params, s_next)
    if backup == "max":
      td = losses.q_learning_td_error(q_tm1, a, r, d, q_t)
    else:
      td = losses.sarsa_td_error(q_tm1, a, r, d, q_t, a_next)
    return jnp.sum(losses.td_loss(td))

  @jax.jit
  def step(params, _):
    return params - lr * jax.grad(loss)(params, params), params[0]

  _, ws = jax.lax.scan(step, jnp.array([1.0, 0.0, 0.0, 0.0]), None, length=steps)
  return np.asarray(ws)


def test_appendix_a_q_learning_diverges_and_sarsa_backup_is_identical_there():
  w_q = _eq8_run("max", extra_s3_transition=False)
  # dL/dw = -(gamma beta - 1) w = -0.8 w, so w grows by 1 + 0.1 * 0.8 = 1.08 per step.
  _close(w_q[1:] / w_q[:-1], np.full(49, 1.08), rtol=1e-5)
  assert w_q[-1] > 40.0  # 1.08^49 = 43.4
  # Q(s2, .) = w and Q(s3, .) = beta w for every action, so the SARSA backup gives the same
  # updates: eq. 8's network cannot separate B from Q on this dataset.
  _close(_eq8_run("sarsa", extra_s3_transition=False), w_q, rtol=1e-6)
  # With the transition out of s3 that a behaviour episode through s3 would log, both stay bounded:
  # dL/dw = -0.8 w + beta^2 w = 3.2 w, so w shrinks by 1 - 0.32 = 0.68 per step.
  for backup in ("max", "sarsa"):
    w = _eq8_run(backup, extra_s3_transition=True)
    _close(w[1:] / w[:-1], np.full(49, 0.68), rtol=1e-4)


# ------------------------------------------------------------------------------------------------
# The TD primitives against rlax, bit for bit (values and gradients; rlax is a test dependency only).


@pytest.fixture(scope="module")
def rlax():
  return pytest.importorskip("rlax")


def _random_batch(seed=0, b=64, a=5):
  rng = np.random.default_rng(seed)
  f = lambda *shape: jnp.asarray(rng.normal(size=shape).astype(F))
  acts = lambda: jnp.asarray(rng.integers(0, a, b).astype(np.int32))
  discount = jnp.asarray(np.where(rng.random(b) < 0.2, 0.0, 0.99).astype(F))
  return dict(q_tm1=f(b, a), a_tm1=acts(), r_t=f(b), discount_t=discount, q_t=f(b, a), a_t=acts(), q_sel=f(b, a))


def _assert_bitwise(ours, theirs):
  for x, y in zip(jax.tree.leaves(ours), jax.tree.leaves(theirs)):
    x, y = np.asarray(x), np.asarray(y)
    assert x.dtype == y.dtype and x.shape == y.shape
    np.testing.assert_array_equal(x.view(np.uint32), y.view(np.uint32))  # -0.0 != 0.0 here


@pytest.mark.parametrize("stop", [True, False])
@pytest.mark.parametrize("backup", ["sarsa", "q_learning", "double_q_learning"])
def test_td_backups_equal_rlax_bitwise(rlax, backup, stop):
  d = _random_batch(seed=1)
  ours = {
    "sarsa": lambda q, r, g, qt: losses.sarsa_td_error(q, d["a_tm1"], r, g, qt, d["a_t"], stop),
    "q_learning": lambda q, r, g, qt: losses.q_learning_td_error(q, d["a_tm1"], r, g, qt, stop),
    "double_q_learning": lambda q, r, g, qt: losses.double_q_learning_td_error(
      q, d["a_tm1"], r, g, qt, d["q_sel"], stop
    ),
  }[backup]
  fn = getattr(rlax, backup)
  theirs = {
    "sarsa": lambda q, r, g, qt: jax.vmap(fn, (0, 0, 0, 0, 0, 0, None))(q, d["a_tm1"], r, g, qt, d["a_t"], stop),
    "q_learning": lambda q, r, g, qt: jax.vmap(fn, (0, 0, 0, 0, 0, None))(q, d["a_tm1"], r, g, qt, stop),
    "double_q_learning": lambda q, r, g, qt: jax.vmap(fn, (0, 0, 0, 0, 0, 0, None))(
      q, d["a_tm1"], r, g, qt, d["q_sel"], stop
    ),
  }[backup]
  args = (d["q_tm1"], d["r_t"], d["discount_t"], d["q_t"])
  _assert_bitwise(ours(*args), theirs(*args))
  _assert_bitwise(jax.jit(ours)(*args), jax.jit(theirs)(*args))
  # Gradients of a loss that also reads q_tm1 elsewhere (as CQL does), so that the order in which the
  # indexing's cotangents sum shows.
  for loss_of in (
    lambda td, q: jnp.mean(losses.td_loss(td)),
    lambda td, q: jnp.mean(losses.td_loss(td, "huber")) + jnp.mean(losses.cql_regularizer(q, d["a_tm1"])),
  ):
    grad = lambda f: jax.jit(jax.grad(lambda *xs: loss_of(f(*xs), xs[0]), argnums=(0, 1, 2, 3)))
    g_ours, g_theirs = grad(ours)(*args), grad(theirs)(*args)
    if stop:  # stopped targets: rlax's select leaves signed zeros there, these are +0; both are 0
      _assert_bitwise(g_ours[0], g_theirs[0])
      for g in g_ours[1:] + g_theirs[1:]:
        np.testing.assert_array_equal(g, 0.0)
    else:
      _assert_bitwise(g_ours, g_theirs)


def test_select_equals_rlax_batched_index(rlax):
  d = _random_batch(seed=2)
  _assert_bitwise(losses.select(d["q_tm1"], d["a_tm1"]), rlax.batched_index(d["q_tm1"], d["a_tm1"]))
  x = jnp.arange(24.0).reshape(2, 3, 4)
  _assert_bitwise(
    losses.batched_index(x, jnp.array([[0, 3, 1], [2, 2, 0]])), rlax.batched_index(x, jnp.array([[0, 3, 1], [2, 2, 0]]))
  )


def test_l2_and_huber_equal_rlax_bitwise(rlax):
  x = jnp.concatenate([_random_batch(seed=3)["r_t"] * 3, jnp.array([0.0, -0.0, 1.0, -1.0, 2.0, -2.0, 1e30])])
  _assert_bitwise(losses.l2_loss(x), rlax.l2_loss(x))
  _assert_bitwise(jax.grad(lambda v: jnp.sum(losses.l2_loss(v)))(x), jax.grad(lambda v: jnp.sum(rlax.l2_loss(v)))(x))
  for delta in (1.0, 0.5, 2.0):
    _assert_bitwise(losses.huber_loss(x, delta), rlax.huber_loss(x, delta))
    _assert_bitwise(
      jax.grad(lambda v: jnp.sum(losses.huber_loss(v, delta)))(x),
      jax.grad(lambda v: jnp.sum(rlax.huber_loss(v, delta)))(x),
    )


@pytest.mark.parametrize("kappa", [0.0, 1.0, 2.0])
def test_quantile_regression_loss_equals_rlax_bitwise(rlax, kappa):
  rng = np.random.default_rng(4)
  dist, target = (jnp.asarray(rng.normal(size=(16, n)).astype(F)) for n in (8, 6))
  tau = jnp.asarray(rng.random((16, 8)).astype(F))
  ours = lambda d_, t_: losses.quantile_regression_loss(d_, tau, t_, kappa)
  theirs = lambda d_, t_: jax.vmap(rlax.quantile_regression_loss, (0, 0, 0, None, None))(d_, tau, t_, kappa, True)
  _assert_bitwise(ours(dist, target), theirs(dist, target))
  grad = lambda f: jax.jit(jax.grad(lambda d_, t_: jnp.mean(f(d_, t_)), argnums=(0, 1)))
  _assert_bitwise(grad(ours)(dist, target), grad(theirs)(dist, target))


def test_signed_hyperbolic_and_parabolic_equal_rlax_bitwise(rlax):
  x = jnp.concatenate([_random_batch(seed=5)["r_t"] * 50, jnp.array([0.0, -0.0, 1e6, -1e6])])
  for eps in (1e-3, 1e-2):
    for ours, theirs in (
      (losses.signed_hyperbolic, rlax.signed_hyperbolic),
      (losses.signed_parabolic, rlax.signed_parabolic),
    ):
      _assert_bitwise(ours(x, eps), theirs(x, eps))
      _assert_bitwise(jax.grad(lambda v: jnp.sum(ours(v, eps)))(x), jax.grad(lambda v: jnp.sum(theirs(v, eps)))(x))


def test_signed_transforms_by_hand():
  # h(3) = sqrt(4) - 1 + 3 eps = 1.003; h(-8) = -(3 - 1) - 8 eps = -2.008; h^{-1}(h(x)) = x.
  _close(losses.signed_hyperbolic(jnp.array([3.0, -8.0, 0.0])), [1.003, -2.008, 0.0], rtol=1e-6)
  x = jnp.array([-100.0, -1.0, 0.0, 0.5, 40.0])
  _close(losses.signed_parabolic(losses.signed_hyperbolic(x)), x, rtol=1e-4, atol=1e-4)


# ------------------------------------------------------------------------------------------------
# Import weight: the losses and the learner load no TensorFlow (docs/decisions/0080-own-td-primitives.md).


def test_losses_and_learner_import_without_tensorflow():
  code = (
    "import sys\n"
    "import rbve.agents.losses, rbve.agents.learning\n"
    "heavy = sorted(m for m in ('tensorflow', 'tensorflow_probability', 'distrax', 'rlax', "
    "'tensorflow_datasets') if m in sys.modules)\n"
    "print(heavy)\n"
    "assert not heavy, heavy\n"
  )
  done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
  assert done.returncode == 0, done.stdout + done.stderr
  assert done.stdout.strip() == "[]"
