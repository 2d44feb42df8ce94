"""Sequence batches from hand-built episodes: padding, masks, previous inputs, chunks, n-step targets."""

import jax
import numpy as np
import pytest

from rbve.datasets import sequences as S
from rbve.errors import ConfigError, DatasetError


def episode(rewards, terminal=True, actions=None, obs_dim=2, dtype=np.float32):
  """An RLDS episode with len(rewards) transitions; observation s_t = [10 t, 10 t + 1]."""
  t = len(rewards)
  obs = (10 * np.arange(t + 1)[:, None] + np.arange(obs_dim)[None, :]).astype(dtype)
  action = np.asarray(list(actions if actions is not None else np.arange(t) % 3) + [0], np.int64)
  discount = np.ones(t + 1, np.float32)
  if terminal:
    discount[t - 1 :] = 0.0
  return {
    "steps": {
      "observation": obs,
      "action": action,
      "reward": np.asarray(list(rewards) + [0.0], np.float32),
      "discount": discount,
      "is_first": np.arange(t + 1) == 0,
      "is_last": np.arange(t + 1) == t,
      "is_terminal": (np.arange(t + 1) == t) & terminal,
    }
  }


def test_whole_episodes_padding_masks_previous_inputs_and_n_step_by_hand():
  store = S.load_sequences([episode([1.0, 2.0, 3.0]), episode([5.0, 7.0], terminal=False)], n_step=2, discount=0.5)
  b = store.materialize()
  assert len(store) == 2 and store.sequence_length == 4  # padded to the longest episode (4 steps)
  np.testing.assert_array_equal(b.observation[:, :, 0], [[0, 10, 20, 30], [0, 10, 20, 0]])
  np.testing.assert_array_equal(b.valid, [[1, 1, 1, 1], [1, 1, 1, 0]])
  np.testing.assert_array_equal(b.mask, [[1, 1, 1, 0], [1, 1, 0, 0]])  # final observation: no transition
  np.testing.assert_array_equal(b.is_first, [[1, 0, 0, 0], [1, 0, 0, 0]])
  np.testing.assert_array_equal(b.action, [[0, 1, 2, 0], [0, 1, 0, 0]])
  np.testing.assert_array_equal(b.prev_action, [[0, 0, 1, 2], [0, 0, 1, 0]])
  np.testing.assert_array_equal(b.prev_reward, [[0, 1, 2, 3], [0, 5, 7, 0]])
  # G_t = r_t + 0.5 G_{t+1}: 3, 2 + 1.5, 1 + 1.75; 7, 5 + 3.5.
  np.testing.assert_allclose(b.return_to_go, [[2.75, 3.5, 3.0, 0.0], [8.5, 7.0, 0.0, 0.0]])
  np.testing.assert_allclose(b.episode_return[:, 0], [6.0, 12.0])
  # n = 2: R_0 = 1 + 0.5 * 2; R_1 = 2 + 0.5 * 3; R_2 = 3 (one step left).
  np.testing.assert_allclose(b.n_step_return, [[2.0, 3.5, 3.0, 0.0], [8.5, 7.0, 0.0, 0.0]])
  # Terminal episode: Gamma_1 and Gamma_2 cross the terminal step -> 0. Truncated episode: bootstrap
  # from the final observation s_2 with gamma^2 and gamma^1.
  np.testing.assert_allclose(b.n_step_discount, [[0.25, 0.0, 0.0, 0.0], [0.25, 0.5, 0.0, 0.0]])
  np.testing.assert_array_equal(b.bootstrap_index[b.mask > 0], [2, 3, 3, 2, 2])
  # The truncated episode's final action is RLDS padding: its two transitions bootstrap (Gamma > 0) on
  # it, so a SARSA target has no dataset action there. The terminal episode never bootstraps on s_3.
  np.testing.assert_array_equal(b.bootstrap_action_valid, [[1, 1, 1, 1], [0, 0, 1, 1]])


def test_chunks_with_burn_in_train_every_transition_once():
  ep = episode([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])  # 6 transitions, 7 steps
  store = S.load_sequences([ep], sequence_length=4, burn_in=1, n_step=2, discount=0.5)
  b = store.materialize()
  # period = L - 1 - burn_in = 2: chunks start at steps 0, 2, 4.
  np.testing.assert_array_equal(b.observation[:, :, 0], [[0, 10, 20, 30], [20, 30, 40, 50], [40, 50, 60, 0]])
  # The chunk at s_0 needs no burn-in; later chunks mask their first step; last steps have no successor.
  np.testing.assert_array_equal(b.mask, [[1, 1, 1, 0], [0, 1, 1, 0], [0, 1, 0, 0]])
  trained = b.observation[:, :, 0][b.mask > 0] // 10
  np.testing.assert_array_equal(np.sort(trained), np.arange(6))
  np.testing.assert_array_equal(b.is_first, [[1, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]])
  np.testing.assert_array_equal(b.prev_action[1], [1, 2, 0, 1])  # from the episode, not the chunk
  # Backups are truncated at the chunk end: step 2 in chunk 0 has one step left (R = r_2, gamma^1).
  np.testing.assert_allclose(b.n_step_return[0, :3], [2.0, 3.5, 3.0])
  np.testing.assert_allclose(b.n_step_discount[0, :3], [0.25, 0.25, 0.5])
  # Chunk 2 ends the episode: step 5 is the last transition before the terminal step.
  np.testing.assert_allclose([b.n_step_return[2, 1], b.n_step_discount[2, 1]], [6.0, 0.0])
  # return_to_go runs to the episode end, not the chunk end: G_4 = 5 + 0.5 * 6.
  np.testing.assert_allclose(b.return_to_go[2, 0], 8.0)
  assert store.num_transitions == 6


