"""`rbve dataset verify` accepts every layout the loaders read, and still finds what is wrong in each:
vector and dict observations, float action vectors (the control suite's schema), RL Unplugged Atari,
DeepMind Lab and Minari datasets."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rbve import cli
from rbve.datasets import rlu_dmlab as D
from rbve.datasets import testing as helpers_rlds
from rbve.datasets.rlds_writer import write_rlds
from rbve.datasets.verify import verify_dataset


def _verify_cli(path, capsys) -> dict:
  code = cli.main(["dataset", "verify", str(path), "--json"])
  report = json.loads(capsys.readouterr().out)
  assert (code == 0) == report["ok"]
  return report


def test_vector_observations_and_a_bad_reward(tmp_path, capsys):
  good = helpers_rlds.write_episodes(tmp_path / "good", helpers_rlds.random_episodes(5, seed=1))
  assert _verify_cli(good, capsys)["ok"]
  episodes = helpers_rlds.random_episodes(5, seed=1)
  episodes[2]["steps"]["reward"][0] = np.inf
  bad = helpers_rlds.write_episodes(tmp_path / "bad", episodes)
  report = verify_dataset(bad)
  assert not report.ok and "reward at step 0 is inf" in report.bad_shards[0].problem


def _float_action_episodes(n, *, dims=2, bad=None):
  rng = np.random.default_rng(0)
  out = []
  for e in range(n):
    length = 4 + e
    obs = {
      "position": rng.normal(size=(length + 1, 3)).astype(np.float32),
      "velocity": rng.normal(size=(length + 1, 2)).astype(np.float32),
    }
    actions = rng.uniform(-1, 1, (length + 1, dims)).astype(np.float32)
    actions[-1] = 0.0  # the final step's padding
    if bad == e:
      actions[1, 0] = np.nan
    steps = {
      "observation": obs,
      "action": actions,
      "reward": np.r_[rng.normal(size=length), 0.0].astype(np.float32),
      "discount": np.r_[np.ones(length), 0.0].astype(np.float32),
      "is_first": np.r_[True, np.zeros(length, bool)],
      "is_last": np.r_[np.zeros(length, bool), True],
      "is_terminal": np.r_[np.zeros(length, bool), True],
    }
    out.append({"steps": steps, "episode_id": np.int64(e)})
  return out


def _write_float(path, episodes):
  from rbve.datasets.rlds_writer import feature_of
  from rbve.datasets.tensorflow_import import tfds_module

  tfds = tfds_module()
  return write_rlds(
    path,
    episodes,
    observation=tfds.features.FeaturesDict(
      {k: feature_of(v) for k, v in {"position": ((3,), np.float32), "velocity": ((2,), np.float32)}.items()}
    ),
    action=((2,), np.float32),
    reward=np.float32,
    discount=np.float32,
    episode_metadata={"episode_id": np.int64},
  )


def test_dict_observations_and_float_action_vectors(tmp_path, capsys):
  report = _verify_cli(_write_float(tmp_path / "good", _float_action_episodes(4)), capsys)
  assert report["ok"] and report["episodes"] == 4
  bad = verify_dataset(_write_float(tmp_path / "bad", _float_action_episodes(4, bad=3)))
  assert not bad.ok and "action at step 1 is nan" in bad.bad_shards[0].problem


def test_the_control_suite_schema_as_rbve_dataset_control_writes_it(tmp_path, capsys):
  pytest.importorskip("dm_control")
  from rbve.datasets import control_generation

  path = control_generation.generate_control_dataset(
    "point_mass", "easy", 2, tmp_path / "swingup", epsilon=0.5, seed=0, episode_steps=10
  )
  assert _verify_cli(path, capsys)["ok"]


def test_rl_unplugged_atari(tmp_path, capsys):
  from rbve.datasets import atari_generation

  atari_generation.generate_dataset("pong", tmp_path / "rlu", episodes=1, max_frames=40, seed=0)
  (path,) = [p.parent for p in (tmp_path / "rlu").rglob("dataset_info.json")]
  report = _verify_cli(path, capsys)
  assert report["ok"] and report["episodes"] == 1


def test_deepmind_lab(tmp_path, capsys):
  episodes = [D.synthetic_episode(n, seed=i, episode_id=i) for i, n in enumerate((5, 7))]
  path = D.write_rlu_dmlab_schema(tmp_path, "rlu_dmlab_seekavoid_arena01/training_0", episodes)
  report = _verify_cli(path, capsys)
  assert report["ok"] and report["episodes"] == 2


def test_minari_datasets_discrete_and_float(tmp_path, capsys, monkeypatch):
  minari = pytest.importorskip("minari")
  gym = pytest.importorskip("gymnasium")
  monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
  env = minari.DataCollector(gym.make("CartPole-v1", max_episode_steps=12))
  env.action_space.seed(0)
  for episode in range(3):
    env.reset(seed=episode)
    done = False
    while not done:
      _, _, terminated, truncated, _ = env.step(env.action_space.sample())
      done = terminated or truncated
  env.create_dataset(dataset_id="cartpole/verify-v0", algorithm_name="random")
  pendulum = minari.DataCollector(gym.make("Pendulum-v1", max_episode_steps=4))
  pendulum.reset(seed=0)
  for _ in range(4):
    pendulum.step(pendulum.action_space.sample())
  pendulum.create_dataset(dataset_id="pendulum/verify-v0", algorithm_name="random")
  by_path = _verify_cli(tmp_path / "cartpole" / "verify-v0", capsys)
  assert by_path["ok"] and by_path["episodes"] == 3
  assert _verify_cli("pendulum/verify-v0", capsys)["ok"]  # an id in the local store, float actions
  missing = verify_dataset(tmp_path / "cartpole" / "nothing-v0")
  assert not missing.ok and "path does not exist" in missing.problems[0]
