"""Resolved agent records (AgentConfig / EnvironmentSpec to_dict, from_dict) and one builder for
every agent, recurrent ones included."""

import json

import jax
import numpy as np
import pytest

from rbve.agents import heads
from rbve.agents.builders import EnvironmentSpec, builder_for, builder_from_config
from rbve.agents.config import AGENTS, AgentConfig, agent_config, atari_config
from rbve.agents.constants import EVALUATION_EPSILON
from rbve.agents.learning import Learner
from rbve.agents.recurrent_agents import RECURRENT_AGENTS, recurrent_config
from rbve.datasets import learner_data
from rbve.datasets import memory_generation as MG
from rbve.datasets import options as options_lib
from rbve.datasets import sequences as S
from rbve.environments import memory_envs as M
from rbve.errors import ConfigError


@pytest.mark.parametrize(
  "config",
  [agent_config(n) for n in AGENTS]
  + [atari_config("BRr")]
  + [recurrent_config(n) for n in RECURRENT_AGENTS]
  + [agent_config("Qr", hidden_sizes=(7,), extra_terms=())],
)
def test_config_records_round_trip_through_json(config):
  record = json.loads(json.dumps(config.to_dict()))
  assert sorted(record) == sorted(f for f in AgentConfig.__dataclass_fields__)
  assert AgentConfig.from_dict(record) == config


def test_config_records_name_missing_and_unknown_fields():
  record = agent_config("B").to_dict()
  del record["discount"]
  record["gamma"] = 0.9
  with pytest.raises(ConfigError, match=r"missing field\(s\) \['discount'\].*unknown field\(s\) \['gamma'\]"):
    AgentConfig.from_dict(record)


def test_environment_spec_records():
  spec = EnvironmentSpec((84, 84, 4), np.dtype(np.uint8), 6)
  record = json.loads(json.dumps(spec.to_dict()))
  assert record == {"observation_shape": [84, 84, 4], "observation_dtype": "uint8", "num_actions": 6}
  assert EnvironmentSpec.from_dict(record) == spec
  with pytest.raises(ConfigError, match="missing"):
    EnvironmentSpec.from_dict({"num_actions": 3})


def test_heads_come_from_the_config_and_the_constant_has_one_definition():
  assert isinstance(heads.from_config(agent_config("BRr")), heads.TanhQ)
  assert isinstance(heads.from_config(agent_config("REM")), heads.Rem)
  assert isinstance(heads.from_config(recurrent_config("BC")), heads.RecurrentCore)
  assert not heads.from_config(recurrent_config("BC")).has_values
  assert agent_config("B").evaluation_epsilon == EVALUATION_EPSILON == 0.4**8
  assert recurrent_config("R2D2").network == "r2d2" and recurrent_config("R2D2").recurrent


def test_a_recurrent_agent_reads_sequence_datasets_with_its_options(tmp_path):
  path = MG.ensure_dataset(0.25, 0, episodes=30, memory_length=2, root=tmp_path)
  builder = builder_for("B", recurrent=True, network="mlp_lstm", hidden_sizes=(8,), batch_size=4, discount=0.99)
  options = options_lib.options_for("sequences", builder.config)
  assert (options.discount, options.n_step) == (0.99, builder.config.n_step)
  store = learner_data.device_data(str(path), "sequences", options)
  assert isinstance(store, S.DeviceSequenceStore)
  batch = store.sample(jax.random.PRNGKey(0), 4)
  assert batch.action.ndim == 2 and batch.action.shape[0] == 4


def test_a_recurrent_agent_through_the_shared_builder_and_learner():
  episodes = list(MG.run_episodes(40, epsilon=0.25, seed=0, memory_length=2))
  store = S.device_sequence_store(S.load_sequences(episodes, n_step=5, discount=0.99))
  builder = builder_for(
    "BR", recurrent=True, network="mlp_lstm", hidden_sizes=(8,), lstm_size=8, batch_size=4, discount=0.99
  )
  assert builder_from_config(AgentConfig.from_dict(builder.config.to_dict())).config == builder.config
  spec = EnvironmentSpec((M.DEFAULT_NUM_BITS + 2,), np.dtype(np.float32), M.NUM_ACTIONS)
  nets = builder.make_networks(spec)
  learner = builder.make_learner(nets, spec, updates_per_call=2)
  assert type(learner) is Learner
  state, metrics = learner.update(learner.init(jax.random.PRNGKey(0)), store)
  assert int(state.step) == 2 and np.isfinite(metrics["ranking_loss"])
  actor = builder.make_actor(builder.make_policy(nets), lambda seed: M.make_environment(2, seed=seed), discount=0.99)
  result = actor.run_episodes(learner.policy_params(state), 3, seed=1)
  again = actor.run_episodes(learner.policy_params(state), 3, seed=1)
  assert result.num_episodes == 3 and np.all(np.isfinite(result.predicted_q))
  assert np.array_equal(result.episode_returns, again.episode_returns)
  with pytest.raises(ConfigError, match=r"\[K, B, T\]"):
    learner.update_batches(state, store.sample(jax.random.PRNGKey(0), 4))
