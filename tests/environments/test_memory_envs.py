"""The memory-chain testbed: its observations, the scripted policy with memory, and its datasets."""

import numpy as np
import pytest

from rbve.datasets import memory_generation as G
from rbve.datasets import sequences as S
from rbve.datasets.rlds_writer import read_metadata
from rbve.environments import memory_envs as M
from rbve.errors import ConfigError, DatasetError


def test_environment_hides_the_context_until_the_decision():
  env = M.make_environment(memory_length=4, seed=0)
  ts = env.reset()
  assert ts.observation.shape == (3,) and ts.observation.dtype == np.float32
  context = ts.observation[2]
  assert context in (-1.0, 1.0)
  observations, rewards = [ts.observation], []
  for _ in range(env.episode_length - 1):
    ts = env.step(0)
    observations.append(ts.observation)
    rewards.append(ts.reward)
  assert not ts.last()
  # The context shows on the first two observations only; the time runs down to 1/L at the decision.
  assert [o[2] for o in observations] == [context, context, 0.0, 0.0, 0.0]
  np.testing.assert_allclose([o[0] for o in observations], [1.0, 1.0, 0.75, 0.5, 0.25])
  ts = env.step(int(context > 0))  # the decision: repeat the bit
  assert ts.last() and ts.reward == 1.0 and ts.discount == 0.0 and rewards == [0.0] * 4


def test_scripted_policy_is_optimal_and_epsilon_sets_the_noise():
  perfect = [float(e["episode_return"]) for e in G.run_episodes(40, epsilon=0.0, seed=1, memory_length=5)]
  assert perfect == [1.0] * 40
  eps = list(G.run_episodes(400, epsilon=0.25, seed=1, memory_length=5))
  # The decision is replaced w.p. 0.25 and then wrong half the time: E[return] = 1 - 2 * 0.125.
  assert np.mean([float(e["episode_return"]) for e in eps]) == pytest.approx(0.75, abs=0.08)
  steps = np.concatenate([e["steps"]["action"][:-1] != e["steps"]["policy_action"][:-1] for e in eps])
  assert steps.mean() == pytest.approx(0.125, abs=0.03)  # executed != chosen w.p. eps * (A - 1) / A
  ep = eps[0]["steps"]
  assert len(ep["action"]) == 5 + 2 and ep["is_terminal"][-1] and ep["discount"][-2] == 0.0
  # epsilon = 0: the intermediate actions are all 0, only the decision depends on the context.
  zero = next(G.run_episodes(1, epsilon=0.0, seed=3, memory_length=5))["steps"]
  assert list(zero["action"][:5]) == [0] * 5
  with pytest.raises(ConfigError):
    M.make_environment(memory_length=1)
  with pytest.raises(ConfigError):
    next(G.run_episodes(1, epsilon=1.5, seed=0))


def test_generated_dataset_round_trips_into_sequences(tmp_path):
  path = G.generate_dataset(tmp_path / "mem", epsilon=0.1, seed=2, episodes=12, memory_length=4)
  meta = read_metadata(path)
  assert meta["task"] == "memory_chain" and meta["epsilon"] == 0.1 and meta["num_actions"] == 2
  assert meta["episodes"] == 12 and meta["memory_length"] == 4
  store = S.load_sequences(str(path), n_step=5, discount=0.99)
  expected = list(G.run_episodes(12, epsilon=0.1, seed=2, memory_length=4))  # same seed, same episodes
  b = store.materialize()
  assert len(store) == 12 and store.sequence_length == 6 and store.num_actions == 2
  for i, ep in enumerate(expected):
    np.testing.assert_array_equal(b.observation[i], ep["steps"]["observation"])
    np.testing.assert_array_equal(b.action[i, :5], ep["steps"]["action"][:5])
  # Only the decision (step 4) is rewarded: the 5-step return of step 0 reaches it, gamma^4 r_4.
  np.testing.assert_allclose(b.n_step_return[:, 0], 0.99**4 * b.reward[:, 4], rtol=1e-6)
  np.testing.assert_allclose(b.return_to_go[:, 0], 0.99**4 * b.reward[:, 4], rtol=1e-6)
  np.testing.assert_array_equal(b.n_step_discount[:, 0], 0.0)  # the episode ends inside the backup
  stream = S.sequence_iterator(
    str(path), 3, config=S.SequenceConfig(pad_to=6, n_step=5, discount=0.99), shuffle_buffer=4, seed=0
  )
  batch = next(stream)
  assert batch.observation.shape == (3, 6, 3) and batch.mask.sum() == 3 * 5
  with pytest.raises(DatasetError, match="already exists"):
    G.generate_dataset(path, epsilon=0.1, seed=2, episodes=12, memory_length=4)
  cached = G.ensure_dataset(0.1, 2, episodes=12, memory_length=4, root=tmp_path / "cache")
  assert cached.name == "seed2" and read_metadata(cached)["mean_return"] == meta["mean_return"]
  assert G.ensure_dataset(0.1, 2, episodes=12, memory_length=4, root=tmp_path / "cache") == cached
