"""Reading RLDS from disk: round trips, TFDS names, subsampling, and one clear error per bad input."""

from pathlib import Path

import numpy as np
import pytest

from rbve.datasets import load_store, load_transitions, read_episodes, read_metadata  # noqa: E402
from rbve.datasets import testing as helpers_rlds
from rbve.errors import DatasetError  # noqa: E402


@pytest.fixture(scope="module")
def standard_path(tmp_path_factory):
  return helpers_rlds.write_standard(tmp_path_factory.mktemp("std") / "ds")


def test_load_transitions_from_disk_matches_hand_values(standard_path):
  t = load_transitions(standard_path, discount=0.9, n_step=2)
  np.testing.assert_allclose(t.observation[:, 0], [0, 1, 2, 3, 100, 101, 102, 200])
  np.testing.assert_allclose(t.reward, [2.8, 4.7, 6.6, 4, 28, 47, 30, 5], rtol=1e-6)
  np.testing.assert_allclose(t.discount, [0.81, 0.81, 0, 0, 0.81, 0.81, 0.9, 0], rtol=1e-6)
  np.testing.assert_array_equal(t.next_action, [2, 0, 0, 0, 2, 2, 2, 0])
  np.testing.assert_allclose(t.episode_return, [10] * 4 + [60] * 3 + [5])


def test_store_keeps_metadata_and_episode_fields(standard_path):
  store = load_store(standard_path)
  assert store.metadata["task"] == "hand" and store.num_actions == 3
  np.testing.assert_array_equal(store.episode_fields["episode_id"], [0, 1, 2])
  np.testing.assert_array_equal(store.episode_index, [0, 0, 0, 0, 1, 1, 1, 2])
  assert read_metadata(standard_path) == {"task": "hand", "num_actions": 3, "episodes": 3}


def test_round_trip_is_exact_for_images_extras_and_episode_fields(tmp_path):
  import tensorflow_datasets as tfds

  rng = np.random.default_rng(0)
  eps = []
  for e, length in enumerate([5, 1, 3]):
    obs = rng.integers(0, 256, size=(length + 1, 6, 5, 1), dtype=np.uint8)
    ep = helpers_rlds.make_episode(
      rng.normal(size=length).astype(np.float32).tolist(),
      terminal=e != 1,
      observations=obs,
      obs_dtype=np.uint8,
      actions=rng.integers(0, 18, length),
      step_extras={"executed_action": rng.integers(0, 18, length + 1)},
      checkpoint_id=np.int64(40 + e),
      episode_return=np.float32(e),
    )
    eps.append(ep)
  path = helpers_rlds.write_episodes(
    tmp_path / "img", eps, observation=tfds.features.Image(shape=(6, 5, 1), encoding_format="png")
  )
  got = read_episodes(path)
  assert got.num_episodes == 3 and got.lengths.tolist() == [6, 2, 4]
  for e, ep in enumerate(eps):
    back = got.episode(e)
    assert set(back["steps"]) == set(ep["steps"])
    for k, v in ep["steps"].items():
      assert back["steps"][k].dtype == v.dtype, k
      np.testing.assert_array_equal(back["steps"][k], v, err_msg=k)
    assert back["checkpoint_id"] == 40 + e and back["checkpoint_id"].dtype == np.int64
  store = load_store(path, frame_stack=4)
  assert store.observation_spec == ((6, 5, 4), np.uint8)
  np.testing.assert_array_equal(
    store.step_extras["executed_action"], np.concatenate([ep["steps"]["executed_action"][:-1] for ep in eps])
  )
  np.testing.assert_array_equal(store.episode_fields["checkpoint_id"], [40, 41, 42])


def test_registered_name_with_data_dir(tmp_path):
  helpers_rlds.write_episodes(
    tmp_path / "my_rlds" / "default" / "1.0.0", helpers_rlds.standard_episodes(), name="my_rlds"
  )
  t = load_transitions("my_rlds/default", data_dir=tmp_path, discount=0.9)
  assert len(t) == 8
  np.testing.assert_allclose(t.return_to_go[-1], 5.0)


def test_episode_subsampling_is_seeded(tmp_path):
  path = helpers_rlds.write_episodes(tmp_path / "r", helpers_rlds.random_episodes(20, seed=1))
  a = read_episodes(path, fraction=0.25, seed=7)
  b = read_episodes(path, fraction=0.25, seed=7)
  c = read_episodes(path, fraction=0.25, seed=8)
  assert a.num_episodes == 5
  np.testing.assert_array_equal(a.episode_ids, b.episode_ids)
  assert not np.array_equal(a.episode_ids, c.episode_ids)
  full = read_episodes(path)
  for e, i in enumerate(a.episode_ids):  # the chosen episodes are read whole and unchanged
    np.testing.assert_array_equal(a.episode(e)["steps"]["observation"], full.episode(i)["steps"]["observation"])
  t = load_transitions(path, fraction=0.25, seed=7)
  assert len(t) == int(sum(a.lengths - 1))


