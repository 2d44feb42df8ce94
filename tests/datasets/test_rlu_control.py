"""The rlu_control loader on files of the exact TFDS rlu_control_suite schema (prepared by TFDS' own builder
with synthetic episodes) and on datasets `rbve dataset control` writes from dm-control."""

import importlib.resources
import json
import os
import sys

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "disable")  # no display here; nothing is rendered
sys.modules.setdefault("importlib_resources", importlib.resources)  # TFDS' builder modules import it

from rbve.datasets import rlu_control as RC  # noqa: E402
from rbve.datasets.rlds_reader import tfds_module  # noqa: E402
from rbve.errors import DatasetError  # noqa: E402

tfds = tfds_module()
R = pytest.importorskip("tensorflow_datasets.rl_unplugged.rlu_control_suite.rlu_control_suite")
LENGTHS = (6, 9, 5, 7)  # steps per episode (transitions + 1); episode 2 ends in a terminal state
TERMINAL = 2


def synthetic(e: int, n: int) -> dict:
  """An episode as TFDS' realignment leaves it (terminal: discount 0 on the last two steps, last reward 0)."""
  rng = np.random.default_rng(e)
  discount = np.ones(n, np.float32)
  if e == TERMINAL:
    discount[-2:] = 0.0
  reward = rng.random(n).astype(np.float32)
  reward[-1] = 0.0
  return {
    "steps": {
      "observation": {
        "velocity": rng.standard_normal((n, 2)).astype(np.float32),
        "position": rng.standard_normal((n, 3)).astype(np.float32),
      },
      "action": rng.uniform(-1, 1, (n, 1)).astype(np.float32),
      "reward": reward,
      "discount": discount,
      "is_first": np.arange(n) == 0,
      "is_last": np.arange(n) == n - 1,
      "is_terminal": (np.arange(n) == n - 1) & (e == TERMINAL),
    },
    "episode_id": np.int64(100 + e),
    "timestamp": np.int64(e),
  }


EPISODES = [synthetic(e, n) for e, n in enumerate(LENGTHS)]


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
  """<data_dir>/rlu_control_suite/cartpole_swingup/1.0.0 written by TFDS' own builder."""
  data_dir = tmp_path_factory.mktemp("tfds")
  mp = pytest.MonkeyPatch()
  mp.setattr(
    R.RluControlSuite,
    "_split_generators",
    lambda self, dl_manager: {"train": ((f"e{i}", ep) for i, ep in enumerate(EPISODES))},
  )
  builder = tfds.builder("rlu_control_suite/cartpole_swingup", data_dir=str(data_dir))
  builder.download_and_prepare(
    download_config=tfds.download.DownloadConfig(
      try_download_gcs=False, download_mode=tfds.download.GenerateMode.REUSE_CACHE_IF_EXISTS
    )
  )
  mp.undo()
  return data_dir, builder


def _episode_of(store, i):
  return EPISODES[int(store.episode_fields["episode_id"][store.episode_index[i]]) - 100]


def _bits(x):
  return np.asarray(x, np.float32).view(np.uint32)


def test_loader_reads_the_tfds_schema_flat_observations_and_exact_float_actions(prepared):
  data_dir, _ = prepared
  store = RC.load_rlu_control("cartpole_swingup", data_dir=data_dir, discount=0.9, n_step=2)
  assert len(store) == sum(LENGTHS) - len(LENGTHS)
  assert store.options["observation_keys"] == ["position", "velocity"] and store.options["action_size"] == 1
  t = store.materialize()
  assert t.observation.shape == (len(store), 5) and t.action.shape == (len(store), 1)
  assert t.action.dtype == np.float32
  for i in range(len(store)):
    ep, s = _episode_of(store, i), int(store.step_index[i])
    steps, last = ep["steps"], len(ep["steps"]["reward"]) - 1
    obs = steps["observation"]
    np.testing.assert_array_equal(t.observation[i], np.concatenate([obs["position"][s], obs["velocity"][s]]))
    np.testing.assert_array_equal(_bits(t.action[i]), _bits(steps["action"][s]))
    m = min(2, last - s)
    np.testing.assert_array_equal(_bits(t.next_action[i]), _bits(steps["action"][s + m]))
    r, d = steps["reward"].astype(np.float64), steps["discount"].astype(np.float64)
    expected = r[s] + (0.9 * d[s] * r[s + 1] if m == 2 else 0.0)
    assert t.reward[i] == pytest.approx(expected, rel=1e-6)
  ends = store.step_index == np.asarray([len(_episode_of(store, i)["steps"]["reward"]) - 2 for i in range(len(store))])
  terminal = store.episode_fields["episode_id"][store.episode_index] == 100 + TERMINAL
  np.testing.assert_array_equal(t.discount[ends & terminal], 0.0)  # no bootstrap after the terminal step
  assert (t.discount[ends & ~terminal] > 0).all() and t.next_action_valid[ends & terminal].all()
  assert not t.next_action_valid[ends & ~terminal].any()  # a truncated end's a' is padding


