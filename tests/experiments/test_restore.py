"""One run record, one restore: the separate evaluator and the dataset generator's checkpoint policy
rebuild a run's agent from its run.json, for a bsuite run and a tiny Atari run (4-frame stacks)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import rbve.agents  # noqa: F401  # rlax (via distrax/tfp) must load before TensorFlow
from rbve import cli
from rbve import io as rbve_io
from rbve.commands import evaluator as evaluator_command
from rbve.errors import ConfigError, RunRecordError
from rbve.experiments import plan, restore
from rbve.experiments import run as run_lib
from rbve.experiments.config import ExperimentConfig

NUMBERS = ("mean_return", "overestimation_error", "value_error", "squared_value_error")


def _same_numbers(separate: list[dict], in_process: list[dict]) -> None:
  assert [int(r["step"]) for r in separate] == [int(r["step"]) for r in in_process]
  for a, b in zip(separate, in_process):
    for key in NUMBERS:
      assert float(a[key]) == float(b[key]), (key, a, b)  # exactly: same params, same seeds


def _evaluator_args(*argv: str):
  import argparse

  parser = argparse.ArgumentParser()
  evaluator_command.add_arguments(parser)
  return parser.parse_args(list(argv))


# ------------------------------------------------------------------------------------------------
# bsuite


@pytest.fixture(scope="module")
def catch_run(tmp_path_factory):
  from rbve.datasets import bsuite_generation

  root = tmp_path_factory.mktemp("catch")
  data = bsuite_generation.generate_dataset("catch", 0.0, 0, root / "data", episodes=30, fraction=1.0, progress=False)
  config = ExperimentConfig(
    agent="BR",
    dataset=str(data),
    task="catch",
    num_steps=200,
    eval_every=100,
    eval_episodes=4,
    eval_envs=2,
    seed=3,
    workdir=str(root / "run"),
    progress=False,
    tensorboard=False,
    print_evaluations=False,
    keep_checkpoints=5,
    agent_overrides={"updates_per_call": 50, "ranking_coef": 0.1},
  )
  return config, run_lib.run_experiment(config)


def test_the_record_holds_the_resolved_agent_and_restore_rebuilds_it(catch_run):
  config, result = catch_run
  record = restore.read_record(config.workdir)
  assert record["requested"] == {"agent": "BR", "agent_overrides": {"updates_per_call": 50, "ranking_coef": 0.1}}
  agent = restore.agent_config_from_dict(record["agent"])
  assert agent == plan.resolve_agent(config)  # every field, not differences from a base
  assert record["evaluation"]["episodes"] == 4 and record["evaluation"]["envs"] == 2
  restored = restore.restore_agent(config.workdir)
  assert restored.step == 200 and restored.config == agent
  for a, b in zip(jax_leaves(restored.state), jax_leaves(result.state)):
    assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
  earlier = restore.restore_agent(config.workdir, step=100)
  assert earlier.step == 100 and earlier.checkpoint.name == "ckpt_0000000100"
  assert int(np.asarray(earlier.state.step)) == 100
  with pytest.raises(Exception, match="no complete checkpoint at step 150"):
    restore.restore_agent(config.workdir, step=150)


def jax_leaves(tree):
  import jax

  return jax.tree_util.tree_leaves(tree)


def test_separate_evaluator_in_a_new_process_equals_the_in_process_evaluation(catch_run, tmp_path):
  """`rbve evaluator --workdir RUN --once`: no --agent or --task; the agent, seed, episodes and
  lockstep environments come from run.json, and the numbers at each step equal the run's own."""
  config, result = catch_run
  out_csv = tmp_path / "eval.csv"
  env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
  proc = subprocess.run(
    [sys.executable, "-m", "rbve.cli", "evaluator", "--workdir", config.workdir, "--once", "--csv", str(out_csv)],
    capture_output=True,
    text=True,
    env=env,
    timeout=600,
  )
  assert proc.returncode == 0, proc.stderr[-3000:]
  assert "evaluated 2 checkpoints" in proc.stdout
  separate = rbve_io.read_csv(out_csv)
  _same_numbers(separate, rbve_io.read_csv(f"{config.workdir}/logs/eval.csv"))
  _same_numbers(separate, list(result.evaluations))


def test_evaluator_flags_that_conflict_with_the_record_are_clear_errors(catch_run, tmp_path, capsys):
  config, _ = catch_run
  csv_path = str(tmp_path / "e.csv")
  agreeing = _evaluator_args(
    "--workdir",
    config.workdir,
    "--once",
    "--csv",
    csv_path,
    "--agent",
    "BR",
    "--set",
    "ranking_coef=0.1",
    "--set",
    "updates_per_call=50",
  )
  assert evaluator_command.run(agreeing) == 0 and len(rbve_io.read_csv(csv_path)) == 2
  with pytest.raises(ConfigError, match="--agent BRr conflicts with .*run.json"):
    evaluator_command.run(
      _evaluator_args("--workdir", config.workdir, "--once", "--csv", str(tmp_path / "x.csv"), "--agent", "BRr")
    )
  with pytest.raises(ConfigError, match="--set ranking_coef=0.5 conflicts"):
    evaluator_command.run(
      _evaluator_args(
        "--workdir", config.workdir, "--once", "--csv", str(tmp_path / "y.csv"), "--set", "ranking_coef=0.5"
      )
    )
  # A directory without a record (an older version's run): one line, no traceback.
  (tmp_path / "old" / "checkpoints").mkdir(parents=True)
  assert cli.main(["evaluator", "--workdir", str(tmp_path / "old"), "--once"]) == 2
  err = capsys.readouterr().err
  assert "run.json: no run record" in err and "retrain" in err and "Traceback" not in err
  # A directory that does not exist (a mistyped --workdir) says so.
  assert cli.main(["evaluator", "--workdir", str(tmp_path / "missing"), "--once"]) == 2
  assert "no such run directory" in capsys.readouterr().err
  with pytest.raises(RunRecordError):
    restore.restore_agent(tmp_path / "old")


