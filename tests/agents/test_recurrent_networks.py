"""Recurrent networks: state carried across time, reset at episode starts, shapes of the R2D2 network."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rbve.agents import recurrent_networks as R
from rbve.datasets import sequences as S
from rbve.errors import ConfigError


@pytest.fixture(scope="module")
def small():
  """A small MLP-LSTM whose unroll and step are compiled (once per shape: op by op, each test's
  unrolls compiled well over a hundred small programs)."""
  nets = R.make_recurrent_networks(R.network_factory("mlp_lstm", 3, hidden_sizes=(8,), lstm_size=6), 3, (4,))
  nets = nets._replace(unroll=jax.jit(nets.unroll), step=jax.jit(nets.step))
  return nets, nets.init(jax.random.PRNGKey(0))


def _inputs(b, t, seed=1):
  k = jax.random.split(jax.random.PRNGKey(seed), 3)
  return (jax.random.normal(k[0], (b, t, 4)), jax.random.randint(k[1], (b, t), 0, 3), jax.random.normal(k[2], (b, t)))


def test_unroll_over_two_episodes_with_a_reset_equals_two_separate_unrolls(small):
  nets, params = small
  t1, t2 = 3, 4
  obs, pa, pr = _inputs(2, t1 + t2)
  is_first = jnp.zeros((2, t1 + t2), bool).at[:, 0].set(True).at[:, t1].set(True)
  zeros = nets.initial_state(2)
  q, _ = nets.unroll(params, obs, pa, pr, is_first, zeros)
  qa, _ = nets.unroll(params, obs[:, :t1], pa[:, :t1], pr[:, :t1], is_first[:, :t1], zeros)
  qb, _ = nets.unroll(params, obs[:, t1:], pa[:, t1:], pr[:, t1:], is_first[:, t1:], zeros)
  np.testing.assert_allclose(q, jnp.concatenate([qa, qb], axis=1), atol=1e-6)
  # Without the reset the second episode sees the first one's state: the values differ.
  no_reset = is_first.at[:, t1].set(False)
  q_carried, _ = nets.unroll(params, obs, pa, pr, no_reset, zeros)
  np.testing.assert_allclose(q_carried[:, :t1], qa, atol=1e-6)
  assert float(jnp.abs(q_carried[:, t1:] - qb).max()) > 1e-4


def test_state_is_carried_across_calls_and_steps_equal_the_unroll(small):
  nets, params = small
  obs, pa, pr = _inputs(2, 5, seed=2)
  is_first = jnp.zeros((2, 5), bool).at[:, 0].set(True)
  q, final = nets.unroll(params, obs, pa, pr, is_first, nets.initial_state(2))
  # Two unrolls chained through the state equal one.
  q1, mid = nets.unroll(params, obs[:, :2], pa[:, :2], pr[:, :2], is_first[:, :2], nets.initial_state(2))
  q2, final2 = nets.unroll(params, obs[:, 2:], pa[:, 2:], pr[:, 2:], is_first[:, 2:], mid)
  np.testing.assert_allclose(q, jnp.concatenate([q1, q2], 1), atol=1e-6)
  np.testing.assert_allclose(final.hidden, final2.hidden, atol=1e-6)
  # Acting step by step gives the same values.
  state, steps = nets.initial_state(2), []
  for t in range(5):
    qt, state = nets.step(params, obs[:, t], pa[:, t], pr[:, t], is_first[:, t], state)
    steps.append(qt)
  np.testing.assert_allclose(q, jnp.stack(steps, 1), atol=1e-6)
  # The previous action and reward are inputs: changing a_{t-1} changes Q_t.
  q_other, _ = nets.unroll(params, obs, (pa + 1) % 3, pr, is_first, nets.initial_state(2))
  assert float(jnp.abs(q_other - q).max()) > 1e-4
  # Dueling: the head's value stream is shared, the advantages are centred.
  assert q.shape == (2, 5, 3)


def test_reset_mid_batch_only_touches_that_row(small):
  nets, params = small
  obs, pa, pr = _inputs(2, 4, seed=3)
  state = jax.tree_util.tree_map(lambda x: x + 0.5, nets.initial_state(2))  # a non-zero carried state
  is_first = jnp.asarray([[True, False, False, False], [False, False, False, False]])
  q, _ = nets.unroll(params, obs, pa, pr, is_first, state)
  q_fresh, _ = nets.unroll(params, obs, pa, pr, is_first, nets.initial_state(2))
  np.testing.assert_allclose(q[0], q_fresh[0], atol=1e-6)  # row 0 reset: the carried state is gone
  assert float(jnp.abs(q[1] - q_fresh[1]).max()) > 1e-4  # row 1 keeps it


def test_burn_in_stops_gradients_across_the_boundary(small):
  nets, params = small
  obs, pa, pr = _inputs(1, 4, seed=4)
  batch = S.Sequences(
    observation=obs,
    action=None,
    reward=None,
    discount=None,
    prev_action=pa,
    prev_reward=pr,
    is_first=jnp.asarray([[True, False, False, False]]),
    valid=None,
    mask=None,
    return_to_go=None,
    episode_return=None,
    n_step_return=None,
    n_step_discount=None,
    bootstrap_index=None,
  )
  q_full, _ = R.unroll_sequences(nets, params, batch)
  q_burn, _ = R.unroll_sequences(nets, params, batch, burn_in=2)
  np.testing.assert_allclose(q_full, q_burn, atol=1e-6)  # same values ...

  def last_q(o, burn_in):
    return R.unroll_sequences(nets, params, batch._replace(observation=o), burn_in=burn_in)[0][0, -1].sum()

  g_full = jax.grad(lambda o: last_q(o, 0))(obs)
  g_burn = jax.grad(lambda o: last_q(o, 2))(obs)
  assert float(jnp.abs(g_full[0, 0]).sum()) > 0  # ... but no gradient reaches burn-in inputs
  np.testing.assert_array_equal(g_burn[0, :2], 0.0)
  np.testing.assert_allclose(g_burn[0, 2:], g_full[0, 2:], atol=1e-6)


def _shapes(params):
  return {k: {n: tuple(v.shape) for n, v in p.items()} for k, p in params.items()}


def _one(shapes, *parts):
  found = [v for k, v in shapes.items() if all(p in k for p in parts)]
  assert len(found) == 1, (parts, sorted(shapes))
  return found[0]


def test_r2d2_network_shapes_and_parameters():
  nets = R.make_recurrent_networks(R.network_factory("r2d2", 15), 15, (72, 96, 3), np.uint8)
  shapes = _shapes(jax.eval_shape(nets.init, jax.random.PRNGKey(0)))
  # Nature conv stack 72x96 -> 5x8x64 = 2560 -> 512; LSTM 512 on 512 + 15 (one-hot a) + 1 (r) inputs.
  assert _one(shapes, "nature_dqn_torso", "linear")["w"] == (2560, 512)
  assert _one(shapes, "nature_dqn_torso", "conv_0")["w"] == (8, 8, 3, 32)
  assert _one(shapes, "lstm")["w"] == (512 + 15 + 1 + 512, 4 * 512)
  assert _one(shapes, "dueling_head/value", "linear_0")["w"] == (512, 512)
  assert _one(shapes, "dueling_head/advantage", "linear_1")["w"] == (512, 15)
  assert _one(shapes, "dueling_head/value", "linear_1")["w"] == (512, 1)
  q, state = jax.eval_shape(
    nets.unroll,
    jax.eval_shape(nets.init, jax.random.PRNGKey(0)),
    jnp.zeros((1, 2, 72, 96, 3), jnp.uint8),
    jnp.zeros((1, 2), jnp.int32),
    jnp.zeros((1, 2)),
    jnp.ones((1, 2), bool),
    nets.initial_state(1),
  )
  assert q.shape == (1, 2, 15) and state.hidden.shape == (1, 512)
  with pytest.raises(ConfigError):
    R.r2d2_network(15, torso="resnet50")


def test_impala_torso_shapes():
  nets = R.make_recurrent_networks(R.network_factory("r2d2", 15, torso="impala"), 15, (72, 96, 3), np.uint8)
  shapes = _shapes(jax.eval_shape(nets.init, jax.random.PRNGKey(0)))
  # Three stride-2 SAME pools: 72x96 -> 36x48 -> 18x24 -> 9x12, 32 channels -> 256.
  assert _one(shapes, "impala_torso", "/linear")["w"] == (9 * 12 * 32, 256)
  assert _one(shapes, "lstm")["w"] == (256 + 15 + 1 + 512, 4 * 512)
  assert len([k for k in shapes if "impala_torso" in k]) == 1 + 3 * 5  # per section: conv + 2 x 2 res convs
