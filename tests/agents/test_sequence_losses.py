"""n-step targets with value rescaling and the recurrent agents' sequence loss, by hand and against rlax."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import rlax

from rbve.agents import sequence_losses as L
from rbve.datasets import sequences as S
from rbve.errors import ConfigError


def h(x, eps=1e-3):
  return np.sign(x) * (np.sqrt(np.abs(x) + 1) - 1) + eps * x


def h_inv(y, eps=1e-3):
  # Inverse of h (R2D2, Kapturowski et al., 2019, appendix).
  return np.sign(y) * (((np.sqrt(1 + 4 * eps * (np.abs(y) + 1 + eps)) - 1) / (2 * eps)) ** 2 - 1)


def test_value_rescaling_pair_by_hand():
  x = np.asarray([-30.0, -1.0, 0.0, 0.5, 8.0, 100.0], np.float32)
  np.testing.assert_allclose(L.value_rescale(x), h(x), rtol=1e-5)
  # float32 h^{-1} loses about 4 digits to cancellation in (sqrt(1 + 4 eps (|y| + 1 + eps)) - 1) / 2 eps.
  np.testing.assert_allclose(L.inverse_value_rescale(L.value_rescale(x)), x, rtol=1e-3, atol=1e-5)
  y = h(x.astype(np.float64))
  np.testing.assert_allclose(h_inv(y), x, rtol=1e-9)  # the reference pair is exact in float64
  np.testing.assert_allclose(L.inverse_value_rescale(jnp.asarray(y, jnp.float32)), x, rtol=1e-3, atol=1e-5)


def test_targets_by_hand_for_each_backup():
  # One row of 4 steps, 2 actions; step j = 2 bootstraps step 0 (R = 1.5, Gamma = 0.81).
  q_target = np.zeros((1, 4, 2), np.float32)
  q_target[0, 2] = [3.0, 8.0]
  q_online = np.zeros((1, 4, 2), np.float32)
  q_online[0, 2] = [1.0, 0.0]  # double-Q picks action 0, the target's max is action 1
  action = np.asarray([[1, 1, 0, 0]])
  ret = np.asarray([[1.5, 0, 0, 0]], np.float32)
  gam = np.asarray([[0.81, 0, 0, 0]], np.float32)
  idx = np.asarray([[2, 2, 3, 3]], np.int32)
  args = (q_target, q_online, action, ret, gam, idx)
  y = {
    b: float(L.sequence_td_targets(*args, backup=b, value_rescaling=False)[0, 0]) for b in ("double_q", "sarsa", "max")
  }
  assert y == pytest.approx({"double_q": 1.5 + 0.81 * 3.0, "sarsa": 1.5 + 0.81 * 3.0, "max": 1.5 + 0.81 * 8.0})
  y_r = float(L.sequence_td_targets(*args, backup="max", value_rescaling=True)[0, 0])
  assert y_r == pytest.approx(h(1.5 + 0.81 * h_inv(8.0)), rel=1e-5)
  with pytest.raises(ConfigError):
    L.sequence_td_targets(*args, backup="mc")


def test_double_q_n_step_rescaled_matches_rlax_transformed_n_step_q_learning():
  rng = np.random.default_rng(0)
  t, a, n, gamma = 9, 3, 5, 0.997
  reward = rng.normal(size=(1, t)).astype(np.float32)
  discount = np.ones((1, t), np.float32)
  discount[0, -2:] = 0.0  # terminal at the last transition
  valid = np.ones((1, t), bool)
  ret, gam, idx = L.sequence_n_step_components(jnp.asarray(reward), jnp.asarray(discount), jnp.asarray(valid), n, gamma)
  q_online = rng.normal(size=(1, t, a)).astype(np.float32)
  q_target = rng.normal(size=(1, t, a)).astype(np.float32)
  action = rng.integers(0, a, size=(1, t))
  y = L.sequence_td_targets(q_target, q_online, action, ret, gam, idx, "double_q", True)
  ours = np.asarray(y[0, :-1]) - q_online[0, np.arange(t - 1), action[0, :-1]]
  theirs = rlax.transformed_n_step_q_learning(
    q_online[0, :-1],
    action[0, :-1],
    q_target[0, 1:],
    jnp.argmax(q_online[0, 1:], -1),
    reward[0, :-1],
    gamma * discount[0, :-1],
    n,
    tx_pair=rlax.SIGNED_HYPERBOLIC_PAIR,
  )
  np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=1e-6)


def test_in_jit_components_equal_the_data_pipelines():
  rewards = [[1.0, 2.0, 3.0, 4.0], [5.0, 6.0]]
  eps = []
  for r in rewards:
    k = len(r)
    eps.append(
      {
        "steps": {
          "observation": np.zeros((k + 1, 1), np.float32),
          "action": np.zeros(k + 1, np.int64),
          "reward": np.asarray(r + [0.0], np.float32),
          "discount": np.ones(k + 1, np.float32),
          "is_first": np.arange(k + 1) == 0,
          "is_last": np.arange(k + 1) == k,
          "is_terminal": np.zeros(k + 1, bool),
        }
      }
    )
  b = S.load_sequences(eps, n_step=3, discount=0.9).materialize()
  ret, gam, idx = jax.jit(lambda r, d, v: L.sequence_n_step_components(r, d, v, 3, 0.9))(b.reward, b.discount, b.valid)
  np.testing.assert_allclose(ret, b.n_step_return, rtol=1e-6)
  np.testing.assert_allclose(gam, b.n_step_discount, rtol=1e-6)
  np.testing.assert_array_equal(idx, b.bootstrap_index)


def _batch(mask):
  mask = np.asarray(mask, np.float32)
  shape = mask.shape
  zeros = np.zeros(shape, np.float32)
  return S.Sequences(
    observation=None,
    action=np.zeros(shape, np.int32),
    reward=zeros,
    discount=zeros,
    prev_action=np.zeros(shape, np.int32),
    prev_reward=zeros,
    is_first=zeros.astype(bool),
    valid=mask > 0,
    mask=mask,
    return_to_go=np.full(shape, 2.0, np.float32),
    episode_return=zeros,
    n_step_return=np.ones(shape, np.float32),
    n_step_discount=zeros,
    bootstrap_index=np.zeros(shape, np.int32),
  )


def test_sequence_loss_is_the_masked_mean_of_the_per_step_terms():
  # Targets are R = 1 (Gamma = 0); Q(s, a=0) = 0, 2, 4 on three trained steps, a fourth is masked out.
  q = np.zeros((1, 4, 2), np.float32)
  q[0, :, 0] = [0.0, 2.0, 4.0, 100.0]
  batch = _batch([[1, 1, 1, 0]])
  cfg = L.SequenceLossConfig(backup="sarsa", value_rescaling=False)
  loss, metrics = L.sequence_loss(jnp.asarray(q), jnp.asarray(q), batch, cfg)
  assert float(loss) == pytest.approx((0.5 * 1 + 0.5 * 1 + 0.5 * 9) / 3)
  assert float(metrics["trained_steps"]) == 3
  # CQL adds logsumexp(Q) - Q(s, a) per step.
  cql = L.SequenceLossConfig(backup="double_q", cql_coef=0.5, value_rescaling=False)
  loss_c, m = L.sequence_loss(jnp.asarray(q), jnp.asarray(q), batch, cql)
  lse = np.log(np.exp(q[0, :3, 0]) + 1.0) - q[0, :3, 0]
  assert float(m["cql_loss"]) == pytest.approx(lse.mean(), rel=1e-5)
  assert float(loss_c) == pytest.approx(float(loss) + 0.5 * lse.mean(), rel=1e-5)
  # Monte-Carlo regresses on G = 2: (2 - 0)^2, 0, (2 - 4)^2 halved.
  mc = L.SequenceLossConfig(backup="mc", value_rescaling=False)
  assert float(L.sequence_loss(jnp.asarray(q), jnp.asarray(q), batch, mc)[0]) == pytest.approx(4 / 3)


def test_sarsa_leaves_out_the_td_term_of_steps_without_a_dataset_bootstrap_action():
  q = np.zeros((1, 4, 2), np.float32)
  q[0, :, 0] = [0.0, 2.0, 4.0, 100.0]
  batch = _batch([[1, 1, 1, 0]])._replace(bootstrap_action_valid=np.array([[1, 0, 1, 1]], bool))
  sarsa = L.SequenceLossConfig(backup="sarsa", value_rescaling=False)
  loss, m = L.sequence_loss(jnp.asarray(q), jnp.asarray(q), batch, sarsa)
  assert float(loss) == pytest.approx((0.5 * 1 + 0.5 * 9) / 3)  # step 1's (1 - 2)^2 / 2 left out
  assert float(m["td_loss"]) == pytest.approx(float(loss))
  # backups that do not use the dataset's next action keep every step
  ddqn = L.SequenceLossConfig(backup="double_q", value_rescaling=False)
  assert float(L.sequence_loss(jnp.asarray(q), jnp.asarray(q), batch, ddqn)[0]) == pytest.approx(
    (0.5 * 1 + 0.5 * 1 + 0.5 * 9) / 3
  )


def test_bc_and_ranking_terms_and_gradients_respect_the_mask():
  q = jnp.asarray([[[2.0, 0.0], [0.0, 0.0], [5.0, -5.0]]])
  batch = _batch([[1, 1, 0]])
  bc = L.SequenceLossConfig(backup="none", bc=True, bc_coef=1.0)
  loss, m = L.sequence_loss(q, q, batch, bc)
  assert float(loss) == pytest.approx((np.log(1 + np.exp(-2.0)) + np.log(2.0)) / 2, rel=1e-5)
  assert float(m["bc_accuracy"]) == pytest.approx(1.0)  # argmax of the tie [0, 0] is action 0
  grad = jax.grad(lambda x: L.sequence_loss(x, x, batch, bc)[0])(q)
  assert float(jnp.abs(grad[0, 2]).sum()) == 0.0 and float(jnp.abs(grad[0, 0]).sum()) > 0
  br = L.SequenceLossConfig(backup="sarsa", ranking_coef=1.0, ranking_margin=0.05, value_rescaling=False)
  _, m = L.sequence_loss(q, q, batch, br)
  # Step 1: the other action ties the dataset action: hinge (0 - 0 + 0.05)^2; step 0 satisfies the margin.
  # Equal returns give weight exp(0) = 1 to both steps.
  assert float(m["ranking_loss"]) == pytest.approx(0.05**2 / 2, rel=1e-5)


def test_config_from_agent_fields_and_rejections():
  from types import SimpleNamespace

  base = dict(
    name="X",
    reparametrized=False,
    head="q",
    backup="sarsa",
    ranking_coef=0.05,
    ranking_margin=0.05,
    ranking_beta=0.5,
    cql_coef=0.0,
    bc_coef=0.0,
    td_loss="squared",
    huber_delta=1.0,
  )
  cfg = L.from_agent_config(SimpleNamespace(**base))
  assert cfg.backup == "sarsa" and cfg.ranking_coef == 0.05 and cfg.value_rescaling
  with pytest.raises(ConfigError, match="reparametrized"):
    L.from_agent_config(SimpleNamespace(**dict(base, reparametrized=True)))
  with pytest.raises(ConfigError):
    L.SequenceLossConfig(backup="none")
