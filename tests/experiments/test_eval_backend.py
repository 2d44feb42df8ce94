"""ExperimentConfig.eval_backend='jax': in-graph evaluation inside run_experiment, recorded in run.json."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rbve.agents import ingraph_eval
from rbve.datasets import write_rlds
from rbve.datasets.rlds_writer import episode_from_steps
from rbve.environments import bsuite_envs
from rbve.errors import ConfigError
from rbve.experiments import checkpointing, evaluation, restore
from rbve.experiments.config import ExperimentConfig
from rbve.experiments.run import run_experiment
from rbve.launch import evaluator as evaluator_lib


def write_catch_dataset(path, episodes: int, seed: int = 0):
  """Real bsuite catch played with uniform random actions, written as RLDS."""
  env = bsuite_envs.make_environment("catch", seed=seed)
  rng = np.random.default_rng(seed)
  out = []
  for e in range(episodes):
    ts = env.reset()
    obs, actions, rewards, discounts = [ts.observation], [], [], []
    while not ts.last():
      a = int(rng.integers(3))
      ts = env.step(a)
      obs.append(ts.observation)
      actions.append(a)
      rewards.append(float(ts.reward))
      discounts.append(float(ts.discount))
    out.append(episode_from_steps(obs, actions, rewards, discounts, episode_id=np.int64(e)))
  return write_rlds(
    path,
    out,
    observation=((50,), np.float32),
    action=np.int64,
    reward=np.float32,
    discount=np.float32,
    episode_metadata={"episode_id": np.int64, "episode_return": np.float32},
    metadata={"task": "catch", "num_actions": 3, "behaviour": "uniform"},
    name="test_catch",
  )


def small_config(dataset, workdir=None, **changes) -> ExperimentConfig:
  base = dict(
    agent="B",
    dataset=str(dataset),
    task="catch",
    num_steps=600,
    eval_every=200,
    eval_episodes=5,
    checkpoint_every=200,
    log_every=100,
    progress=False,
    tensorboard=False,
    workdir=None if workdir is None else str(workdir),
    agent_overrides={"updates_per_call": 100, "target_update_period": 250},
  )
  base.update(changes)
  return ExperimentConfig(**base)


@pytest.fixture(scope="module")
def catch_dataset(tmp_path_factory):
  return write_catch_dataset(tmp_path_factory.mktemp("data") / "catch", episodes=60)


def test_jax_backend_gives_the_python_backends_eval_csv_on_catch(catch_dataset, tmp_path):
  runs = {}
  for backend in ("python", "jax"):
    cfg = small_config(
      catch_dataset,
      tmp_path / backend,
      agent="BR",
      num_steps=400,
      eval_episodes=8,
      eval_envs=2,
      eval_at_start=True,
      eval_backend=backend,
    )
    runs[backend] = run_experiment(cfg)
  py, jx = runs["python"], runs["jax"]
  assert any(isinstance(a, ingraph_eval.InGraphEvaluator) for _, a in evaluation._ACTORS.values())
  assert [e["step"] for e in jx.evaluations] == [0, 200, 400]
  # catch plays the same episodes (decision 0090): returns and lengths exact, the Q-derived columns
  # within float rounding (the batched policy call rounds differently on some CPUs)
  assert len(py.evaluations) == len(jx.evaluations)
  for a, b in zip(py.evaluations, jx.evaluations):
    assert sorted(a) == sorted(b)
    for k in ("step", "mean_return", "std_return", "episodes", "episode_length"):
      assert a[k] == b[k], k
    for k in a:
      np.testing.assert_allclose(a[k], b[k], rtol=1e-6, atol=1e-6, err_msg=k)
  record = json.loads((tmp_path / "jax/run.json").read_text())
  assert record["evaluation"]["backend"] == "jax"
  assert restore.eval_backend(json.loads((tmp_path / "python/run.json").read_text())) == "python"
  # the separate evaluator reads the recorded backend and gives the in-process row
  evaluate = evaluator_lib.checkpoint_evaluate_fn(tmp_path / "jax")
  row = evaluate(checkpointing.checkpoint_path(tmp_path / "jax/checkpoints", 400), 400)
  assert row["mean_return"] == jx.evaluations[-1]["mean_return"]
  # resuming with the other backend is another run
  with pytest.raises(ConfigError, match="evaluation.backend"):
    run_experiment(
      small_config(
        catch_dataset,
        tmp_path / "jax",
        agent="BR",
        num_steps=600,
        eval_episodes=8,
        eval_envs=2,
        eval_at_start=True,
        eval_backend="python",
      )
    )


def test_a_record_without_a_backend_resumes_as_python():
  old = {"evaluation": {"task": "catch", "episodes": 5}}
  new = {"evaluation": {"task": "catch", "episodes": 5, "backend": "python"}}
  assert restore.record_differences(old, new) == []
  assert restore.record_differences(old, {"evaluation": {**new["evaluation"], "backend": "jax"}})


def test_jax_backend_refuses_tasks_it_cannot_play(catch_dataset):
  with pytest.raises(ConfigError, match="eval_backend"):
    small_config(catch_dataset, eval_backend="jaxx").validate()
  with pytest.raises(ConfigError, match="--eval-backend python"):
    small_config(catch_dataset, eval_backend="jax", task_kwargs={"noise": 0.1}).validate()


def test_fused_backend_gives_the_jax_backends_runs_in_one_call_per_evaluation(catch_dataset, tmp_path, monkeypatch):
  """jax-fused: the K updates before each evaluation and the evaluation in one compiled call, with the
  jax backend's evaluations and training rows; a paused run resumes to the uninterrupted one's rows."""
  kwargs = dict(agent="BR", num_steps=600, eval_episodes=6, eval_envs=2, eval_at_start=True)
  plain = run_experiment(small_config(catch_dataset, tmp_path / "jax", eval_backend="jax", **kwargs))
  calls = []
  real = ingraph_eval.UpdateAndEvaluate.__call__
  monkeypatch.setattr(
    ingraph_eval.UpdateAndEvaluate,
    "__call__",
    lambda self, state, *a, **k: calls.append(int(np.asarray(state.step))) or real(self, state, *a, **k),
  )
  fused = run_experiment(small_config(catch_dataset, tmp_path / "fused", eval_backend="jax-fused", **kwargs))
  assert calls == [100, 300, 500]  # the call that ends at each evaluation step (200, 400, 600); K = 100
  assert [e["step"] for e in fused.evaluations] == [0, 200, 400, 600]
  for a, b in zip(plain.evaluations, fused.evaluations):
    assert a.keys() == b.keys()
    assert a["mean_return"] == b["mean_return"]
    for k in a:
      np.testing.assert_allclose(a[k], b[k], rtol=1e-5, atol=1e-6, err_msg=k)
  train = lambda d: [r.split(",") for r in (d / "logs/train.csv").read_text().splitlines()]
  assert len(train(tmp_path / "fused")) == len(train(tmp_path / "jax")) == 7  # header + steps 100 ... 600
  np.testing.assert_allclose(
    np.asarray([r[1:] for r in train(tmp_path / "fused")[1:]], float),
    np.asarray([r[1:] for r in train(tmp_path / "jax")[1:]], float),
    rtol=1e-5,
  )
  assert json.loads((tmp_path / "fused/run.json").read_text())["evaluation"]["backend"] == "jax-fused"
  # pause at 300 and resume: the uninterrupted fused run's evaluations
  paused = small_config(catch_dataset, tmp_path / "resumed", eval_backend="jax-fused", **kwargs)
  assert not run_experiment(paused, stop_after=300).completed
  assert run_experiment(paused).evaluations == fused.evaluations
  # the separate evaluator plays a fused run's checkpoints in-graph, with the in-process numbers
  evaluate = evaluator_lib.checkpoint_evaluate_fn(tmp_path / "fused")
  row = evaluate(checkpointing.checkpoint_path(tmp_path / "fused/checkpoints", 600), 600)
  assert row["mean_return"] == fused.evaluations[-1]["mean_return"]


def test_fused_backend_refuses_a_stream(catch_dataset):
  with pytest.raises(ConfigError, match="drop --streaming, or use --eval-backend jax"):
    small_config(catch_dataset, eval_backend="jax-fused", streaming=True).validate()