def test_names_directories_fractions_and_spec(prepared):
  data_dir, builder = prepared
  by_name = RC.load_rlu_control("rlu_control_suite/cartpole_swingup", data_dir=data_dir)
  by_dir = RC.load_rlu_control(builder.data_dir)
  np.testing.assert_array_equal(by_name.materialize().observation, by_dir.materialize().observation)
  half = RC.load_rlu_control(builder.data_dir, fraction=0.5, seed=3)
  assert len(np.unique(half.episode_index)) == 2
  some = RC.load_rlu_control(builder.data_dir, fraction=0.5, subsample="transitions", seed=3)
  assert 0 < len(some) < len(by_dir)
  key = lambda s: set(zip(s.episode_fields["episode_id"][s.episode_index].tolist(), s.step_index.tolist()))
  assert key(some) <= key(by_dir)
  assert RC.observation_spec(builder.data_dir, frame_stack=2) == ((10,), np.dtype(np.float32))
  with pytest.raises(DatasetError, match="no registered TFDS dataset|not in data_dir|cannot"):
    RC.load_rlu_control("walker_walk", data_dir=data_dir)


def test_stream_one_pass_equals_the_store(prepared):
  _, builder = prepared
  store = RC.load_rlu_control(builder.data_dir, n_step=3)
  stream = RC.stream_rlu_control(builder.data_dir, 4, n_step=3, repeat=False, drop_remainder=False, shuffle_buffer=8)
  batches = list(stream)
  got = {
    k: np.concatenate([getattr(b, k) for b in batches])
    for k in ("observation", "action", "next_action", "reward", "return_to_go")
  }
  want = store.materialize()
  assert len(got["action"]) == len(store)
  order = lambda obs: np.lexsort(obs.T)
  for k in got:
    np.testing.assert_array_equal(
      np.asarray(got[k])[order(got["observation"])], np.asarray(getattr(want, k))[order(want.observation)]
    )


def test_written_features_are_tfds_own(prepared, tmp_path):
  _, builder = prepared
  from rbve.datasets.rlds_writer import write_rlds

  path = write_rlds(
    tmp_path / "w", EPISODES[:1], name="rlu_control_suite", **RC.rlu_control_features({"position": 3, "velocity": 2}, 1)
  )
  assert _features(path) == _features(builder.data_dir)


def _features(path):
  """The features as a dataset's directory declares them (features.json, read back by tfds)."""
  return tfds.builder_from_directory(str(path)).info.features.to_json()


def test_rbve_dataset_control_writes_what_the_loader_and_stats_read(prepared, tmp_path, capsys):
  pytest.importorskip("dm_control")
  from rbve import cli
  from rbve.environments.control_envs import ControlEnvironment

  out = tmp_path / "cartpole"
  args = [
    "dataset",
    "control",
    "--domain",
    "cartpole",
    "--task",
    "swingup",
    "--episodes",
    "2",
    "--epsilon",
    "0.25",
    "--gaussian-std",
    "0.1",
    "--seed",
    "5",
    "--episode-steps",
    "40",
    "--out",
    str(out),
    "--no-progress",
  ]
  assert cli.main(args) == 0
  capsys.readouterr()
  assert cli.main(["dataset", "stats", str(out), "--json"]) == 0
  stats = json.loads(capsys.readouterr().out)
  assert stats["episodes"] == 2 and stats["transitions"] == 80 and stats["truncated_episodes"] == 2
  assert _features(out) == _features(prepared[1].data_dir)
  store = RC.load_rlu_control(out)
  t = store.materialize()
  # replaying the stored actions in a fresh environment of the same seed gives the stored episodes
  env = ControlEnvironment("cartpole", "swingup", seed=5, episode_steps=40)
  for e in range(2):
    rows = np.flatnonzero(store.episode_index == e)
    rows = rows[np.argsort(store.step_index[rows])]
    ts = env.reset()
    for i in rows:
      np.testing.assert_array_equal(ts.observation, t.observation[i])
      ts = env.step(t.action[i])
      np.testing.assert_array_equal(_bits(env.last_action), _bits(t.action[i]))  # executed == stored
      assert np.float32(ts.reward) == t.reward[i]
    np.testing.assert_array_equal(ts.observation, t.next_observation[rows[-1]])
  assert np.abs(t.action).max() <= 1.0 and len(np.unique(t.action)) > 70


