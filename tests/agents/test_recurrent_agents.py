"""Recurrent agents through the shared learner: a few updates of each, and memory beating no memory."""

import jax
import numpy as np
import pytest

from rbve.agents import recurrent_agents as RA
from rbve.agents import recurrent_networks as RN
from rbve.datasets import memory_generation as G
from rbve.datasets import sequences as S
from rbve.environments import memory_envs as M
from rbve.errors import ConfigError

MEMORY = 3


@pytest.fixture(scope="module")
def memory_data():
  episodes = list(G.run_episodes(200, epsilon=0.25, seed=0, memory_length=MEMORY))
  return episodes, S.load_sequences(episodes, n_step=5, discount=0.99)


def _networks(size=16):
  return RN.make_recurrent_networks(RN.network_factory("mlp_lstm", 2, hidden_sizes=(size,), lstm_size=size), 2, (3,))


def test_configs_follow_table_6():
  r2d2 = RA.recurrent_config("R2D2")
  assert (r2d2.backup, r2d2.discount, r2d2.target_update_period, r2d2.batch_size, r2d2.n_step) == (
    "double_q",
    0.997,
    400,
    8,
    5,
  )
  assert RA.recurrent_config("BR").backup == "sarsa" and RA.recurrent_config("BR").ranking_coef == 0.05
  assert RA.recurrent_config("CQL").cql_coef == 0.01 and RA.recurrent_config("BC").head == "bc"
  with pytest.raises(ConfigError):
    RA.recurrent_config("QRr")
  with pytest.raises(ConfigError):
    RA.SequenceLearner(_networks(), RA.recurrent_config("B").replace(reparametrized=True))


@pytest.mark.parametrize("name", RA.RECURRENT_AGENTS)
def test_a_few_updates_of_each_recurrent_agent(memory_data, name):
  _, store = memory_data
  dev = S.device_sequence_store(store)
  cfg = RA.recurrent_config(name, batch_size=4, learning_rate=1e-3, target_update_period=2)
  learner = RA.SequenceLearner(_networks(8), cfg, updates_per_call=3)
  state = learner.init(jax.random.PRNGKey(1))
  new, metrics = learner.update(state, dev)
  assert int(new.step) == 3 and np.isfinite(metrics["loss"]) and metrics["trained_steps"] > 0
  moved = jax.tree.map(lambda a, b: float(np.abs(np.asarray(a) - np.asarray(b)).max()), new.params, state.params)
  assert max(jax.tree.leaves(moved)) > 0
  # Target refreshed at step 2 (period 2): it differs from the online params after the third update.
  assert any(jax.tree.leaves(jax.tree.map(lambda t, p: bool(np.any(t != p)), new.target_params, new.params)))
  expected = {"BC": "bc_loss", "CQL": "cql_loss", "BR": "ranking_loss"}.get(name, "td_loss")
  assert expected in metrics


def test_streamed_batches_and_seeds(memory_data):
  _, store = memory_data
  learner = RA.SequenceLearner(_networks(8), RA.recurrent_config("BR", batch_size=4), updates_per_call=2)
  states = learner.init_seeds(jax.random.split(jax.random.PRNGKey(0), 2))
  # Streamed batches [S, K, B, T]: two seeds, two updates each, one program.
  one = [store.gather(np.arange(4) + 4 * i) for i in range(2)]
  batches = jax.tree.map(lambda *x: np.stack(x), *[jax.tree.map(lambda *y: np.stack(y), *one)] * 2)
  learner.check_batches(batches, seeds=True)
  update = jax.jit(jax.vmap(learner.update_batches_pure))  # the one pure update, vmapped by the caller
  new_states, means, first_bad = update(states, batches)
  metrics = learner.host_metrics(states, means, first_bad, seeds=True)
  states = new_states
  assert metrics["loss"].shape == (2,) and np.all(np.isfinite(metrics["loss"]))
  assert np.asarray(states.step).tolist() == [2, 2]
  w = states.params["mlp_lstm_network/~/lstm/linear"]["w"]
  assert float(np.abs(w[0] - w[1]).max()) > 0  # different seeds, different parameters
  with pytest.raises(ConfigError, match=r"\[S, K, B, T\]"):
    learner.check_batches(one[0], seeds=True)


def test_recurrent_br_beats_feed_forward_b_on_the_memory_testbed(memory_data):
  from rbve.agents import EnvironmentSpec, builder_for

  episodes, store = memory_data
  # Recurrent BR, the shared learner on sequences.
  cfg = RA.recurrent_config("BR", batch_size=16, learning_rate=3e-3, discount=0.99, target_update_period=50)
  nets = _networks(32)
  learner = RA.SequenceLearner(nets, cfg, updates_per_call=100)
  state = learner.init(jax.random.PRNGKey(0))
  dev = S.device_sequence_store(store)
  for _ in range(3):
    state, _ = learner.update(state, dev)
  recurrent = RA.RecurrentEvaluator(nets, M.make_environment(MEMORY, seed=7), discount=0.99)
  rec = recurrent.run_episodes(learner.policy_params(state), 100)
  # Feed-forward B, the shared builder and learner on transitions of the same episodes.
  from rbve.datasets import Episodes, TransitionStore, device_store

  transitions = TransitionStore.from_episodes(Episodes.concatenate("memory", episodes), discount=0.99)
  builder = builder_for("B", learning_rate=3e-3, batch_size=64, target_update_period=50, hidden_sizes=(32, 32))
  data = device_store(transitions)
  ff_nets = builder.make_networks(EnvironmentSpec((3,), np.dtype(np.float32), 2))
  ff = builder.make_learner(ff_nets, updates_per_call=100)
  ff_state = ff.init(jax.random.PRNGKey(0))
  for _ in range(3):
    ff_state, _ = ff.update(ff_state, data)
  actor = builder.make_actor(builder.make_policy(ff_nets), M.make_environment(MEMORY, seed=7))
  feed_forward = actor.run_episodes(ff.policy_params(ff_state), 100)
  # Without memory the decision is a coin flip (expected return 0); with it, +1.
  assert rec.mean_return >= 0.9
  assert abs(feed_forward.mean_return) <= 0.4
  assert rec.mean_return > feed_forward.mean_return + 0.5