# ------------------------------------------------------------------------------------------------
# A tiny Atari run: Nature-DQN torso, 4-frame stacks, on a dataset `rbve dataset atari` writes.


@pytest.fixture(scope="module")
def atari_run(tmp_path_factory):
  pytest.importorskip("ale_py")
  from rbve.datasets import atari_generation as gen

  root = tmp_path_factory.mktemp("atari")
  gen.generate_dataset("pong", root / "data", episodes=2, max_frames=160, seed=1)
  config = ExperimentConfig(
    agent="B",
    dataset=str(root / "data" / "rlu_atari"),
    loader="rlu_atari",
    task="atari/Pong",
    task_kwargs={"max_frames": 160},
    num_steps=4,
    eval_every=2,
    eval_episodes=1,
    seed=0,
    workdir=str(root / "run"),
    progress=False,
    tensorboard=False,
    print_evaluations=False,
    agent_overrides={"batch_size": 8, "updates_per_call": 2, "target_update_period": 2},
  )
  return root, config, run_lib.run_experiment(config)


def test_atari_run_records_table_5_settings_and_the_separate_evaluator_matches(atari_run, tmp_path):
  root, config, result = atari_run
  record = restore.read_record(config.workdir)
  assert record["agent"]["network"] == "nature_dqn" and record["agent"]["frame_stack"] == 4
  assert record["environment_spec"]["observation_shape"] == [84, 84, 4]
  assert record["evaluation"]["task_kwargs"] == {"max_frames": 160}
  # A fresh build (as a new process would compile it), from the record alone.
  restore.clear_programs()
  out_csv = tmp_path / "eval.csv"
  assert evaluator_command.run(_evaluator_args("--workdir", config.workdir, "--once", "--csv", str(out_csv))) == 0
  _same_numbers(rbve_io.read_csv(out_csv), list(result.evaluations))


def test_dataset_atari_with_a_checkpoint_policy_plays_the_trained_greedy_policy(atari_run, tmp_path):
  import jax

  from rbve.datasets import atari_generation as gen
  from rbve.datasets import rlu_atari

  root, config, result = atari_run
  restored = restore.restore_agent(config.workdir)
  greedy = jax.jit(restored.builder.make_policy(restored.networks, evaluation=False))
  store = rlu_atari.load_rlu_atari(root / "data" / "rlu_atari", frame_stack=4)
  obs = store.gather(np.arange(12)).observation
  policy = restore.checkpoint_policy(config.workdir, observation_shape=(84, 84, 4), num_actions=6)
  want = [int(greedy(restored.policy_params, jax.random.PRNGKey(0), o)[0]) for o in obs]
  assert [policy(o) for o in obs] == want
  with pytest.raises(ConfigError, match="trained on observations \\(84, 84, 4\\) with 6 actions"):
    restore.checkpoint_policy(config.workdir, observation_shape=(84, 84, 4), num_actions=18)
  # End to end: the command plays the run's greedy policy (epsilon 0): every recorded action is the
  # greedy action of the restored agent on the recorded 4-frame stack.
  out = tmp_path / "played"
  assert (
    cli.main(
      [
        "dataset",
        "atari",
        "--game",
        "pong",
        "--episodes",
        "1",
        "--out",
        str(out),
        "--max-frames",
        "80",
        "--policy",
        "checkpoint",
        config.workdir,
        "--epsilon",
        "0",
        "--quiet",
      ]
    )
    == 0
  )
  meta = json.loads((gen.dataset_dir(out, "pong") / "rbve_metadata.json").read_text())
  assert meta["policy"] == "agent" and meta["episode_lengths"] == {"0": [20]}
  played = rlu_atari.load_rlu_atari(out / "rlu_atari", frame_stack=4)
  batch = played.gather(np.arange(len(played)))
  actions = [int(greedy(restored.policy_params, jax.random.PRNGKey(0), o)[0]) for o in batch.observation]
  assert list(np.asarray(batch.action)) == actions


def test_diagnostics_none_shares_the_program_of_the_learner_it_builds():
  """restore.program keys on whether the learner takes gradient diagnostics: None ("where the loss has
  parts") is True's program for BR and False's for TD3BC, whose grouped loss has none."""
  from rbve.agents import builders
  from rbve.agents.config import agent_config

  restore.clear_programs()
  cases = (
    ("BR", builders.EnvironmentSpec((4,), np.dtype(np.float32), 3), True),
    ("TD3BC", builders.EnvironmentSpec((4,), np.dtype(np.float32), 0, (-1.0, -1.0), (1.0, 1.0)), False),
  )
  for name, spec, takes in cases:
    agent = agent_config(name, batch_size=16, updates_per_call=5)
    auto = restore.program(agent, spec, 5, diagnostics=None)
    assert auto.learner.gradient_diagnostics is takes
    assert restore.program(agent, spec, 5, diagnostics=takes) is auto
    assert restore.program(agent, spec, 5, diagnostics=None) is auto
  br = agent_config("BR", batch_size=16, updates_per_call=5)
  off = restore.program(br, cases[0][1], 5, diagnostics=False)
  assert off.learner.gradient_diagnostics is False and off is not restore.program(br, cases[0][1], 5, diagnostics=None)
  with pytest.raises(ConfigError, match="no parts"):
    restore.program(agent_config("TD3BC", batch_size=16, updates_per_call=5), cases[1][1], 5, diagnostics=True)
  restore.clear_programs()