def test_registered_as_loader_rlu_control(prepared):
  from rbve.datasets import loaders
  from rbve.datasets import options as options_lib

  _, builder = prepared
  read = loaders.get("rlu_control")
  assert loaders.batches_of("rlu_control") == "transitions" and "subsample" in options_lib.option_names("rlu_control")
  assert len(read.load(builder.data_dir, options_lib.options_for("rlu_control", n_step=2))) == sum(LENGTHS) - len(
    LENGTHS
  )
  assert read.spec(builder.data_dir, read.options()) == ((5,), np.dtype(np.float32))


def test_stats_reports_the_binning_error_of_float_actions(prepared):
  from rbve.datasets.stats import dataset_stats, format_stats

  _, builder = prepared
  stats = dataset_stats(builder.data_dir)
  binning = stats["action_binning"]
  actions = np.concatenate([ep["steps"]["action"][:-1] for ep in EPISODES])[:, 0].astype(np.float64)
  assert binning["action_size"] == 1 and stats["transitions"] == len(actions)
  if binning["bounds_from"] != "the actions' own range":  # cartpole_swingup's spec: [-1, 1]
    assert binning["minimum"] == [-1.0] and binning["maximum"] == [1.0]
  lo, hi = binning["minimum"][0], binning["maximum"][0]
  grid = np.linspace(lo, hi, 5)
  err = np.abs(actions[:, None] - grid[None]).min(axis=1)
  assert binning["bins"]["5"]["max_abs"] == pytest.approx(err.max(), abs=1e-6)
  assert binning["bins"]["5"]["mean_abs"] == pytest.approx(err.mean(), abs=1e-6)
  assert "K=5: mean" in format_stats(stats)


def test_stream_resumes_where_it_stopped(prepared, tmp_path):
  _, builder = prepared
  make = lambda: RC.stream_rlu_control(builder.data_dir, 3, shuffle_buffer=6, seed=4)
  stream = make()
  for _ in range(3):
    next(stream)
  stream.save_state(tmp_path / "s")
  after = [next(stream) for _ in range(4)]
  resumed = make()
  resumed.restore_state(tmp_path / "s")
  for a, b in zip(after, (next(resumed) for _ in range(4))):
    np.testing.assert_array_equal(_bits(a.action), _bits(b.action))
    np.testing.assert_array_equal(a.observation, b.observation)


def test_a_bad_episode_in_a_stream_is_a_dataset_error_naming_it(tmp_path):
  """A NaN reward in a streamed episode: DatasetError naming the dataset, the episode and the field, raised
  in the reading thread (the transform records it and gives no transitions inside tf.data's threads)."""
  bad = [synthetic(e, n) for e, n in enumerate(LENGTHS)]
  bad[1]["steps"]["reward"][0] = np.nan
  mp = pytest.MonkeyPatch()
  mp.setattr(
    R.RluControlSuite,
    "_split_generators",
    lambda self, dl_manager: {"train": ((f"e{i}", ep) for i, ep in enumerate(bad))},
  )
  try:
    builder = tfds.builder("rlu_control_suite/cartpole_swingup", data_dir=str(tmp_path))
    builder.download_and_prepare(
      download_config=tfds.download.DownloadConfig(
        try_download_gcs=False, download_mode=tfds.download.GenerateMode.REUSE_CACHE_IF_EXISTS
      )
    )
  finally:
    mp.undo()
  stream = RC.stream_rlu_control(builder.data_dir, 2, repeat=False, drop_remainder=False, shuffle_buffer=4)
  with pytest.raises(DatasetError, match=r"cartpole_swingup.*episode \d+ .*reward.*nan"):
    list(stream)
