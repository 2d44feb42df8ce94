"""The 'minari' loader on datasets written here by Minari's own DataCollector (gymnasium CartPole-v1)."""

import json

import numpy as np
import pytest

minari = pytest.importorskip("minari")
gym = pytest.importorskip("gymnasium")

from rbve.datasets import loaders, minari_loader  # noqa: E402
from rbve.datasets import options as options_lib  # noqa: E402
from rbve.errors import DatasetError  # noqa: E402

DATASET_ID = "cartpole/random-v0"
MAX_STEPS = 20  # random CartPole episodes often last longer: those end by truncation


@pytest.fixture(scope="module")
def store_root(tmp_path_factory):
  root = tmp_path_factory.mktemp("minari")
  with pytest.MonkeyPatch.context() as mp:
    mp.setenv("MINARI_DATASETS_PATH", str(root))  # before the collector is made
    env = minari.DataCollector(gym.make("CartPole-v1", max_episode_steps=MAX_STEPS))
    env.action_space.seed(0)
    for episode in range(8):
      env.reset(seed=episode)
      done = False
      while not done:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        done = terminated or truncated
    env.create_dataset(dataset_id=DATASET_ID, algorithm_name="random", eval_env="CartPole-v1")
    env.close()
    pendulum = minari.DataCollector(gym.make("Pendulum-v1", max_episode_steps=5))
    pendulum.reset(seed=0)
    for _ in range(5):
      pendulum.step(pendulum.action_space.sample())
    pendulum.create_dataset(dataset_id="pendulum/random-v0", algorithm_name="random")
  return root


@pytest.fixture()
def in_store(store_root, monkeypatch):
  monkeypatch.setenv("MINARI_DATASETS_PATH", str(store_root))
  return store_root


def _episodes(root):
  dataset = minari.MinariDataset(str(root / DATASET_ID / "data"))
  return list(dataset.iterate_episodes())


def test_transitions_follow_minari_episodes_with_terminal_and_truncated_ends(in_store):
  store = minari_loader.load_minari(DATASET_ID, discount=0.9)
  eps = _episodes(in_store)
  ends = {bool(e.terminations[-1]) for e in eps}
  assert ends == {True, False}  # both kinds of episode end are present
  assert len(store) == sum(len(e.actions) for e in eps) and store.num_actions == 2
  t = store.materialize()
  start = 0
  for i, e in enumerate(eps):
    n = len(e.actions)
    sl = slice(start, start + n)
    np.testing.assert_array_equal(t.observation[sl], e.observations[:-1])
    np.testing.assert_array_equal(t.next_observation[sl], e.observations[1:])
    np.testing.assert_array_equal(t.action[sl], e.actions)
    np.testing.assert_array_equal(t.reward[sl], e.rewards.astype(np.float32))
    np.testing.assert_allclose(t.episode_return[sl], e.rewards.sum())
    # gamma = 0.9 inside, 0 into a terminal state; a truncated end keeps 0.9 and has no next action.
    expected = np.full(n, 0.9, np.float32)
    if e.terminations[-1]:
      expected[-1] = 0.0
    np.testing.assert_array_equal(t.discount[sl], expected)
    np.testing.assert_array_equal(t.next_action[sl][:-1], e.actions[1:])
    assert bool(t.next_action_valid[start + n - 1]) == (not e.truncations[-1] or bool(e.terminations[-1]))
    # Return-to-go: r_t + 0.9 G_{t+1}, ending at the last reward.
    g = np.zeros(n + 1)
    for k in reversed(range(n)):
      g[k] = e.rewards[k] + 0.9 * g[k + 1]
    np.testing.assert_allclose(t.return_to_go[sl], g[:-1], rtol=1e-5)
    start += n
  spec = json.loads(store.metadata["eval_env_spec"])
  assert spec["id"] == "CartPole-v1" and minari_loader.eval_env_spec(store)["id"] == "CartPole-v1"
  assert store.metadata["minari_dataset_id"] == DATASET_ID


def test_a_path_reads_the_same_data_and_the_registered_loader_works(in_store):
  by_id = minari_loader.load_minari(DATASET_ID).materialize()
  for path in (in_store / DATASET_ID, in_store / DATASET_ID / "data"):
    by_path = minari_loader.load_minari(path).materialize()
    np.testing.assert_array_equal(by_path.observation, by_id.observation)
    np.testing.assert_array_equal(by_path.action, by_id.action)
  loader = loaders.get("minari")
  assert loaders.batches_of("minari") == "transitions"
  opts = options_lib.options_for("minari", n_step=3, frame_stack=2)
  store = loader.load(DATASET_ID, opts)
  assert store.observation_spec == loader.spec(DATASET_ID, opts)
  assert store.observation_spec.shape == (8,)
  half = options_lib.options_for("minari", fraction=0.5, seed=1)
  kept = loader.load(DATASET_ID, half)
  assert len(set(kept.episode_ids.tolist())) == 4
  assert kept.episode_ids.tolist() == loader.load(DATASET_ID, half).episode_ids.tolist()


