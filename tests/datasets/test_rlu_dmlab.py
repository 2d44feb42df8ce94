"""The rlu_dmlab loader on files written with write_rlds in the TFDS rlu_dmlab schema."""

import numpy as np
import pytest

from rbve.datasets import rlu_dmlab as D
from rbve.errors import ConfigError, DatasetError

SOURCE = "rlu_dmlab_seekavoid_arena01/training_0"


def test_names_match_the_tfds_builders():
  assert D.dataset_name("seekavoid_arena_01", 1) == "rlu_dmlab_seekavoid_arena01/training_1"
  assert D.dataset_name("rlu_dmlab_rooms_watermaze") == "rlu_dmlab_rooms_watermaze/training_0"
  assert D.snapshot_dataset(1, 0.25) == "snapshot_1_eps_0.25"
  assert D.level("seekavoid_arena01").episode_length == 301
  assert D.level("rooms_select_nonmatching_object").episode_length == 181
  with pytest.raises(ConfigError, match="snapshot"):
    D.snapshot_dataset(0, 0.1)  # the paper's table 3 lists it, TFDS does not publish it
  with pytest.raises(ConfigError, match="no dataset"):
    D.dataset_name("rooms_watermaze", "snapshot_0_eps_0.0")
  with pytest.raises(ConfigError, match="unknown DeepMind Lab level"):
    D.level("lasertag")
  # The TFDS catalogue, when this tensorflow_datasets ships it, agrees on configs and lengths.
  seekavoid = pytest.importorskip(
    "tensorflow_datasets.rl_unplugged.rlu_dmlab_seekavoid_arena01.rlu_dmlab_seekavoid_arena01"
  )
  configs = [c.name for c in seekavoid.RluDmlabSeekavoidArena01.BUILDER_CONFIGS]
  assert configs == list(D.TRAINING) + [c for c in D.SNAPSHOTS if c in configs] and len(configs) == 9
  assert {c.episode_length for c in seekavoid.RluDmlabSeekavoidArena01.BUILDER_CONFIGS} == {301}
  assert str(seekavoid.RluDmlabSeekavoidArena01.VERSION) == D.TFDS_VERSION


@pytest.fixture(scope="module")
def written(tmp_path_factory):
  data_dir = tmp_path_factory.mktemp("tfds")
  episodes = [D.synthetic_episode(n, seed=i, episode_id=10 + i) for i, n in enumerate((6, 9, 4))]
  D.write_rlu_dmlab_schema(data_dir, SOURCE, episodes)
  return data_dir, episodes


def test_loader_reads_pixels_previous_inputs_and_pads_to_the_level_length(written):
  data_dir, episodes = written
  assert D.locate(SOURCE, data_dir)[1] == "1.2.0"
  store = D.load_rlu_dmlab(SOURCE, data_dir=data_dir, n_step=5, discount=0.997)
  assert len(store) == 3 and store.sequence_length == 301 and store.num_actions == 15
  assert store.observation_spec == ((72, 96, 3), np.dtype(np.uint8))
  b = store.materialize()
  for i, ep in enumerate(episodes):
    steps, k = ep["steps"], len(ep["steps"]["action"])
    np.testing.assert_array_equal(b.observation[i, :k], steps["observation"]["pixels"])
    np.testing.assert_array_equal(b.observation[i, k:], 0)
    np.testing.assert_array_equal(b.prev_action[i, :k], steps["observation"]["last_action"])
    np.testing.assert_array_equal(b.prev_reward[i, :k], steps["observation"]["last_reward"])
    np.testing.assert_array_equal(b.action[i, : k - 1], steps["action"][: k - 1])
    np.testing.assert_array_equal(b.mask[i], np.arange(301) < k - 1)
    # Time-limit ends: discount 1 through the episode, so the last transition bootstraps from s_T.
    assert b.n_step_discount[i, k - 2] == pytest.approx(0.997)
    assert b.bootstrap_index[i, k - 2] == k - 1
    assert b.episode_return[i, 0] == pytest.approx(steps["reward"][:-1].sum())
  shifted = D.load_rlu_dmlab(SOURCE, data_dir=data_dir, previous_inputs="shift").materialize()
  np.testing.assert_array_equal(shifted.prev_action, b.prev_action)  # the schema's last_* are the shift


def test_chunks_and_streaming_from_the_written_files(written):
  data_dir, episodes = written
  store = D.load_rlu_dmlab(SOURCE, data_dir=data_dir, sequence_length=5, burn_in=1, max_episodes=2)
  assert store.sequence_length == 5 and store.num_transitions == 5 + 8
  it = D.rlu_dmlab_iterator(SOURCE, 2, data_dir=data_dir, shuffle_buffer=4, seed=0, repeat=False)
  batch = next(it)
  assert batch.observation.shape == (2, 301, 72, 96, 3) and batch.observation.dtype == np.uint8
  assert {int(x) for x in batch.mask.sum(1)} <= {5, 8, 3}


def test_missing_and_wrong_datasets_raise_dataset_errors(written, tmp_path):
  data_dir, _ = written
  with pytest.raises(DatasetError, match="not in data_dir"):
    D.load_rlu_dmlab("rlu_dmlab_rooms_watermaze/training_1", data_dir=tmp_path)
  from rbve.datasets.rlds_writer import write_rlds

  flat = tmp_path / "rlu_dmlab_seekavoid_arena01" / "training_2" / "1.2.0"
  write_rlds(
    flat,
    [
      {
        "steps": {
          "observation": np.zeros((2, 3), np.float32),
          "action": np.zeros(2, np.int64),
          "reward": np.zeros(2, np.float32),
          "discount": np.ones(2, np.float32),
          "is_first": np.asarray([True, False]),
          "is_last": np.asarray([False, True]),
          "is_terminal": np.zeros(2, bool),
        }
      }
    ],
    observation=((3,), np.float32),
  )
  with pytest.raises(DatasetError, match="pixels"):
    D.load_rlu_dmlab("rlu_dmlab_seekavoid_arena01/training_2", data_dir=tmp_path)
