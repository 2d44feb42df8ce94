"""Losses of the actor-critic baselines on float actions, as pure batched functions.

TD3+BC (Fujimoto & Gu, 2021, "A Minimalist Approach to Offline Reinforcement Learning") and CRR
(Wang et al., 2020, "Critic Regularized Regression"), in the style of rbve.agents.losses: arrays with
a leading batch axis B, per-example outputs [B] unless the equation needs a batch statistic (TD3+BC's
lambda), rlax's sign (a TD error is target - prediction), targets wrapped in stop_gradient, chex
rank checks at trace time. Actions are float vectors [B, D] inside the bounds [lo, hi] of each
dimension; h = (hi - lo) / 2 is the action half-range ("the action scale": max_action on [-1, 1]).
The loss objects that call these are rbve.agents.loss_fns.Td3BcLoss and CrrLoss.
"""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp

from rbve.errors import ConfigError

Array = chex.Array

# TD3+BC's lambda = alpha / mean |Q|: the mean is bounded below by this, so a critic that outputs 0
# on a whole batch (never seen in training; possible at a contrived init) gives a finite lambda.
MIN_ABS_Q = 1e-6
# CRR's Gaussian policy: log std (in units of the half-range) is clipped to this range.
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def scale_to_bounds(x: Array, minimum: Array, maximum: Array) -> Array:
  """mid + h x: x in [-1, 1] (a tanh output) -> [lo, hi], mid = (lo + hi) / 2. [B, D] -> [B, D]."""
  minimum, maximum = jnp.asarray(minimum, jnp.float32), jnp.asarray(maximum, jnp.float32)
  return 0.5 * (maximum + minimum) + 0.5 * (maximum - minimum) * x


def smoothed_target_actions(
  mu_t: Array, noise: Array, minimum: Array, maximum: Array, noise_std: float = 0.2, noise_clip: float = 0.5
) -> Array:
  """TD3's target policy smoothing: a' = clip(mu'(s') + clip(sigma h n, -c h, c h), lo, hi).

  mu_t: the target actor's action at s' [B, D]; noise: n ~ N(0, 1) [B, D]; sigma = noise_std (0.2),
  c = noise_clip (0.5), both in units of the half-range h. -> [B, D].
  """
  chex.assert_rank([mu_t, noise], 2)
  chex.assert_equal_shape([mu_t, noise])
  minimum, maximum = jnp.asarray(minimum, jnp.float32), jnp.asarray(maximum, jnp.float32)
  half = 0.5 * (maximum - minimum)
  eps = jnp.clip(noise_std * half * noise, -noise_clip * half, noise_clip * half)
  return jnp.clip(mu_t + eps, minimum, maximum)


def clipped_double_q_td_error(q_tm1: Array, r_t: Array, discount_t: Array, q_t: Array) -> Array:
  """td_k = sg(r_t + discount_t min_j Q'_j(s', a')) - Q_k(s, a) for each critic k.

  q_tm1: Q_k(s, a) [B, N]; q_t: Q'_j(s', a') [B, N] (a' the smoothed target action); r_t,
  discount_t [B] (discount_t = gamma^n times the data's discount). -> [B, N].
  """
  chex.assert_rank([q_tm1, r_t, discount_t, q_t], [2, 1, 1, 2])
  target = jax.lax.stop_gradient(r_t + discount_t * jnp.min(q_t, axis=-1))
  return target[:, None] - q_tm1


def expected_td_error(q_tm1: Array, r_t: Array, discount_t: Array, q_t: Array) -> Array:
  """td = sg(r_t + discount_t mean_j Q'(s', a'_j)) - Q(s, a), a'_j ~ pi'(.|s') (CRR's critic).

  q_tm1 [B]; q_t: Q'(s', a'_j) [B, M] for M samples (M = 1: the dataset's next action). -> [B].
  """
  chex.assert_rank([q_tm1, r_t, discount_t, q_t], [1, 1, 1, 2])
  target = jax.lax.stop_gradient(r_t + discount_t * jnp.mean(q_t, axis=-1))
  return target - q_tm1


def td3_bc_actor_loss(q_pi: Array, pi: Array, a_tm1: Array, alpha: float = 2.5) -> tuple[Array, Array]:
  """TD3+BC's actor loss (eq. 3 of Fujimoto & Gu): -lambda mean_B Q_1(s, pi(s)) + mean_{B,D} (pi(s) - a)^2,

  lambda = alpha / sg(mean_B |Q_1(s, pi(s))|) (bounded: mean |Q| >= MIN_ABS_Q). q_pi [B], pi and the
  dataset actions a_tm1 [B, D]. -> (scalar loss, lambda).
  """
  chex.assert_rank([q_pi, pi, a_tm1], [1, 2, 2])
  chex.assert_equal_shape([pi, a_tm1])
  lmbda = alpha / jnp.maximum(jax.lax.stop_gradient(jnp.mean(jnp.abs(q_pi))), MIN_ABS_Q)
  return -lmbda * jnp.mean(q_pi) + jnp.mean(jnp.square(pi - a_tm1)), lmbda


def gaussian_log_prob(a: Array, mean: Array, std: Array) -> Array:
  """log N(a; mean, diag(std^2)) = sum_d [-(a_d - mean_d)^2 / (2 std_d^2) - log std_d - log(2 pi) / 2].

  [B, D] each -> [B].
  """
  chex.assert_rank([a, mean, std], 2)
  chex.assert_equal_shape([a, mean, std])
  z = (a - mean) / std
  return jnp.sum(-0.5 * jnp.square(z) - jnp.log(std) - 0.5 * math.log(2.0 * math.pi), axis=-1)


def crr_advantage(q_tm1: Array, q_samples: Array) -> Array:
  """A(s, a) = Q(s, a) - mean_j Q(s, a_j), a_j ~ pi(.|s) (CRR's advantage estimate). q_tm1 [B],
  q_samples [B, M] -> [B]."""
  chex.assert_rank([q_tm1, q_samples], [1, 2])
  return q_tm1 - jnp.mean(q_samples, axis=-1)


def crr_weights(advantage: Array, kind: str = "exp", beta: float = 1.0, max_weight: float = 20.0) -> Array:
  """CRR's f(A), stop-gradient: 'exp' min(exp(A / beta), max_weight); 'binary' 1[A > 0]. [B] -> [B].

  'exp' is computed as exp(min(A / beta, log max_weight)): the same value, never overflowing.
  """
  chex.assert_rank(advantage, 1)
  advantage = jax.lax.stop_gradient(advantage)
  if kind == "exp":
    return jnp.exp(jnp.minimum(advantage / beta, math.log(max_weight)))
  if kind == "binary":
    return (advantage > 0).astype(jnp.float32)
  raise ConfigError(f"crr_weights: kind must be 'exp' or 'binary', found {kind!r} (AgentConfig.crr_weight)")


def crr_policy_loss(log_prob: Array, weights: Array) -> Array:
  """-f(A(s, a)) log pi(a|s) per example (weights from crr_weights). [B], [B] -> [B]."""
  chex.assert_rank([log_prob, weights], 1)
  return -jax.lax.stop_gradient(weights) * log_prob
