"""The decoupled discretised Q head on float actions (docs/decisions/0100-decoupled-discretised-q.md):
its loss by hand on 2 dimensions x 3 bins, binning through the rlu_control loader, every agent's few
learner steps, the EnvironmentSpec / AgentConfig records, and BR learning on real dm-control data."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rbve.agents import builders, heads
from rbve.agents.config import AgentConfig, agent_config, for_float_actions
from rbve.agents.learning import PolicyParams
from rbve.agents.loss_fns import LossParams, TransitionLoss
from rbve.agents.modules import NetworkOutput
from rbve.datasets import action_bins
from rbve.errors import ConfigError
from rbve.types import Transitions

pytest.importorskip("dm_control")

GRID = np.asarray([[-1.0, 0.0, 1.0], [-1.0, 0.0, 1.0]], np.float32)  # 2 dimensions x 3 bins


class ValuesAreObservations:
  """Networks whose Q_d(s, k) is the observation itself (reshaped [B, 2, 3]): values by hand."""

  def __init__(self, head):
    self.head, self.action_grid, self.num_actions = head, GRID, 0

  def apply(self, params, observation, taus=None, head_weights=None):
    del params, taus, head_weights
    return NetworkOutput(values=jnp.asarray(observation).reshape(-1, 2, 3))


def hand_batch():
  q_s = [1.0, 2.0, 3.0, 0.0, -1.0, 4.0]  # Q_0(s, .) = [1, 2, 3], Q_1(s, .) = [0, -1, 4]
  q_next = [2.0, 0.0, 1.0, 1.0, 3.0, 5.0]  # Q'_0(s', .) = [2, 0, 1], Q'_1(s', .) = [1, 3, 5]
  f = lambda x: np.asarray([x], np.float32)  # noqa: E731
  return Transitions(
    observation=f(q_s),
    action=f([-0.9, 0.2]),  # bins 0 and 1
    reward=f(0.5),
    discount=f(0.9),
    next_observation=f(q_next),
    next_action=f([0.7, -0.6]),  # bins 2 and 0
    return_to_go=f(3.0),
    episode_return=f(3.0),
    next_action_valid=None,
  )


def hand_loss(name, **overrides):
  config = for_float_actions(agent_config(name, batch_size=1, **overrides))
  head = heads.from_config(config)
  networks = ValuesAreObservations(head)
  params = LossParams({}, jnp.zeros(()))
  return TransitionLoss(config, head)(networks, params, params, hand_batch(), jax.random.PRNGKey(0))


def test_sarsa_td_and_ranking_by_hand():
  # Q(s, a) = mean(Q_0(s, 0), Q_1(s, 1)) = mean(1, -1) = 0; Q'(s', a') = mean(1, 1) = 1.
  # td = 0.5 + 0.9 * 1 - 0 = 1.4; td loss 0.5 td^2 = 0.98.
  _, m = hand_loss("B")
  np.testing.assert_allclose(m["td_loss"], 0.98, rtol=1e-6)
  # Ranking per dimension (margin 0.05, one row so w = 1):
  #   d0: a = 0, others 2, 3: (2 - 1 + .05)^2 + (3 - 1 + .05)^2 = 1.1025 + 4.2025 = 5.305
  #   d1: a = 1, others 0, 4: (0 + 1 + .05)^2 + (4 + 1 + .05)^2 = 1.1025 + 25.5025 = 26.605
  # mean over dimensions 15.955; BR's loss 0.98 + 0.05 * 15.955.
  loss, m = hand_loss("BR")
  np.testing.assert_allclose(m["ranking_loss"], 15.955, rtol=1e-6)
  np.testing.assert_allclose(loss, 0.98 + 0.05 * 15.955, rtol=1e-6)


def test_max_double_q_mc_cql_and_bc_by_hand():
  # max_a Q'(s', a) = mean_d max_k Q'_d = mean(2, 5) = 3.5: td = 0.5 + 0.9 * 3.5 = 3.65.
  np.testing.assert_allclose(hand_loss("Q")[1]["td_loss"], 0.5 * 3.65**2, rtol=1e-6)
  # Double-Q: the online values at s' choose (the same values here): the same target.
  np.testing.assert_allclose(hand_loss("DDQN", cql_coef=0.0)[1]["td_loss"], 0.5 * 3.65**2, rtol=1e-6)
  # MC: td = G - Q(s, a) = 3 - 0.
  np.testing.assert_allclose(hand_loss("MC")[1]["td_loss"], 0.5 * 9.0, rtol=1e-6)
  # CQL per dimension: logsumexp(Q_d) - Q_d(a_d), averaged.
  lse = lambda xs: math.log(sum(math.exp(x) for x in xs))  # noqa: E731
  cql = 0.5 * ((lse([1, 2, 3]) - 1.0) + (lse([0, -1, 4]) + 1.0))
  np.testing.assert_allclose(hand_loss("CQL")[1]["cql_loss"], cql, rtol=1e-5)


def test_bc_is_per_dimension_cross_entropy():
  config = for_float_actions(agent_config("BC", batch_size=1))
  assert config.head == "decoupled_bc"
  head = heads.from_config(config)

  class Logits(ValuesAreObservations):
    def apply(self, params, observation, taus=None, head_weights=None):
      return NetworkOutput(logits=jnp.asarray(observation).reshape(-1, 2, 3))

  params = LossParams({}, jnp.zeros(()))
  _, m = TransitionLoss(config, head)(Logits(head), params, params, hand_batch(), jax.random.PRNGKey(0))
  lse = lambda xs: math.log(sum(math.exp(x) for x in xs))  # noqa: E731
  np.testing.assert_allclose(m["bc_loss"], 0.5 * ((lse([1, 2, 3]) - 1) + (lse([0, -1, 4]) + 1)), rtol=1e-5)


def test_policy_plays_bin_values_and_reports_mean_q():
  config = for_float_actions(agent_config("B"))
  head = heads.from_config(config)
  networks = ValuesAreObservations(head)
  policy = head.make_policy(networks, config, 0.0)
  obs = np.asarray([1.0, 2.0, 3.0, 0.0, -1.0, 4.0], np.float32)
  action, q = policy(PolicyParams({}, jnp.zeros(())), jax.random.PRNGKey(0), obs)
  np.testing.assert_array_equal(np.asarray(action), [1.0, 1.0])  # argmax bins 2, 2
  np.testing.assert_allclose(q, 3.5)
  assert np.asarray(action).dtype == np.float32


def test_records_round_trip_and_config_checks():
  spec = builders.EnvironmentSpec((5,), np.dtype("float32"), 0, (-1.0, -2.0), (1.0, 2.0))
  assert builders.EnvironmentSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec
  discrete = builders.EnvironmentSpec((3,), np.dtype("float32"), 4)
  assert set(discrete.to_dict()) == {"observation_shape", "observation_dtype", "num_actions"}
  assert builders.EnvironmentSpec.from_dict(discrete.to_dict()) == discrete
  config = for_float_actions(agent_config("BRr", action_bins=5))
  assert (config.head, config.network_head, config.reparametrized) == ("decoupled", "decoupled", True)
  assert AgentConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
  old = config.to_dict()
  del old["action_bins"]  # a record written before the field
  assert AgentConfig.from_dict(old).action_bins == 3
  with pytest.raises(ConfigError, match="action_bins"):
    agent_config("B", action_bins=1)
  with pytest.raises(ConfigError, match="float"):
    for_float_actions(agent_config("IQN"))


# -- real dm-control data -----------------------------------------------------------------------------

STEPS = 300  # episode length here (the protocol's 1000 would make the test slower)


def pd_policy(observation):
  """point_mass: push towards the origin (observation: position [2], velocity [2]); returns about
  230 of 300 (its 5-bin rounding about 229, its 3-bin rounding about 32: docs/control.md)."""
  return np.clip(-20.0 * observation[:2] - 5.0 * observation[2:], -1.0, 1.0).astype(np.float32)


@pytest.fixture(scope="module")
def point_mass(tmp_path_factory):
  from rbve.datasets import control_generation

  out = tmp_path_factory.mktemp("pm") / "data"
  control_generation.generate_control_dataset(
    "point_mass", "easy", 40, out, policy=pd_policy, epsilon=0.3, seed=1, episode_steps=STEPS
  )
  return out


def load(path, **kwargs):
  from rbve.datasets import rlu_control

  return rlu_control.load_rlu_control(str(path), **kwargs)


def test_bins_round_trip_through_the_loader(tmp_path):
  from rbve.datasets import control_generation

  grid = action_bins.bin_values([-1, -1], [1, 1], 3)
  rng = np.random.default_rng(0)
  policy = lambda obs: action_bins.bin_actions(rng.integers(0, 3, 2), grid)  # noqa: E731
  control_generation.generate_control_dataset(
    "point_mass", "easy", 2, tmp_path / "d", policy=policy, seed=0, episode_steps=12
  )
  store = load(tmp_path / "d")
  spec = builders.EnvironmentSpec.from_store(store)
  assert spec.num_actions == 0 and spec.action_minimum == (-1.0, -1.0)
  builder = builders.AgentBuilder(for_float_actions(agent_config("B")))
  networks = builder.make_networks(spec)
  np.testing.assert_array_equal(networks.action_grid, grid)
  index = np.asarray(builder.head.dataset_actions(networks, jnp.asarray(store.action)))
  assert index.shape == store.action.shape and index.dtype == np.int32
  # Bin values played go through the writer and the loader bit for bit and map back to themselves.
  np.testing.assert_array_equal(action_bins.bin_actions(index, grid), store.action)
  assert len(np.unique(index)) == 3


@pytest.mark.parametrize("name", ["B", "BR", "BRr", "Q", "QR", "QRr", "DDQN", "CQL", "MC", "BC"])
def test_each_agent_learner_steps_are_finite(point_mass, name):
  from rbve import datasets

  store = datasets.device_store(load(point_mass))
  builder = builders.AgentBuilder(
    for_float_actions(agent_config(name, batch_size=16, hidden_sizes=(16,), updates_per_call=3))
  )
  spec = builders.EnvironmentSpec.from_store(store)._replace(action_minimum=(-1.0, -1.0), action_maximum=(1.0, 1.0))
  networks = builder.make_networks(spec)
  learner = builder.make_learner(networks, spec)
  state = learner.init(jax.random.PRNGKey(0))
  state, metrics = learner.update(state, store)
  state, metrics = learner.update(state, store)
  assert all(np.isfinite(v) for v in metrics.values()), metrics
  assert metrics["loss"] > 0


def test_br_learns_point_mass_well_above_random(point_mass):
  from rbve import datasets
  from rbve.environments import control_envs

  store = datasets.device_store(load(point_mass))
  env = lambda seed: control_envs.make_environment(
    "point_mass/easy",
    seed=seed,  # noqa: E731
    episode_steps=STEPS,
  )
  spec = builders.EnvironmentSpec.from_environment(env(0))
  assert spec.continuous and spec.action_minimum == (-1.0, -1.0)
  builder = builders.AgentBuilder(
    for_float_actions(
      agent_config(
        "BR",
        batch_size=64,
        hidden_sizes=(64, 64),
        learning_rate=1e-3,
        target_update_period=100,
        updates_per_call=100,
        action_bins=5,
      )
    )
  )
  networks = builder.make_networks(spec)
  learner = builder.make_learner(networks, spec)
  state = learner.init(jax.random.PRNGKey(0))
  for _ in range(15):
    state, _ = learner.update(state, store)
  actor = builder.make_actor(builder.make_policy(networks), env)
  trained = actor.run_episodes(learner.policy_params(state), 5, seed=7).mean_return
  random = builders.AgentBuilder(for_float_actions(agent_config("BR")))
  rnd_policy = random.make_policy(networks, epsilon=1.0)
  baseline = builder.make_actor(rnd_policy, env).run_episodes(learner.policy_params(state), 5, seed=7).mean_return
  print("BR", trained, "random", baseline)
  assert trained > max(10 * baseline, 0.1 * STEPS), (trained, baseline)