def test_chunk_period_overlap_and_short_episode():
  b = S.load_sequences([episode([1.0] * 5)], sequence_length=3, period=1).materialize()
  assert b.mask.shape == (5, 3)  # starts 0..4, each trains its first two steps where they exist
  np.testing.assert_array_equal(b.mask.sum(1), [2, 2, 2, 2, 1])
  short = S.load_sequences([episode([1.0])], sequence_length=6).materialize()
  np.testing.assert_array_equal(short.valid, [[1, 1, 0, 0, 0, 0]])
  np.testing.assert_array_equal(short.mask, [[1, 0, 0, 0, 0, 0]])


def test_dataset_previous_inputs_override_the_shift():
  ep = episode([1.0, 2.0])
  ep["steps"]["prev_action"] = np.asarray([7, 8, 9])
  ep["steps"]["prev_reward"] = np.asarray([0.5, 0.25, 0.125], np.float32)
  b = S.load_sequences([ep]).materialize()
  np.testing.assert_array_equal(b.prev_action[0], [7, 8, 9])
  np.testing.assert_allclose(b.prev_reward[0], [0.5, 0.25, 0.125])


def test_n_step_components_long_n_and_discount_products():
  reward = np.asarray([[1.0, 1.0, 1.0, 0.0]], np.float32)
  discount = np.asarray([[1.0, 0.5, 1.0, 0.0]], np.float32)
  ret, gam, idx = S.n_step_components(reward, discount, np.asarray([3]), n=10, gamma=0.9)
  # R_0 = 1 + 0.9 * 1 + 0.9^2 * 0.5 * 1; Gamma_0 = 0.9^3 * 0.5.
  np.testing.assert_allclose(ret[0], [1 + 0.9 + 0.405, 1 + 0.45, 1.0, 0.0], rtol=1e-6)
  np.testing.assert_allclose(gam[0], [0.9**3 * 0.5, 0.9**2 * 0.5, 0.9, 0.0], rtol=1e-6)
  np.testing.assert_array_equal(idx[0], [3, 3, 3, 3])


def test_device_store_sample_matches_gather_under_jit():
  eps = [episode([1.0] * k, dtype=np.uint8) for k in (2, 3, 4)]
  store = S.load_sequences(eps, discount=0.9)
  assert store.frames.dtype == np.uint8 and store.frames.shape == (1 + 3 + 4 + 5, 2)
  dev = S.device_sequence_store(store)
  key = jax.random.PRNGKey(3)
  batch = jax.jit(lambda k: dev.sample(k, 5))(key)
  rows = np.asarray(jax.random.randint(key, (5,), 0, len(store)))
  expected = store.gather(rows)
  for name, got, want in zip(S.Sequences._fields, batch, expected):
    np.testing.assert_array_equal(np.asarray(got), want, err_msg=name)
  assert batch.observation.dtype == np.uint8 and batch.observation.shape == (5, 5, 2)
  keys = jax.random.split(key, 2)
  vb = jax.vmap(lambda k: dev.sample(k, 3))(keys)
  assert vb.action.shape == (2, 3, 5)


def test_streaming_iterator_yields_every_row_once_per_pass_in_seeded_order():
  eps = [episode([1.0] * (i + 1)) for i in range(5)]  # episode i returns i + 1

  def source(epoch):
    assert epoch == 0
    return iter(eps)

  config = S.SequenceConfig(pad_to=6, n_step=2, discount=0.5)
  batches = list(S.sequence_iterator(source, 1, config=config, shuffle_buffer=3, seed=1, repeat=False))
  assert len(batches) == 5 and batches[0].observation.shape == (1, 6, 2)
  returns = sorted(float(b.episode_return[0, 0]) for b in batches)
  assert returns == [1.0, 2.0, 3.0, 4.0, 5.0]
  stored = S.load_sequences(eps, pad_to=6, n_step=2, discount=0.5).materialize()
  for b in batches:
    i = int(b.episode_return[0, 0]) - 1
    for name, got, want in zip(S.Sequences._fields, b, stored):
      np.testing.assert_array_equal(got[0], want[i], err_msg=name)
  again = list(S.sequence_iterator(source, 1, config=config, shuffle_buffer=3, seed=1, repeat=False))
  assert [float(b.episode_return[0, 0]) for b in again] == [float(b.episode_return[0, 0]) for b in batches]
  repeated = S.sequence_iterator(lambda e: iter(eps), 4, config=config, shuffle_buffer=2, prefetch=0)
  assert [next(repeated).action.shape for _ in range(3)] == [(4, 6)] * 3  # passes over the data repeat


def test_bad_inputs_raise_clear_errors():
  with pytest.raises(DatasetError, match="pad_to=3"):
    S.load_sequences([episode([1.0, 2.0, 3.0])], pad_to=3)
  with pytest.raises(ConfigError, match="burn_in"):
    S.SequenceConfig(sequence_length=4, burn_in=3)
  with pytest.raises(ConfigError, match="pad_to"):
    S.sequence_iterator(lambda e: [], 2)
  bad = episode([1.0, 2.0])
  bad["steps"]["is_last"] = np.zeros(3, bool)
  with pytest.raises(DatasetError, match="is_last"):
    S.load_sequences([bad])
  with pytest.raises(DatasetError, match="num_actions=2"):
    S.load_sequences([episode([1.0, 1.0, 1.0])], num_actions=2)
