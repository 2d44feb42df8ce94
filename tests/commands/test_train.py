"""`rbve train` end to end on a tiny generated catch dataset, its resume and its errors."""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

import rbve.agents  # noqa: F401  # rlax (via distrax/tfp) must load before TensorFlow; see notes
from rbve import cli, jax_runtime
from rbve.commands import train as train_cli
from rbve.experiments import checkpointing


@pytest.fixture(scope="module")
def tiny_catch(tmp_path_factory):
  from rbve.datasets import bsuite_generation

  # 30 episodes of an online DQN that has not started learning yet (min replay 500 steps): seconds.
  out = tmp_path_factory.mktemp("data") / "catch"
  return bsuite_generation.generate_dataset("catch", 0.0, 0, out, episodes=30, fraction=1.0, progress=False)


def train_args(dataset, workdir, *extra):
  return [
    "train",
    "--agent",
    "BR",
    "--dataset",
    str(dataset),
    "--task",
    "catch",
    "--steps",
    "400",
    "--eval-every",
    "200",
    "--eval-episodes",
    "3",
    "--seed",
    "0",
    "--workdir",
    str(workdir),
    "--set",
    "ranking_coef=0.1",
    "--no-progress",
    *extra,
  ]


# `rbve <args>` in a new process that then says whether it imported TensorFlow
_CLI = "import sys; from rbve import cli; rc = cli.main(sys.argv[1:]); print('tensorflow' in sys.modules); sys.exit(rc)"


def rbve_subprocess(args, *, tensorflow=None):
  env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
  proc = subprocess.run([sys.executable, "-c", _CLI, *args], capture_output=True, text=True, env=env, timeout=600)
  assert proc.returncode == 0, proc.stderr[-3000:]
  if tensorflow is not None:
    assert proc.stdout.splitlines()[-1] == str(tensorflow), proc.stdout[-2000:]
  return proc.stdout


def test_train_command_end_to_end_paused_and_resumed_in_new_processes(tiny_catch, tmp_path):
  workdir = tmp_path / "run"
  # A first process pauses after 200 updates; a second one, the same command, finishes the run.
  out = rbve_subprocess(train_args(tiny_catch, workdir, "--stop-after", "200"))
  assert "paused at step 200 of 400" in out and "final score" not in out
  assert (workdir / "checkpoints" / "latest").read_text() == "ckpt_0000000200"
  # It reads the dataset the first one read from the episode cache and writes its TensorBoard events
  # without TensorFlow: it never imports it (decisions/0125, 0126)
  out = rbve_subprocess(train_args(tiny_catch, workdir), tensorflow=False)
  summary_line = [line for line in out.splitlines() if "final score" in line]
  assert len(summary_line) == 1 and "BR catch seed 0" in summary_line[0]
  assert "400 updates" in summary_line[0] and "resumed from step 200" in summary_line[0]
  with open(workdir / "logs" / "eval.csv") as f:
    rows = list(csv.DictReader(f))
  assert [r["step"] for r in rows] == ["200", "400"]
  summary = json.loads((workdir / "experiment.json").read_text())
  assert summary["agent"] == "BR" and summary["agent_overrides"] == {"ranking_coef": 0.1}
  assert summary["final_score"] == float(rows[-1]["mean_return"])  # score window 0.1: the last one
  assert f"final score {summary['final_score']:.3f}" in summary_line[0]
  assert list((workdir / "logs" / "tensorboard").glob("events.out.tfevents.*"))

  # The same run never interrupted, in this process: identical logs and final parameters.
  whole = tmp_path / "whole"
  assert cli.main(train_args(tiny_catch, whole, "--no-tensorboard")) == 0
  for name in ("train.csv", "eval.csv"):
    assert (whole / "logs" / name).read_text() == (workdir / "logs" / name).read_text()
  a = checkpointing.restore(whole / "checkpoints").tree["learner"]
  b = checkpointing.restore(workdir / "checkpoints").tree["learner"]
  for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
    assert np.asarray(x).tobytes() == np.asarray(y).tobytes()

  # Starting the finished run again reports the same numbers without training.
  assert cli.main(train_args(tiny_catch, workdir, "--no-tensorboard")) == 0
  again = json.loads((workdir / "experiment.json").read_text())
  assert again["resumed_from"] == 400 and again["evaluations"] == summary["evaluations"]


