"""`rbve dataset control --policy checkpoint RUN`: tiny runs trained through run_experiment on a
tiny generated point_mass dataset (a decoupled discretised Q agent, BR, and the actor-critics TD3BC
and CRR) play dm-control greedily; the written dataset reads with `rbve dataset stats` and the
rlu_control loader, its actions are the restored policy's on its own observations (epsilon 0) or
those actions through decision 0096's noise, and a run of another task, a discrete-action run and a
directory without run.json are clear errors."""

from __future__ import annotations

import argparse
import json

import jax
import numpy as np
import pytest

import rbve.agents  # noqa: F401  # rlax (via distrax/tfp) must load before TensorFlow
from rbve import cli
from rbve.commands import dataset_control
from rbve.datasets import bsuite_generation, control_generation
from rbve.datasets import rlu_control as RC
from rbve.errors import ConfigError, RunRecordError
from rbve.experiments import restore
from rbve.experiments import run as run_lib
from rbve.experiments.config import ExperimentConfig

pytest.importorskip("dm_control")

STEPS = 30  # episode length of the data and of the played episodes (the protocol's 1000 is slower)
AGENTS = ("BR", "TD3BC", "CRR")  # a decoupled discretised Q agent and both actor-critics


def _config(agent, dataset, workdir, task, *, num_steps=20, overrides=None, **fields):
  return ExperimentConfig(
    agent=agent,
    dataset=str(dataset),
    task=task,
    num_steps=num_steps,
    eval_every=num_steps,
    eval_episodes=1,
    seed=1,
    workdir=str(workdir),
    progress=False,
    tensorboard=False,
    print_evaluations=False,
    agent_overrides={"updates_per_call": 10, "batch_size": 16, "hidden_sizes": [16], **(overrides or {})},
    **fields,
  )


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
  """{agent: run directory} of BR, TD3BC and CRR, 20 updates each on 4 random point_mass/easy episodes (BR
  with 5 bins at lr 1e-2, so that its greedy actions already differ between observations)."""
  root = tmp_path_factory.mktemp("control_runs")
  data = control_generation.generate_control_dataset(
    "point_mass", "easy", 4, root / "data", epsilon=0.5, seed=2, episode_steps=STEPS
  )
  for agent in AGENTS:
    run_lib.run_experiment(
      _config(
        agent,
        data,
        root / agent,
        "control/point_mass/easy",
        loader="rlu_control",
        task_kwargs={"episode_steps": STEPS},
        overrides={"action_bins": 5, "learning_rate": 1e-2} if agent == "BR" else None,
      )
    )
  return {agent: root / agent for agent in AGENTS}


def _args(*argv: str) -> argparse.Namespace:
  parser = argparse.ArgumentParser()
  dataset_control.add_arguments(parser)
  return parser.parse_args(list(argv))


def _play(run_dir, out, *extra: str) -> list[str]:
  return [
    "dataset",
    "control",
    "--domain",
    "point_mass",
    "--task",
    "easy",
    "--episodes",
    "2",
    "--episode-steps",
    str(STEPS),
    "--seed",
    "3",
    "--policy",
    "checkpoint",
    str(run_dir),
    "--out",
    str(out),
    "--no-progress",
    *extra,
  ]


def _in_play_order(store):
  """The store's transitions as they were played: episode by episode, step by step."""
  t = store.materialize()
  ids = store.episode_fields["episode_id"][store.episode_index]
  order = np.lexsort((store.step_index, ids))
  return t, order


def _bits(x):
  return np.asarray(x, np.float32).view(np.uint32)