# ------------------------------------------------------------------------------------------ bad input


def _broken(tmp_path, name, **changes):
  """The standard dataset with episode 1's steps changed by `changes` (field -> new array or None)."""
  eps = helpers_rlds.standard_episodes()
  drop = [k for k, v in changes.items() if v is None]
  for k, v in changes.items():
    if v is not None and k in eps[1]["steps"] or k == "observation":
      eps[1]["steps"][k] = v
  return helpers_rlds.write_episodes(tmp_path / name, eps, drop=drop)


def _error(source, **kwargs) -> str:
  with pytest.raises(DatasetError) as info:
    load_transitions(source, **kwargs)
  return str(info.value)


def test_missing_path(tmp_path):
  msg = _error(tmp_path / "nope")
  assert str(tmp_path / "nope") in msg and "does not exist" in msg


def test_missing_relative_path_object():
  assert "does not exist" in _error(Path("no_such_dir") / "nested")


def test_directory_without_dataset(tmp_path):
  (tmp_path / "empty").mkdir()
  assert "not a TFDS dataset directory" in _error(tmp_path / "empty")


def test_missing_reward_field(tmp_path):
  path = _broken(tmp_path, "noreward", reward=None)
  msg = _error(path)
  assert str(path) in msg and "'reward' is missing" in msg and "found" in msg and "Fix" in msg


def test_float_action(tmp_path):
  eps = helpers_rlds.standard_episodes()
  for ep in eps:
    ep["steps"]["action"] = ep["steps"]["action"].astype(np.float32)
  path = helpers_rlds.write_episodes(tmp_path / "float_action", eps, action=np.float32)
  msg = _error(path)
  assert "'action' has dtype float32" in msg and "expected an integer" in msg and str(path) in msg


def test_scalar_observation(tmp_path):
  eps = helpers_rlds.standard_episodes()
  for ep in eps:
    ep["steps"]["observation"] = ep["steps"]["observation"][:, 0]
  path = helpers_rlds.write_episodes(tmp_path / "rank0", eps, observation=np.float32)
  msg = _error(path)
  assert "'observation' has rank 0" in msg and "expected rank >= 1" in msg


def test_empty_episode(tmp_path):
  eps = helpers_rlds.standard_episodes()
  eps[1]["steps"] = {k: v[:0] for k, v in eps[1]["steps"].items()}
  path = helpers_rlds.write_episodes(tmp_path / "empty_ep", eps)
  msg = _error(path)
  assert f"{path}: episode 1 (0 steps)" in msg and "empty" in msg


def test_episode_without_is_last(tmp_path):
  path = _broken(tmp_path, "nolast", is_last=np.zeros(4, bool))
  msg = _error(path)
  assert "episode 1 (4 steps)" in msg and "expected exactly one is_last=True" in msg
  assert "found no step with is_last=True" in msg


def test_is_last_before_the_end(tmp_path):
  path = _broken(tmp_path, "early_last", is_last=np.array([False, True, False, True]))
  assert "is_last=True at steps [1, 3]" in _error(path)


def test_terminal_before_the_end(tmp_path):
  path = _broken(tmp_path, "early_terminal", is_terminal=np.array([False, True, False, False]))
  assert "is_terminal=True at step 1" in _error(path)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_reward(tmp_path, bad):
  path = _broken(tmp_path, f"reward_{bad}", reward=np.array([10, bad, 30, 0], np.float32))
  msg = _error(path)
  assert "episode 1" in msg and f"reward at step 1 is {bad}" in msg and "expected a finite value" in msg


def test_discount_out_of_range(tmp_path):
  path = _broken(tmp_path, "disc", discount=np.array([1, 2, 1, 0], np.float32))
  assert "discount at step 1 is 2.0; expected a value in [0.0, 1.0]" in _error(path)


def test_unknown_tfds_name(tmp_path):
  msg = _error("no_such_rlds_dataset_xyz", data_dir=tmp_path)
  assert "'no_such_rlds_dataset_xyz'" in msg and "no registered TFDS dataset" in msg


def test_registered_but_not_prepared(tmp_path):
  msg = _error("rlu_atari/Pong_run_1", data_dir=tmp_path)
  assert "rlu_atari/Pong_run_1" in msg and "not in data_dir" in msg
