"""Behaviour data for the control suite (appendix C.1's recipe): an online DQN on joint action bins, its
checkpoints played greedily with noise levels, a seeded fraction of the episodes kept."""

import dataclasses
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "disable")  # no display here; nothing is rendered
pytest.importorskip("dm_control")

from rbve.datasets import control_behaviour as CB  # noqa: E402
from rbve.datasets.bsuite_generation import kept_episode_ids  # noqa: E402
from rbve.datasets.rlds_writer import read_metadata  # noqa: E402
from rbve.datasets.rlu_control import load_rlu_control  # noqa: E402


def test_joint_bins_index_row_major():
  bins = CB.JointBins(np.array([-1.0, 0.0]), np.array([1.0, 2.0]), 3)
  assert bins.num_actions == 9
  np.testing.assert_array_equal(bins.action(0), [-1.0, 0.0])
  np.testing.assert_array_equal(bins.action(5), [0.0, 2.0])  # (1, 2)
  np.testing.assert_array_equal(bins.action(8), [1.0, 2.0])


def test_checkpoints_played_with_noise_and_a_fraction_kept(tmp_path):
  settings = CB.BehaviourSettings(
    bins=3,
    training_episodes=2,
    checkpoints=2,
    episodes_per_checkpoint=5,
    fraction=0.2,
    episode_steps=30,
    dqn=dataclasses.replace(CB.REDUCED_DQN, min_replay_size=32, batch_size=32),
  )
  paths = CB.generate_behaviour_datasets(
    "cartpole", "swingup", tmp_path, seed=2, epsilons=(0.0, 0.5), settings=settings
  )
  assert [p.name for p in paths] == ["cartpole_swingup_eps0_seed2", "cartpole_swingup_eps0.5_seed2"]
  keep = kept_episode_ids(10, 0.2, 2).tolist()
  greedy, noisy = (load_rlu_control(p) for p in paths)
  for path, store in zip(paths, (greedy, noisy)):
    meta = read_metadata(path)
    assert meta["episodes"] == 2 and meta["kept_episode_ids"] == keep and meta["checkpoint_episodes"] == [1, 2]
    assert meta["episode_checkpoints"] == [i // 5 for i in keep]
    assert len(store) == 2 * 30
  # greedy checkpoints act on the bins exactly; with epsilon 0.5 about half the steps are uniform draws
  assert set(np.unique(greedy.action).tolist()) <= {-1.0, 0.0, 1.0}
  off_grid = ~np.isin(noisy.action, [-1.0, 0.0, 1.0])
  assert 0.2 < off_grid.mean() < 0.8


def test_rbve_dataset_control_policy_dqn(tmp_path, capsys):
  from rbve import cli

  out = tmp_path / "dqn"
  assert (
    cli.main(
      [
        "dataset",
        "control",
        "--domain",
        "cartpole",
        "--task",
        "swingup",
        "--policy",
        "dqn",
        "--episodes",
        "6",
        "--checkpoints",
        "2",
        "--training-episodes",
        "2",
        "--fraction",
        "0.5",
        "--episode-steps",
        "20",
        "--epsilon",
        "0.25",
        "--seed",
        "1",
        "--out",
        str(out),
        "--no-progress",
      ]
    )
    == 0
  )
  meta = read_metadata(out)
  assert meta["episodes"] == 3 and meta["episodes_played"] == 6 and meta["epsilon"] == 0.25
  assert meta["policy"] == "online DQN checkpoints" and meta["checkpoint_episodes"] == [1, 2]
  assert len(load_rlu_control(out)) == 3 * 20