@pytest.mark.parametrize("agent", AGENTS)
def test_checkpoint_policy_plays_the_restored_greedy_float_actions(runs, agent, tmp_path, capsys):
  run_dir = runs[agent]
  out = tmp_path / "played"
  assert cli.main(_play(run_dir, out, "--epsilon", "0")) == 0
  capsys.readouterr()
  assert cli.main(["dataset", "stats", str(out), "--json"]) == 0
  stats = json.loads(capsys.readouterr().out)
  assert stats["episodes"] == 2 and stats["transitions"] == 2 * STEPS

  meta = json.loads((out / "rbve_metadata.json").read_text())
  assert meta["policy"] == "checkpoint" and meta["task"] == "point_mass/easy" and meta["epsilon"] == 0.0
  played = meta["checkpoint"]
  assert played["run"] == str(run_dir) and played["step"] == 20 and played["agent"] == agent
  assert played["checkpoint"].endswith("ckpt_0000000020")

  # Recompute: the restored agent's greedy action on every recorded observation is the recorded action.
  restored = restore.restore_agent(run_dir)
  greedy = jax.jit(restored.builder.make_policy(restored.networks, evaluation=False))
  t, _ = _in_play_order(RC.load_rlu_control(out))
  want = np.stack([np.asarray(greedy(restored.policy_params, jax.random.PRNGKey(0), o)[0]) for o in t.observation])
  assert want.dtype == np.float32 and want.shape == t.action.shape == (2 * STEPS, 2)
  np.testing.assert_array_equal(_bits(t.action), _bits(want))
  assert len(np.unique(want, axis=0)) > 1  # the policy depends on the observation
  act = restore.greedy_action_fn(restored)
  first = act(t.observation[0])
  assert isinstance(first, np.ndarray) and first.dtype == np.float32 and first.shape == (2,)


def test_checkpoint_policy_with_noise_and_a_chosen_step(runs, tmp_path):
  """--epsilon / --gaussian-std act on the restored policy's action as on the other policies'
  (decision 0096: one seeded noise stream), and --step picks the checkpoint."""
  run_dir = runs["TD3BC"]
  out = tmp_path / "noisy"
  args = _args(*_play(run_dir, out, "--epsilon", "0.3", "--gaussian-std", "0.2", "--step", "20")[2:])
  assert dataset_control.run(args) == 0
  restored = restore.restore_agent(run_dir, 20)
  act = restore.greedy_action_fn(restored)
  t, order = _in_play_order(RC.load_rlu_control(out))
  noise = control_generation.ActionNoise(-np.ones(2), np.ones(2), epsilon=0.3, gaussian_std=0.2, seed=3)
  want = np.stack([noise(act(t.observation[i])) for i in order])
  np.testing.assert_array_equal(_bits(t.action[order]), _bits(want))
  assert json.loads((out / "rbve_metadata.json").read_text())["checkpoint"]["step"] == 20
  with pytest.raises(Exception, match="no complete checkpoint at step 7"):
    dataset_control.run(_args(*_play(run_dir, tmp_path / "x", "--step", "7")[2:]))
  with pytest.raises(ConfigError, match="--step applies to --policy checkpoint"):
    dataset_control.run(
      _args("--domain", "point_mass", "--task", "easy", "--episodes", "1", "--step", "1", "--out", str(tmp_path / "y"))
    )


def test_runs_of_another_task_or_of_discrete_actions_are_clear_errors(runs, tmp_path):
  run_dir = runs["BR"]
  other = _args(*_play(run_dir, tmp_path / "a")[2:])
  other.domain, other.task = "cartpole", "swingup"
  with pytest.raises(ConfigError) as e:
    dataset_control.run(other)
  message = str(e.value)
  assert str(run_dir) in message and "observations (4,) with float action vectors [2]" in message
  assert "control/cartpole/swingup gives (5,) with float action vectors [1]" in message
  assert "--task control/cartpole/swingup" in message
  assert not (tmp_path / "a").exists()

  # A bsuite run (discrete actions) given to dataset control.
  catch = bsuite_generation.generate_dataset(
    "catch", 0.0, 0, tmp_path / "catch", episodes=5, fraction=1.0, progress=False
  )
  run_lib.run_experiment(_config("BR", catch, tmp_path / "catch_run", "catch", num_steps=10))
  with pytest.raises(ConfigError) as e:
    dataset_control.run(_args(*_play(tmp_path / "catch_run", tmp_path / "b")[2:]))
  message = str(e.value)
  assert "catch_run" in message and "with 3 actions (task 'catch')" in message
  assert "discrete actions" in message and "gives (4,) with float action vectors [2]" in message

  # No run.json: restore's own error.
  (tmp_path / "old" / "checkpoints").mkdir(parents=True)
  with pytest.raises(RunRecordError, match="no run record"):
    dataset_control.run(_args(*_play(tmp_path / "old", tmp_path / "c")[2:]))
  with pytest.raises(ConfigError, match="expected 'random', 'dqn' or 'checkpoint RUN'"):
    dataset_control.run(_args(*_play(run_dir, tmp_path / "d")[2:], "--policy", "checkpoint"))
