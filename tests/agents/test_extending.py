"""Extending the agents from outside the package: a new loss term (an L2 penalty on Q values) is one
class plus one registry line; it trains through the shared learner and its value is checked by hand."""

import haiku as hk
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rbve.agents import heads, terms
from rbve.agents.builders import EnvironmentSpec, builder_for, builder_from_config
from rbve.agents.config import AgentConfig
from rbve.agents.heads.base import Head
from rbve.agents.modules import NetworkOutput, make_torso
from rbve.errors import ConfigError
from rbve.types import Transitions

OBS_DIM, NUM_ACTIONS, B = 4, 3, 8
SPEC = EnvironmentSpec((OBS_DIM,), np.dtype(np.float32), NUM_ACTIONS)


class L2QPenalty(terms.Term):
  """coef * mean_B mean_a Q(s, a)^2 (keeps action values small)."""

  name = "l2_q_loss"

  @classmethod
  def from_config(cls, config):
    coef = terms.extra_coef(config, "l2_q")
    return cls(coef) if coef > 0 else None

  def __call__(self, ctx):
    return jnp.mean(jnp.square(ctx.q))


@pytest.fixture(autouse=True)
def registered():
  """The one registry line of each new part (undone after the test, keeping other tests' registries
  as the package has them)."""
  terms.register("l2_q", L2QPenalty)
  heads.register("dueling_example", DuelingQ)
  yield
  del terms.TERMS["l2_q"], heads.HEADS["dueling_example"]


def _batches(k=1, seed=0):
  rng = np.random.default_rng(seed)
  f32 = np.float32
  n = k * B
  t = Transitions(
    observation=rng.normal(size=(n, OBS_DIM)).astype(f32),
    action=rng.integers(0, NUM_ACTIONS, n).astype(np.int32),
    reward=rng.normal(size=n).astype(f32),
    discount=np.full(n, 0.9, f32),
    next_observation=rng.normal(size=(n, OBS_DIM)).astype(f32),
    next_action=rng.integers(0, NUM_ACTIONS, n).astype(np.int32),
    return_to_go=rng.normal(size=n).astype(f32),
    episode_return=np.zeros(n, f32),
  )
  return jax.tree.map(lambda x: x.reshape((k, B) + x.shape[1:]), t)


def test_a_registered_term_is_added_with_its_coefficient_and_checked_by_hand():
  builder = builder_for("B", batch_size=B, extra_terms={"l2_q": 0.5})
  assert builder.config.extra_terms == (("l2_q", 0.5),)
  nets = builder.make_networks(SPEC)
  learner = builder.make_learner(nets, updates_per_call=1)
  assert [t.name for t in learner.loss.terms] == ["l2_q_loss"]
  state = learner.init(jax.random.PRNGKey(0))
  batches = _batches()
  _, metrics = learner.update_batches(state, batches)
  # By hand, from the initial parameters on the batch (one update: the metrics are its values).
  q = np.asarray(nets.apply(state.params, batches.observation[0]).values, np.float64)
  q_next = np.asarray(nets.apply(state.target_params, batches.next_observation[0]).values, np.float64)
  b0 = jax.tree.map(lambda x: x[0], batches)
  rows = np.arange(B)
  td = b0.reward + b0.discount * q_next[rows, b0.next_action] - q[rows, b0.action]
  l2 = np.mean(q**2)
  assert metrics["l2_q_loss"] == pytest.approx(l2, rel=1e-5)
  assert metrics["td_loss"] == pytest.approx(np.mean(0.5 * td**2), rel=1e-5)
  assert metrics["loss"] == pytest.approx(np.mean(0.5 * td**2) + 0.5 * l2, rel=1e-5)


def test_the_term_trains_and_shrinks_q_and_the_record_round_trips():
  batches = _batches(k=200, seed=1)
  scales = {}
  for coef in (0.0, 5.0):
    builder = builder_for("B", batch_size=B, learning_rate=1e-2, extra_terms=(("l2_q", coef),) if coef else ())
    nets = builder.make_networks(SPEC)
    learner = builder.make_learner(nets, updates_per_call=200)
    state, metrics = learner.update_batches(learner.init(jax.random.PRNGKey(1)), batches)
    assert np.isfinite(metrics["loss"])
    q = nets.apply(state.params, batches.observation[0]).values
    scales[coef] = float(jnp.mean(jnp.square(q)))
  assert scales[5.0] < 0.5 * scales[0.0]
  config = builder_for("BR", extra_terms=(("l2_q", 0.25),)).config
  assert AgentConfig.from_dict(config.to_dict()) == config
  assert builder_from_config(config).config == config


def test_unregistered_terms_are_refused():
  with pytest.raises(ConfigError, match="extra_terms"):
    builder_for("B", extra_terms=(("l1_q", 0.1),))


class DuelingQ(Head):
  """A new head: Q = V + A - mean_a A on the configured torso."""

  name = "dueling_example"

  def network_fn(self, num_actions, network, hidden_sizes):
    def fn(observation, taus=None, head_weights=None):
      h = make_torso(network, hidden_sizes)(observation)
      v = hk.Linear(1, name="value")(h)
      a = hk.Linear(num_actions, name="advantage")(h)
      return NetworkOutput(values=v + a - jnp.mean(a, axis=-1, keepdims=True))

    return fn


def test_a_registered_head_trains_and_acts():
  builder = builder_for("QR", head="dueling_example", batch_size=B)
  nets = builder.make_networks(SPEC)
  assert isinstance(nets.head, DuelingQ)
  learner = builder.make_learner(nets, updates_per_call=5)
  state, metrics = learner.update_batches(learner.init(jax.random.PRNGKey(2)), _batches(k=5))
  assert int(state.step) == 5 and np.isfinite(metrics["ranking_loss"])
  policy = jax.jit(builder.make_policy(nets, evaluation=False))
  obs = _batches().observation[0, 0]
  action, q = policy(learner.policy_params(state), jax.random.PRNGKey(0), obs)
  values = np.asarray(nets.apply(state.params, obs[None]).values[0])
  assert int(action) == int(np.argmax(values)) and float(q) == pytest.approx(values.max())
