"""Recurrent agents train from the command line like the others: `rbve train` on the memory testbed
(checkpoints, logs, exact resume, the separate evaluator's numbers) and on RL Unplugged DeepMind Lab
data (evaluation skipped, with one line saying why, where deepmind_lab is not installed)."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

import rbve.agents  # noqa: F401  # rlax (via distrax/tfp) must load before TensorFlow
from rbve import cli
from rbve import io as rbve_io
from rbve.experiments import restore


def _leaves_bytes(tree):
  import jax

  return [np.asarray(x).tobytes() for x in jax.tree_util.tree_leaves(tree)]


@pytest.fixture(scope="module")
def memory_data(tmp_path_factory):
  from rbve.datasets import memory_generation

  root = tmp_path_factory.mktemp("memory")
  return memory_generation.ensure_dataset(0.1, 0, episodes=60, memory_length=3, root=root)


def _memory_args(data, workdir, *extra):
  return [
    "train",
    "--agent",
    "BR",
    "--task",
    "memory/3",
    "--dataset",
    str(data),
    "--steps",
    "40",
    "--eval-every",
    "20",
    "--eval-episodes",
    "5",
    "--workdir",
    str(workdir),
    "--set",
    "updates_per_call=10",
    "--set",
    "batch_size=4",
    "--no-progress",
    "--no-tensorboard",
    *extra,
  ]


def test_train_a_recurrent_agent_on_the_memory_testbed_resume_and_evaluate(memory_data, tmp_path, capsys):
  whole, paused = tmp_path / "whole", tmp_path / "paused"
  assert cli.main(_memory_args(memory_data, whole)) == 0
  record = restore.read_record(whole)
  assert record["data"]["loader"] == "sequences" and record["data"]["batches"] == "sequences"
  assert record["agent"]["discount"] == 0.997 and record["agent"]["n_step"] == 5  # table 6
  assert record["agent"]["network"] == "mlp_lstm" and record["evaluation"]["task"] == "memory/3"
  evals = rbve_io.read_csv(whole / "logs" / "eval.csv")
  assert [int(r["step"]) for r in evals] == [20, 40] and int(float(evals[0]["episodes"])) == 5
  assert [int(r["step"]) for r in rbve_io.read_csv(whole / "logs" / "train.csv")] == [20, 40]
  # Paused after 20 updates and continued by the same command: the same state and rows.
  assert cli.main(_memory_args(memory_data, paused, "--stop-after", "20")) == 0
  assert "paused at step 20 of 40" in capsys.readouterr().out
  assert cli.main(_memory_args(memory_data, paused)) == 0
  assert "resumed from step 20" in capsys.readouterr().out
  a, b = restore.restore_agent(whole), restore.restore_agent(paused)
  assert a.step == b.step == 40 and _leaves_bytes(a.state) == _leaves_bytes(b.state)
  for name in ("eval.csv", "train.csv"):
    assert (whole / "logs" / name).read_text() == (paused / "logs" / name).read_text()
  # The separate evaluator rebuilds the recurrent agent from run.json: the same numbers.
  restore.clear_programs()
  assert cli.main(["evaluator", "--workdir", str(whole), "--once", "--csv", str(tmp_path / "separate.csv")]) == 0
  separate = rbve_io.read_csv(tmp_path / "separate.csv")
  assert [int(r["step"]) for r in separate] == [20, 40]
  for x, y in zip(separate, evals):
    for key in ("mean_return", "overestimation_error", "value_error"):
      assert float(x[key]) == float(y[key]), key


def test_a_recurrent_agent_on_transitions_is_refused_clearly(memory_data, tmp_path, capsys):
  assert (
    cli.main(
      [
        "train",
        "--agent",
        "R2D2",
        "--task",
        "catch",
        "--dataset",
        str(memory_data),
        "--loader",
        "rlds",
        "--workdir",
        str(tmp_path / "w"),
        "--no-progress",
      ]
    )
    == 2
  )
  err = capsys.readouterr().err
  assert "R2D2 is a recurrent agent" in err and "--loader sequences or rlu_dmlab" in err


@pytest.mark.skipif(
  importlib.util.find_spec("deepmind_lab") is not None,
  reason="deepmind_lab is installed: evaluation runs instead of being skipped",
)
def test_train_r2d2_on_rlu_dmlab_data_without_deepmind_lab(tmp_path, capsys):
  from rbve.datasets import rlu_dmlab

  source = "rlu_dmlab_seekavoid_arena01/training_0"
  episodes = [rlu_dmlab.synthetic_episode(301, seed=i, episode_id=i) for i in range(3)]
  rlu_dmlab.write_rlu_dmlab_schema(tmp_path / "data", source, episodes)
  workdir = tmp_path / "run"
  assert (
    cli.main(
      [
        "train",
        "--agent",
        "R2D2",
        "--loader",
        "rlu_dmlab",
        "--dataset",
        source,
        "--data-dir",
        str(tmp_path / "data"),
        "--task",
        "dmlab/seekavoid_arena_01",
        "--steps",
        "2",
        "--eval-every",
        "1",
        "--workdir",
        str(workdir),
        "--set",
        "batch_size=2",
        "--set",
        "updates_per_call=1",
        "--no-progress",
        "--no-tensorboard",
      ]
    )
    == 0
  )
  out = capsys.readouterr().out
  skipped = [line for line in out.splitlines() if "evaluation skipped" in line]
  assert len(skipped) == 1 and "deepmind_lab is not installed" in skipped[0]
  record = restore.read_record(workdir)
  assert record["environment_spec"] == {
    "observation_shape": [72, 96, 3],
    "observation_dtype": "uint8",
    "num_actions": 15,
  }
  assert record["agent"]["network"] == "r2d2" and record["agent"]["name"] == "R2D2"
  assert [int(r["step"]) for r in rbve_io.read_csv(workdir / "logs" / "train.csv")] == [1, 2]
  assert not (workdir / "logs" / "eval.csv").exists()
  restored = restore.restore_agent(workdir)
  assert restored.step == 2 and int(np.asarray(restored.state.step)) == 2
  summary = json.loads((workdir / "experiment.json").read_text())
  assert summary["final_step"] == 2 and summary["evaluations"] == []
