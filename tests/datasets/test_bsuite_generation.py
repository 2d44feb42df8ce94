"""bsuite dataset generation: action noise, online DQN, RLDS logging, CLI, grid, determinism."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from rbve import cli
from rbve.datasets import bsuite_generation, online_dqn
from rbve.datasets.rlds_writer import METADATA_FILE, read_metadata
from rbve.environments import bsuite_envs
from rbve.errors import ConfigError, DatasetError


def read_episodes(path: Path) -> list[dict]:
  import tensorflow_datasets as tfds

  ds = tfds.builder_from_directory(str(path)).as_dataset(split="train")
  episodes = []
  for ep in ds:
    steps = next(iter(ep["steps"].batch(1_000_000)))
    out = {k: v.numpy() for k, v in ep.items() if k != "steps"}
    out["steps"] = {k: v.numpy() for k, v in steps.items()}
    episodes.append(out)
  return episodes


def noisy_rollout(task: str, epsilon: float, seed: int, agent_action: int, n_steps: int):
  """Steps `task` with a constant agent action; returns executed and expected-from-RNG actions."""
  env = bsuite_envs.make_environment(task, epsilon=epsilon, seed=seed)
  rng = bsuite_envs.noise_rng(seed)
  executed, expected = [], []
  timestep = env.reset()
  for _ in range(n_steps):
    if timestep.last():
      timestep = env.reset()
    timestep = env.step(agent_action)
    assert env.last_agent_action == agent_action
    executed.append(env.last_executed_action)
    u, b = rng.random(), int(rng.integers(env.num_actions))
    expected.append(b if u < epsilon else agent_action)
  return np.array(executed), np.array(expected)


@pytest.mark.parametrize("epsilon", [0.0, 0.3, 1.0])
def test_noise_matches_the_wrappers_rng(epsilon):
  executed, expected = noisy_rollout("catch", epsilon, seed=5, agent_action=1, n_steps=3000)
  np.testing.assert_array_equal(executed, expected)
  differs = np.mean(executed != 1)
  if epsilon == 0.0:
    assert differs == 0.0
  else:
    # a uniform replacement changes the action with probability epsilon (A - 1) / A; sd < 0.01
    assert abs(differs - epsilon * 2 / 3) < 0.04
    counts = np.bincount(executed[executed != 1], minlength=3)
    assert min(counts[0], counts[2]) > 0.4 * max(counts[0], counts[2])  # both others, about evenly


def test_environment_spec_and_flat_float_observations():
  assert bsuite_envs.environment_spec("catch") == ((50,), 3)
  assert bsuite_envs.environment_spec("cartpole") == ((6,), 3)
  assert bsuite_envs.environment_spec("mountain_car") == ((3,), 3)
  env = bsuite_envs.make_environment("cartpole", epsilon=0.0, seed=0)
  obs = env.step(0).observation  # first step of a fresh env resets
  assert obs.dtype == np.float32 and obs.shape == (6,)
  assert env.last_executed_action is None
  with pytest.raises(ConfigError, match="unknown bsuite task"):
    bsuite_envs.make_environment("pong")


def _paddle(obs: np.ndarray) -> np.ndarray:
  return obs.reshape(-1, 10, 5)[:, 9].argmax(axis=-1)


def test_cli_catch_generation_end_to_end(tmp_path):
  out = tmp_path / "catch"
  rc = cli.main(
    [
      "dataset",
      "bsuite",
      "--task",
      "catch",
      "--epsilon",
      "0.5",
      "--seed",
      "3",
      "--out",
      str(out),
      "--episodes",
      "40",
      "--fraction",
      "0.25",
      "--no-progress",
    ]
  )
  assert rc == 0
  meta = read_metadata(out)
  assert meta["task"] == "catch" and meta["epsilon"] == 0.5 and meta["seed"] == 3
  assert meta["episodes_generated"] == 40 and meta["episodes_kept"] == 10 and meta["fraction"] == 0.25
  assert meta["agent_config"] == online_dqn.config_to_dict(online_dqn.online_dqn_config("catch"))
  assert meta["rbve_version"] and meta["num_actions"] == 3 and meta["observation_shape"] == [50]
  rows = np.loadtxt(out / meta["training_log"], delimiter=",", skiprows=1)
  assert rows.shape == (40, 4) and np.all(rows[:, 2] == 9)
  assert np.isin(rows[:, 1], (-1.0, 1.0)).all()
  kept_ids = bsuite_generation.kept_episode_ids(40, 0.25, 3)
  np.testing.assert_array_equal(np.flatnonzero(rows[:, 3]), kept_ids)
  assert meta["env_steps"] == 360 and "episode_returns" not in meta
  episodes = read_episodes(out)
  assert len(episodes) == 10
  ids = sorted(int(ep["episode_id"]) for ep in episodes)
  assert ids == bsuite_generation.kept_episode_ids(40, 0.25, 3).tolist()
  returns = {int(ep["episode_id"]): float(ep["episode_return"]) for ep in episodes}
  assert all(rows[i, 1] == r for i, r in returns.items())
  replaced = 0
  for ep in episodes:
    s = ep["steps"]
    assert set(s) >= {
      "observation",
      "action",
      "agent_action",
      "reward",
      "discount",
      "is_first",
      "is_last",
      "is_terminal",
    }
    assert s["observation"].shape == (10, 50) and s["observation"].dtype == np.float32
    np.testing.assert_array_equal(s["is_first"], np.arange(10) == 0)
    np.testing.assert_array_equal(s["is_last"], np.arange(10) == 9)
    np.testing.assert_array_equal(s["is_terminal"], np.arange(10) == 9)  # the ball reaching the bottom
    assert s["discount"][8] == 0.0 and np.all(s["discount"][:8] == 1.0)
    assert s["reward"][8] in (-1.0, 1.0) and np.all(s["reward"][:8] == 0.0) and s["reward"][9] == 0.0
    assert ep["episode_return"] == s["reward"].sum()
    # The logged action is the executed one: the paddle moves by (action - 1), clipped to the board.
    # (The last frame may hold the ball in the paddle's row too: check the expected cell there.)
    paddle = _paddle(s["observation"][:9])
    expected = np.clip(paddle + s["action"][:9] - 1, 0, 4)
    np.testing.assert_array_equal(paddle[1:], expected[:-1])
    assert s["observation"][9].reshape(10, 5)[9, expected[-1]] == 1.0
    replaced += int(np.sum(s["action"][:-1] != s["agent_action"][:-1]))
  assert 10 <= replaced <= 50  # 90 steps x 0.5 x 2/3 = 30 expected


@pytest.mark.parametrize("task", ["cartpole", "mountain_car"])
def test_short_generation_other_tasks(task, tmp_path):
  path = bsuite_generation.generate_dataset(task, 0.2, 0, tmp_path / task, episodes=2, fraction=1.0, progress=False)
  obs_dim = bsuite_envs.environment_spec(task)[0][0]
  episodes = read_episodes(path)
  assert len(episodes) == 2
  for ep in episodes:
    s = ep["steps"]
    t = len(s["action"]) - 1
    assert s["observation"].shape == (t + 1, obs_dim) and t >= 1
    # bsuite ends cartpole and mountain_car episodes (time limits included) with discount 0
    assert s["is_terminal"][-1] == (s["discount"][t - 1] == 0.0)
    assert not s["is_terminal"][:-1].any()
    np.testing.assert_allclose(ep["episode_return"], s["reward"][:t].sum(), rtol=1e-6)


def test_online_dqn_learns_catch():
  config = online_dqn.online_dqn_config("catch", epsilon_decay_steps=2000)
  _, stats = bsuite_generation.run_online_training(
    "catch", 0.0, 0, episodes=400, config=config, keep=np.arange(0), progress=False
  )
  returns = np.array(stats["episode_returns"])
  # A uniform random policy scores about -0.6 on catch (it catches ~1 ball in 5).
  assert returns[-100:].mean() > 0.5, returns[-100:].mean()
  assert stats["learner_updates"] > 3000


def test_online_dqn_config_overrides_and_checks():
  c = online_dqn.online_dqn_config("cartpole", learning_rate=3e-4)
  assert c.learning_rate == 3e-4 and c.n_step == online_dqn.TASK_CONFIGS["cartpole"].n_step
  assert online_dqn.TABLE4_ONLINE.min_replay_size == 20_000 and online_dqn.TABLE4_ONLINE.target_update_period == 2500
  with pytest.raises(ConfigError, match="unknown OnlineDQNConfig field"):
    online_dqn.online_dqn_config("catch", learning_rat=1.0)
  with pytest.raises(ConfigError, match="epsilon"):
    online_dqn.online_dqn_config("catch", epsilon_end=0.5, epsilon_start=0.1)


def test_kept_episode_ids():
  ids = bsuite_generation.kept_episode_ids(2000, 0.1, 0)
  assert len(ids) == 200 and len(set(ids.tolist())) == 200 and np.all(np.diff(ids) > 0)
  np.testing.assert_array_equal(ids, bsuite_generation.kept_episode_ids(2000, 0.1, 0))
  assert not np.array_equal(ids, bsuite_generation.kept_episode_ids(2000, 0.1, 1))
  assert bsuite_generation.kept_episode_ids(5, 1.0, 0).tolist() == [0, 1, 2, 3, 4]
  with pytest.raises(ConfigError, match="fraction"):
    bsuite_generation.kept_episode_ids(10, 0.0, 0)


def test_generation_is_deterministic(tmp_path):
  config = online_dqn.online_dqn_config("catch", min_replay_size=64, batch_size=32)
  paths = [
    bsuite_generation.generate_dataset(
      "catch",
      0.2,
      seed,
      tmp_path / f"{name}",
      episodes=30,
      fraction=1.0,
      config=config,
      progress=False,
    )
    for name, seed in (("a", 4), ("b", 4), ("c", 5))
  ]
  metas = [read_metadata(p) for p in paths]
  assert metas[0]["learner_updates"] > 100  # learning happened, so the agent's parameters matter
  log = lambda p: (p / bsuite_generation.TRAINING_LOG).read_text()  # noqa: E731
  assert log(paths[0]) == log(paths[1]) and log(paths[0]) != log(paths[2])
  a, b, c = (read_episodes(p) for p in paths)
  for ea, eb in zip(a, b, strict=True):
    for k in ea["steps"]:
      np.testing.assert_array_equal(ea["steps"][k], eb["steps"][k])
  shard = lambda p: sorted(p.glob("*.tfrecord*"))[0].read_bytes()  # noqa: E731
  assert shard(paths[0]) == shard(paths[1])
  assert shard(paths[0]) != shard(paths[2])


def test_grid_is_resumable(tmp_path, capsys):
  from rbve.commands import dataset_bsuite_grid as bsuite_cli_grid

  root = tmp_path / "grid"
  base = [
    "dataset",
    "bsuite-grid",
    "--out",
    str(root),
    "--tasks",
    "catch",
    "--seeds",
    "0",
    "--episodes",
    "6",
    "--fraction",
    "0.5",
    "--no-progress",
  ]
  at = lambda eps: root / "catch" / f"eps{eps}" / "seed0"  # noqa: E731
  assert cli.main(base + ["--epsilons", "0", "0.1"]) == 0
  assert (at("0.0") / METADATA_FILE).is_file() and (at("0.1") / METADATA_FILE).is_file()
  stamp = (at("0.0") / METADATA_FILE).stat().st_mtime_ns
  # A killed run leaves write_rlds' temporary directory beside the dataset it was writing.
  leftover = root / "catch" / "eps0.2" / ".seed0.tmp-deadbeef"
  (leftover / "rbve_dataset" / "1.0.0").mkdir(parents=True)
  (leftover / "rbve_dataset" / "1.0.0" / "junk.tfrecord-00000").write_bytes(b"partial")
  done = bsuite_cli_grid.generate_grid(root, ["catch"], [0.0, 0.1, 0.2], [0], fraction=0.5, episodes=6, progress=False)
  assert len(done["skipped"]) == 2 and done["generated"] == [str(at("0.2"))]
  assert (at("0.0") / METADATA_FILE).stat().st_mtime_ns == stamp
  assert not leftover.exists()
  assert len(read_episodes(at("0.2"))) == 3
  # Killed between the rename and the training log: not finished, so generated again.
  (at("0.1") / bsuite_generation.TRAINING_LOG).unlink()
  capsys.readouterr()
  assert cli.main(base + ["--epsilons", "0", "0.1", "0.2"]) == 0
  summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
  assert summary["generated"] == 1 and summary["skipped"] == 2
  assert (at("0.1") / bsuite_generation.TRAINING_LOG).is_file()
  assert (at("0.0") / METADATA_FILE).stat().st_mtime_ns == stamp


def test_ensure_dataset_caches(tmp_path, monkeypatch):
  monkeypatch.setenv("RBVE_CACHE", str(tmp_path / "cache"))
  monkeypatch.setitem(bsuite_generation.DEFAULT_EPISODES, "catch", 8)
  path = bsuite_generation.ensure_dataset("catch", 0.0, 0, fraction=0.5, progress=False)
  assert path == tmp_path / "cache" / "datasets" / "bsuite-frac0.5" / "catch" / "eps0.0" / "seed0"
  stamp = (path / METADATA_FILE).stat().st_mtime_ns
  assert bsuite_generation.ensure_dataset("catch", 0.0, 0, fraction=0.5, progress=False) == path
  assert (path / METADATA_FILE).stat().st_mtime_ns == stamp
  with pytest.raises(DatasetError, match="fraction"):
    bsuite_generation.ensure_dataset("catch", 0.0, 0, fraction=0.2, root=path.parents[2], progress=False)


def test_cli_refuses_to_overwrite_and_bad_values(tmp_path, capsys):
  out = tmp_path / "exists"
  out.mkdir()
  args = ["dataset", "bsuite", "--task", "catch", "--out", str(out), "--episodes", "2", "--no-progress"]
  assert cli.main(args) == 2
  assert "already exists" in capsys.readouterr().err
  assert cli.main(args + ["--overwrite"]) == 0
  assert read_metadata(out)["episodes_generated"] == 2
  assert cli.main(args + ["--overwrite", "--epsilon", "1.5"]) == 2
  assert "--epsilon must lie in [0, 1]" in capsys.readouterr().err
  assert cli.main(args + ["--overwrite", "--fraction", "0"]) == 2


def test_n_step_transitions_in_the_replay():
  config = online_dqn.online_dqn_config("catch", n_step=3, discount=0.5, min_replay_size=10**6)
  agent = online_dqn.OnlineDQN((1,), 3, config, seed=0)
  s = [np.array([float(t)], np.float32) for t in range(5)]
  agent.observe_first(s[0])
  for t, (r, d) in enumerate([(1.0, 1.0), (2.0, 1.0), (3.0, 1.0), (4.0, 0.0)]):
    agent.observe(t % 3, r, d, s[t + 1], last=(t == 3))
  replay = agent._replay
  assert len(replay) == 4
  data = {k: v[:4] for k, v in replay._data.items()}
  # R = sum_k (prod_{j<k} gamma d_j) r_k over at most 3 steps; bootstrap factor prod gamma d_k.
  np.testing.assert_allclose(data["reward"], [1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3 + 0.25 * 4, 3 + 0.5 * 4, 4])
  np.testing.assert_allclose(data["discount"], [0.125, 0.0, 0.0, 0.0])
  np.testing.assert_array_equal(data["observation"][:, 0], [0, 1, 2, 3])
  np.testing.assert_array_equal(data["next_observation"][:, 0], [3, 4, 4, 4])
  np.testing.assert_array_equal(data["action"], [0, 1, 2, 0])