@pytest.mark.parametrize(
  "extra, message",
  [
    (["--set", "no_such_field=1"], "unknown field"),
    (["--set", "ranking_coef"], "expected FIELD=VALUE"),
    (["--updates-per-call", "300"], "not a multiple of the agent's updates_per_call=300"),
    (["--task", "cartpole"], "does not fit task 'cartpole'"),
    (["--checkpoints", "0"], "load option(s) ['checkpoints'] are not options of loader 'rlds'"),
    (["--subsample", "checkpoints", "--fraction", "0.5"], "needs --loader rlu_atari"),
  ],
)
def test_train_command_reports_bad_input_without_traceback(tiny_catch, tmp_path, capsys, extra, message):
  assert cli.main(train_args(tiny_catch, tmp_path / "bad", *extra)) == 2
  err = capsys.readouterr().err
  assert message in err and "Traceback" not in err


def test_missing_dataset_and_unknown_agent(tiny_catch, tmp_path, capsys):
  assert cli.main(train_args(tmp_path / "nowhere", tmp_path / "w")) == 2
  assert "does not exist" in capsys.readouterr().err
  args = train_args(tiny_catch, tmp_path / "w")
  args[args.index("BR")] = "brr"
  assert cli.main(args) == 2
  assert "unknown agent 'brr'" in capsys.readouterr().err


def test_default_dataset_and_flag_parsing(monkeypatch, tmp_path):
  from rbve.datasets import bsuite_generation

  asked = []
  monkeypatch.setattr(bsuite_generation, "ensure_dataset", lambda task, **kw: asked.append(task) or tmp_path / "cached")
  parser = argparse.ArgumentParser()
  train_cli.add_arguments(parser)
  args = parser.parse_args(
    [
      "--agent",
      "QRr",
      "--task",
      "cartpole",
      "--n-step",
      "3",
      "--set",
      "hidden_sizes=(64, 64)",
      "--set",
      "td_loss=huber",
      "--set",
      "refine_gates=false",
      "--fraction",
      "0.5",
    ]
  )
  config = train_cli.config_from_args(args)
  assert config.dataset is None and str(config.dataset_factory()) == str(tmp_path / "cached")
  assert asked == ["cartpole"]
  assert dict(config.agent_overrides) == {
    "hidden_sizes": (64, 64),
    "td_loss": "huber",
    "refine_gates": False,
    "n_step": 3,
  }
  assert dict(config.load_kwargs) == {"fraction": 0.5}
  assert config.workdir == "runs/QRr_cartpole_seed0" and config.num_steps == 20_000
  rlu = train_cli.config_from_args(
    parser.parse_args(
      [
        "--agent",
        "BRr",
        "--task",
        "atari/Pong",
        "--dataset",
        "rlu_atari_checkpoints/Pong_run_2",
        "--data-dir",
        "gs://bucket/tfds",
        "--loader",
        "rlu_atari",
        "--checkpoints",
        "3",
        "7",
        "--return-bin",
        "below_mean",
      ]
    )
  )
  rlu.validate()
  assert rlu.loader == "rlu_atari"
  assert dict(rlu.load_kwargs) == {"data_dir": "gs://bucket/tfds", "checkpoints": [3, 7], "return_bin": "below_mean"}


def test_train_command_fills_the_compilation_cache_and_a_second_process_compiles_nothing_new(tiny_catch, tmp_path):
  # The CLI turns on JAX's persistent cache in $RBVE_CACHE/xla (rbve.jax_runtime): the first process
  # writes its programs there, the same command again only loads them, with the same numbers.
  env = {k: v for k, v in os.environ.items() if k not in (*jax_runtime.CACHE_VARIABLES, "RBVE_COMPILE_CACHE")}
  env.update(RBVE_CACHE=str(tmp_path / "cache"), TF_CPP_MIN_LOG_LEVEL="3")
  xla = tmp_path / "cache" / "xla"

  stderr = {}

  def train(workdir):
    cmd = [sys.executable, "-m", "rbve.cli", *train_args(tiny_catch, workdir)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    stderr[workdir.name] = proc.stderr
    return (workdir / "logs" / "eval.csv").read_text()

  first = train(tmp_path / "a")
  entries = sorted(p.name for p in xla.glob("*-cache"))
  assert len(entries) >= 3  # at least the init, update and evaluation programs
  # The second process loads every program, except one whose entry is truncated (a process killed while
  # writing it): JAX warns, naming the program, and compiles it; no entry is added, no number changes.
  update = next(p for p in xla.glob("*-cache") if "update" in p.name)
  update.write_bytes(update.read_bytes()[:100])
  assert train(tmp_path / "b") == first
  assert sorted(p.name for p in xla.glob("*-cache")) == entries
  assert "Error reading persistent compilation cache entry" in stderr["b"] and "update" in stderr["b"]
