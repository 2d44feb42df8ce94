"""The generic RLDS reader on dict observations: `rbve dataset stats` on rlu_dmlab data, the store's
flattening in the fixed key order (rbve.environments.observation_keys)."""

import numpy as np
import pytest

from rbve.datasets import rlu_dmlab as D
from rbve.datasets.rlds_writer import write_rlds
from rbve.datasets.stats import dataset_stats
from rbve.datasets.store import load_store
from rbve.environments.observation_keys import flatten_observation, observation_keys
from rbve.errors import DatasetError


def test_stats_reads_an_rlu_dmlab_dataset_and_the_store_refuses_its_pixels_clearly(tmp_path):
  episodes = [D.synthetic_episode(n, seed=i, episode_id=i) for i, n in enumerate((6, 9))]
  path = D.write_rlu_dmlab_schema(tmp_path, "rlu_dmlab_seekavoid_arena01/training_0", episodes)
  stats = dataset_stats(str(path))
  assert stats["episodes"] == 2 and stats["transitions"] == 5 + 8
  expected = sorted(float(ep["steps"]["reward"][:-1].sum()) for ep in episodes)
  assert [stats["return"]["min"], stats["return"]["max"]] == pytest.approx(expected)
  with pytest.raises(DatasetError, match="'pixels' has per-step shape"):
    load_store(str(path))


def test_key_order_is_sorted_and_nested_dicts_flatten_depth_first():
  obs = {
    "velocity": np.array([[1.0, 2.0]]),
    "position": np.array([[3.0, 4.0, 5.0]]),
    "arm": {"z": np.array([6.0]), "b": np.array([[7.0, 8.0]])},
  }
  assert observation_keys(obs) == ["arm/b", "arm/z", "position", "velocity"]
  np.testing.assert_array_equal(flatten_observation(obs), [[7.0, 8.0, 6.0, 3.0, 4.0, 5.0, 1.0, 2.0]])


def test_store_flattens_a_vector_dict_observation(tmp_path):
  n = 4
  steps = {
    "observation": {
      "velocity": np.arange(n * 2, dtype=np.float32).reshape(n, 2),
      "position": 100 + np.arange(n, dtype=np.float32),
    },
    "action": np.array([1, 0, 2, 0]),
    "reward": np.array([1.0, 2.0, 3.0, 0.0], np.float32),
    "discount": np.ones(n, np.float32),
    "is_first": np.arange(n) == 0,
    "is_last": np.arange(n) == n - 1,
    "is_terminal": np.zeros(n, bool),
  }
  observation = {"velocity": ((2,), np.float32), "position": np.float32}
  import tensorflow_datasets as tfds

  from rbve.datasets.rlds_writer import feature_of

  path = write_rlds(
    tmp_path / "d",
    [{"steps": steps}],
    observation=tfds.features.FeaturesDict({k: feature_of(v) for k, v in observation.items()}),
  )
  store = load_store(str(path))
  t = store.materialize()
  # position (scalar) first, then velocity's two entries: [100 + t, 2t, 2t + 1]
  np.testing.assert_array_equal(t.observation, [[100, 0, 1], [101, 2, 3], [102, 4, 5]])
  np.testing.assert_array_equal(t.next_observation[-1], [103, 6, 7])
  stats = dataset_stats(str(path))
  assert stats["transitions"] == 3 and stats["action_binning"] is None  # discrete actions: no binning
  from rbve.datasets.iterators import stream_spec, streaming_iterator
  from rbve.datasets.rlds_reader import open_source

  assert stream_spec(open_source(str(path)), 2) == ((6,), np.dtype(np.float32))
  batches = list(streaming_iterator(str(path), 2, repeat=False, drop_remainder=False, shuffle_buffer=4))
  streamed = np.concatenate([b.observation for b in batches])
  np.testing.assert_array_equal(streamed[np.argsort(streamed[:, 0])], t.observation)