def test_bad_input_gets_clear_errors(in_store, tmp_path):
  with pytest.raises(DatasetError, match="no such path and no dataset with this id.*cartpole/random-v0"):
    minari_loader.load_minari("cartpole/missing-v0")
  with pytest.raises(DatasetError, match="not a Minari dataset"):
    minari_loader.load_minari(tmp_path)
  from types import SimpleNamespace

  for space in (gym.spaces.MultiDiscrete([2, 3]), gym.spaces.Box(-1, 1, (2, 2)), gym.spaces.Discrete(3, start=1)):
    with pytest.raises(DatasetError, match="action space"):
      minari_loader._action_space(SimpleNamespace(action_space=space), "d")


def test_continuous_actions_are_kept_bit_for_bit(in_store):
  store = minari_loader.load_minari("pendulum/random-v0", discount=0.5)
  (episode,) = list(minari.load_dataset("pendulum/random-v0").iterate_episodes())
  assert store.num_actions == 0 and store.options["action_size"] == 1
  assert store.options["action_minimum"] == [-2.0] and store.options["action_maximum"] == [2.0]
  t = store.materialize()
  np.testing.assert_array_equal(t.action, episode.actions.astype(np.float32))
  np.testing.assert_array_equal(t.next_action[:-1], episode.actions[1:].astype(np.float32))
  np.testing.assert_array_equal(t.observation, episode.observations[:-1])
  # Five steps, then the time limit: a truncated end keeps its discount and has no next action.
  np.testing.assert_array_equal(t.discount, np.full(5, 0.5, np.float32))
  assert t.next_action_valid.tolist() == [True] * 4 + [False]


def test_gym_task_is_a_dm_env_with_terminal_and_time_limit_ends():
  from rbve import environments

  env = environments.make_environment("gym/CartPole-v1", seed=3, max_episode_steps=5)
  first = env.reset()
  assert first.first() and first.observation.dtype == np.float32
  assert env.action_spec().num_values == 2 and env.observation_spec().shape == (4,)
  steps = [env.step(1) for _ in range(5)]
  # Five steps pushing right keep the pole up; the time limit then ends the episode: a truncation.
  assert [s.last() for s in steps] == [False] * 4 + [True] and steps[-1].discount == 1.0
  assert env.step(0).first()  # the step after a last one resets
  again = environments.make_environment("gym/CartPole-v1", seed=3, max_episode_steps=5)
  np.testing.assert_array_equal(again.reset().observation, first.observation)  # seeded
  long = environments.make_environment("gym/CartPole-v1", seed=0)
  long.reset()
  ts = long.step(0)
  while not ts.last():
    ts = long.step(0)
  assert ts.discount == 0.0  # always left: the pole falls, a terminal end


def test_train_command_evaluates_in_the_environment_the_dataset_records(in_store, tmp_path):
  import argparse

  from rbve import cli
  from rbve.commands import train as train_cli

  parser = argparse.ArgumentParser()
  train_cli.add_arguments(parser)
  config = train_cli.config_from_args(
    parser.parse_args(["--agent", "DDQN", "--loader", "minari", "--dataset", DATASET_ID, "--task", "dataset"])
  )
  assert config.task == "gym/CartPole-v1" and config.loader == "minari"
  assert config.dataset == str(in_store / DATASET_ID / "data")  # the id resolved in the local store
  assert minari_loader.evaluation_task(in_store / DATASET_ID) == "gym/CartPole-v1"
  workdir = tmp_path / "run"
  assert (
    cli.main(
      [
        "train",
        "--agent",
        "DDQN",
        "--loader",
        "minari",
        "--dataset",
        DATASET_ID,
        "--task",
        "dataset",
        "--steps",
        "8",
        "--eval-every",
        "8",
        "--eval-episodes",
        "1",
        "--workdir",
        str(workdir),
        "--no-progress",
        "--no-tensorboard",
      ]
    )
    == 0
  )
  summary = json.loads((workdir / "experiment.json").read_text())
  assert summary["task"] == "gym/CartPole-v1" and summary["final_score"] >= 1.0


def _corrupted_copy(root, tmp_path, edit):
  import shutil

  import h5py

  copy = tmp_path / "copy"
  shutil.copytree(root / DATASET_ID, copy)
  with h5py.File(copy / "data" / "main_data.hdf5", "r+") as f:
    edit(f["episode_1"])
  return copy


def test_bad_data_gets_the_readers_errors(in_store, tmp_path):
  def nan_observation(group):
    obs = group["observations"][...]
    obs[2, 0] = np.nan
    group["observations"][...] = obs

  with pytest.raises(DatasetError, match=r"episode 1 \(\d+ steps\): observation at step 2 holds NaN"):
    minari_loader.load_minari(_corrupted_copy(in_store, tmp_path / "a", nan_observation))

  def early_end(group):
    term = group["terminations"][...]
    term[1] = True
    group["terminations"][...] = term

  with pytest.raises(DatasetError, match="episode 1: ends .* at step 1 of"):
    minari_loader.load_minari(_corrupted_copy(in_store, tmp_path / "b", early_end))

  def bad_action(group):
    actions = group["actions"][...]
    actions[0] = 5
    group["actions"][...] = actions

  with pytest.raises(DatasetError, match="action at step 0 is 5; expected an action in 0..1"):
    minari_loader.load_minari(_corrupted_copy(in_store, tmp_path / "c", bad_action))
