"""Checkpoints, logs and the experiment runner: exact round trips, determinism, exact resume."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from rbve import environments
from rbve.agents import actors
from rbve.errors import ConfigError
from rbve.experiments import checkpointing
from rbve.experiments import logging as exp_logging
from rbve.experiments.config import GRADIENT_DIAGNOSTICS_MIN_K, GRADIENT_DIAGNOSTICS_MIN_STEPS, ExperimentConfig
from rbve.experiments.evaluation import final_score
from rbve.experiments.plan import choose_updates_per_call
from rbve.experiments.run import run_experiment

# ------------------------------------------------------------------------------------------------
# Checkpoints


class _State(NamedTuple):
  params: dict
  opt_state: Any
  step: jax.Array
  rng: jax.Array
  typed_key: jax.Array
  extra: tuple


def _tree():
  params = {
    "mlp/~/linear_0": {"w": jnp.arange(6, dtype=jnp.float32).reshape(2, 3) / 7, "b": jnp.full((3,), -0.1, jnp.float32)}
  }
  opt_state = optax.adam(1e-3).init(params)
  return _State(
    params=params,
    opt_state=opt_state,
    step=jnp.int32(17),
    rng=jax.random.PRNGKey(3),
    typed_key=jax.random.key(5),
    extra=(np.arange(4, dtype=np.int64), jnp.ones((2,), jnp.bfloat16), 3, 0.25, True),
  )


def _assert_bitwise_equal(a, b):
  la, ta = jax.tree_util.tree_flatten(a)
  lb, tb = jax.tree_util.tree_flatten(b)
  assert ta == tb
  for x, y in zip(la, lb):
    assert type(x) is type(y) or (isinstance(x, jax.Array) and isinstance(y, jax.Array))
    if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
      assert x.dtype == y.dtype
      x, y = jax.random.key_data(x), jax.random.key_data(y)
    x, y = np.asarray(x), np.asarray(y)
    assert x.dtype == y.dtype and x.shape == y.shape
    assert x.tobytes() == y.tobytes()


def test_checkpoint_round_trip_is_exact(tmp_path):
  tree = _tree()
  # Perturb the optimiser state so it is not all zeros.
  grads = jax.tree_util.tree_map(lambda p: p * 0.3 + 1e-7, tree.params)
  _, opt_state = optax.adam(1e-3).update(grads, tree.opt_state, tree.params)
  tree = tree._replace(opt_state=opt_state)
  state = {"step": 17, "evaluations": [{"step": 10, "mean_return": 0.1 + 0.2}], "nan": float("nan")}
  path = checkpointing.save(tmp_path, 17, tree, state)
  assert path == checkpointing.latest_checkpoint(tmp_path)
  restored = checkpointing.restore(path)
  _assert_bitwise_equal(restored.tree, tree)
  assert isinstance(restored.tree, _State) and restored.step == 17
  assert restored.state["evaluations"] == state["evaluations"] and np.isnan(restored.state["nan"])
  # With a template: same result, and a mismatching template is refused.
  _assert_bitwise_equal(checkpointing.restore(tmp_path, like=_tree()).tree, tree)
  with pytest.raises(ValueError, match="does not match"):
    checkpointing.restore(path, like={"params": tree.params})


def test_latest_checkpoint_ignores_partial_writes_and_keeps_the_last_n(tmp_path):
  tree = {"w": jnp.ones((3,))}
  for step in (10, 20, 30, 40):
    scaled = jax.tree_util.tree_map(lambda x: x * step, tree)
    checkpointing.save(tmp_path, step, scaled, {"step": step}, keep=2)
  assert [p.name for p in checkpointing.list_checkpoints(tmp_path)] == ["ckpt_0000000030", "ckpt_0000000040"]
  # A writer killed half-way leaves a temp dir and maybe a step dir without the COMPLETE marker.
  partial = tmp_path / ".tmp-ckpt_0000000050-123-abcd"
  partial.mkdir()
  (partial / "arrays.npz").write_bytes(b"garbage")
  unfinished = tmp_path / "ckpt_0000000060"
  unfinished.mkdir()
  (unfinished / "tree.json").write_text("{")
  latest = checkpointing.latest_checkpoint(tmp_path)
  assert latest.name == "ckpt_0000000040"
  np.testing.assert_array_equal(checkpointing.restore(tmp_path).tree["w"], np.full(3, 40.0))
  # A stale pointer (its directory gone) falls back to the newest complete directory.
  (tmp_path / "latest").write_text("ckpt_0000000099")
  assert checkpointing.latest_checkpoint(tmp_path).name == "ckpt_0000000040"
  # The next save clears the temp leftovers and re-saving a step replaces it.
  checkpointing.save(tmp_path, 40, {"w": jnp.zeros((3,))}, {"step": 40}, keep=2)
  assert not partial.exists()
  np.testing.assert_array_equal(checkpointing.restore(tmp_path).tree["w"], np.zeros(3))
  assert checkpointing.latest_checkpoint(tmp_path / "nothing_here") is None


_WRITER = r"""
import sys, numpy as np
from rbve.experiments import checkpointing
root = sys.argv[1]
step = 0
print("ready", flush=True)
while True:
  step += 1
  tree = {"a": np.full((200_000,), step, np.int64), "b": np.full((50_000,), -step, np.int32)}
  checkpointing.save(root, step, tree, {"step": step}, keep=2)
"""


def test_a_writer_killed_at_any_moment_leaves_a_readable_checkpoint(tmp_path):
  proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(tmp_path)], stdout=subprocess.PIPE, text=True)
  try:
    assert proc.stdout.readline().strip() == "ready"
    deadline = time.time() + 60
    while checkpointing.latest_checkpoint(tmp_path) is None and time.time() < deadline:
      time.sleep(0.05)
    time.sleep(0.7)
  finally:
    proc.send_signal(signal.SIGKILL)
    proc.wait()
  restored = checkpointing.restore(tmp_path)
  step = restored.step
  assert step >= 1 and restored.state == {"step": step}
  np.testing.assert_array_equal(restored.tree["a"], np.full((200_000,), step, np.int64))
  np.testing.assert_array_equal(restored.tree["b"], np.full((50_000,), -step, np.int32))


# ------------------------------------------------------------------------------------------------
# CSV logger


def test_csv_logger_truncates_rows_after_the_restored_step(tmp_path):
  log = exp_logging.CsvLogger(tmp_path / "eval.csv")
  for step in (0, 100, 200, 300):
    log.write({"step": step, "mean_return": step / 3})
  assert log.num_rows == 4
  again = exp_logging.CsvLogger(tmp_path / "eval.csv")
  assert again.truncate(150) == 2
  again.write({"step": 200, "mean_return": 200 / 3, "new_field": 1})
  rows = again.read()
  assert [r["step"] for r in rows] == ["0", "100", "200"]
  assert float(rows[1]["mean_return"]) == 100 / 3  # repr round-trips exactly
  assert rows[0]["new_field"] == "" and rows[2]["new_field"] == "1"
  assert again.truncate(-1) == 0 and again.read() == []


# ------------------------------------------------------------------------------------------------
# The runner on a small real catch dataset


def tracking_action(observation: np.ndarray) -> int:
  board = observation.reshape(10, 5)
  ball, paddle = int(np.argmax(board[:-1].max(axis=0))), int(np.argmax(board[-1]))
  return int(np.sign(ball - paddle)) + 1


def write_catch_dataset(path, episodes: int, epsilon: float, seed: int):
  """Plays real bsuite catch with an epsilon-noisy ball-tracking behaviour and writes it as RLDS."""
  from rbve.datasets import write_rlds
  from rbve.datasets.rlds_writer import episode_from_steps
  from rbve.environments import bsuite_envs

  env = bsuite_envs.make_environment("catch", seed=seed)
  rng = np.random.default_rng(seed)
  out = []
  for e in range(episodes):
    ts = env.reset()
    obs, actions, rewards, discounts = [ts.observation], [], [], []
    while not ts.last():
      a = int(rng.integers(3)) if rng.random() < epsilon else tracking_action(ts.observation)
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
    metadata={"task": "catch", "num_actions": 3, "behaviour": f"tracking, epsilon={epsilon}"},
    name="test_catch",
  )


@pytest.fixture(scope="module")
def catch_dataset(tmp_path_factory):
  path = tmp_path_factory.mktemp("data") / "catch"
  return write_catch_dataset(path, episodes=150, epsilon=0.5, seed=0)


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


def read_csv(path):
  return path.read_text()


def test_same_seed_same_numbers(catch_dataset, tmp_path):
  a = run_experiment(small_config(catch_dataset, tmp_path / "a"))
  b = run_experiment(small_config(catch_dataset, tmp_path / "b"))
  assert a.completed and a.final_step == 600 and a.resumed_from is None
  _assert_bitwise_equal(a.state, b.state)
  assert a.evaluations == b.evaluations and [e["step"] for e in a.evaluations] == [200, 400, 600]
  for name in ("train.csv", "eval.csv"):
    assert read_csv(tmp_path / "a" / "logs" / name) == read_csv(tmp_path / "b" / "logs" / name)
  assert len((tmp_path / "a" / "logs" / "train.csv").read_text().splitlines()) == 1 + 6
  other = run_experiment(small_config(catch_dataset, None, seed=1))
  assert not np.array_equal(
    np.asarray(jax.tree_util.tree_leaves(other.state.params)[0]),
    np.asarray(jax.tree_util.tree_leaves(a.state.params)[0]),
  )
  # The final score averages the evaluations in the last score_window of training (D.1.1).
  assert a.final_score == a.evaluations[-1]["mean_return"]
  wide = final_score(a.evaluations, 600, 0.5)
  assert wide == pytest.approx(np.mean([e["mean_return"] for e in a.evaluations[1:]]))
  summary = json.loads((tmp_path / "a" / "experiment.json").read_text())
  assert summary["final_score"] == a.final_score and summary["final_step"] == 600


def test_gradient_diagnostics_are_for_long_runs_and_change_no_number(catch_dataset, tmp_path):
  """gradient_diagnostics=None: on for runs of at least GRADIENT_DIAGNOSTICS_MIN_STEPS updates in calls of
  at least GRADIENT_DIAGNOSTICS_MIN_K, off otherwise; forced on, a short run logs each part's gradient norm
  and share, and every other column, the evaluations and the state are those without."""
  long, k = GRADIENT_DIAGNOSTICS_MIN_STEPS, GRADIENT_DIAGNOSTICS_MIN_K
  assert small_config(catch_dataset).learner_diagnostics(100) is False  # 600 updates
  assert small_config(catch_dataset, num_steps=long).learner_diagnostics(k) is None  # where the loss has parts
  assert small_config(catch_dataset, num_steps=long).learner_diagnostics(k - 1) is False
  assert small_config(catch_dataset, num_steps=long - 100).learner_diagnostics(k) is False
  assert small_config(catch_dataset, gradient_diagnostics=True).learner_diagnostics(1) is True
  assert small_config(catch_dataset, gradient_diagnostics=False, num_steps=10**6).learner_diagnostics(k) is False
  with pytest.raises(ConfigError, match="gradient_diagnostics must be True, False or None, got 'yes'"):
    small_config(catch_dataset, gradient_diagnostics="yes").validate()
  from rbve.experiments.plan import prepare

  assert prepare(small_config(catch_dataset, agent="BR", num_steps=long)).learner.gradient_diagnostics
  assert not prepare(small_config(catch_dataset, agent="BR", num_steps=long - 100)).learner.gradient_diagnostics
  plain = run_experiment(small_config(catch_dataset, tmp_path / "plain", agent="BR"))
  forced = run_experiment(small_config(catch_dataset, tmp_path / "forced", agent="BR", gradient_diagnostics=True))

  def rows(run: str, name: str) -> list[dict[str, str]]:
    with (tmp_path / run / "logs" / name).open(newline="") as f:
      return list(csv.DictReader(f))

  without, with_ = rows("plain", "train.csv"), rows("forced", "train.csv")
  assert len(without) == len(with_) == 6 and not any(k.endswith("_grad_share") for k in without[0])
  for a, b in zip(without, with_):
    assert {k: b[k] for k in a} == a
    shares = float(b["td_loss_grad_share"]) + float(b["ranking_loss_grad_share"])
    assert 0.0 < float(b["ranking_loss_grad_share"]) < 1.0 and shares == pytest.approx(1.0, abs=1e-6)
  assert rows("plain", "eval.csv") == rows("forced", "eval.csv")
  _assert_bitwise_equal(plain.state, forced.state)
  from rbve.experiments import restore

  # restoring a run in the process that trained it reuses the run's program (its learner, compiled policy),
  # short or long
  learner = prepare(small_config(catch_dataset, tmp_path / "plain", agent="BR")).learner
  assert restore.restore_agent(tmp_path / "plain").learner is learner and not learner.gradient_diagnostics
  paused = small_config(catch_dataset, tmp_path / "long", agent="BR", num_steps=long)
  run_experiment(paused, stop_after=200)
  learner = prepare(paused).learner
  assert restore.restore_agent(tmp_path / "long").learner is learner and learner.gradient_diagnostics


class Killed(Exception):
  pass


def test_interrupted_and_resumed_equals_uninterrupted(catch_dataset, tmp_path):
  config = dict(agent="BRr", tensorboard=True)  # BRr: alpha, its optimiser and target in the state
  whole = run_experiment(small_config(catch_dataset, tmp_path / "whole", **config))

  # Killed after step 500: the newest checkpoint is step 400; rows for 500 were already written.
  def kill(step, state):
    if step == 500:
      raise Killed()

  with pytest.raises(Killed):
    run_experiment(small_config(catch_dataset, tmp_path / "killed", **config), callbacks=[kill])
  latest = checkpointing.latest_checkpoint(tmp_path / "killed" / "checkpoints")
  assert latest.name == "ckpt_0000000400"
  assert "500," in (tmp_path / "killed" / "logs" / "train.csv").read_text()
  resumed = run_experiment(small_config(catch_dataset, tmp_path / "killed", **config))
  assert resumed.resumed_from == 400 and resumed.completed

  # Paused with stop_after between checkpoints, then continued by the same call without it.
  paused = run_experiment(small_config(catch_dataset, tmp_path / "paused", **config), stop_after=300)
  assert not paused.completed and paused.final_step == 300
  continued = run_experiment(small_config(catch_dataset, tmp_path / "paused", **config))
  assert continued.resumed_from == 300

  for run, name in ((resumed, "killed"), (continued, "paused")):
    _assert_bitwise_equal(run.state, whole.state)
    assert run.evaluations == whole.evaluations
    for csv_name in ("train.csv", "eval.csv"):
      expected = read_csv(tmp_path / "whole" / "logs" / csv_name)
      assert read_csv(tmp_path / name / "logs" / csv_name) == expected
  assert list((tmp_path / "whole" / "logs" / "tensorboard").glob("events.out.tfevents.*"))

  # Starting a finished run again changes nothing and trains nothing.
  again = run_experiment(small_config(catch_dataset, tmp_path / "whole", **config))
  assert again.resumed_from == 600 and again.evaluations == whole.evaluations
  _assert_bitwise_equal(again.state, whole.state)
  # A different configuration in the same workdir is refused.
  with pytest.raises(ConfigError, match="different configuration"):
    run_experiment(small_config(catch_dataset, tmp_path / "whole", agent="BRr", seed=3))


def test_configuration_errors_are_clear(catch_dataset, tmp_path):
  with pytest.raises(ConfigError, match="unknown agent 'XYZ'"):
    run_experiment(small_config(catch_dataset, agent="XYZ"))
  with pytest.raises(ConfigError, match="does not exist"):
    run_experiment(small_config(tmp_path / "no_such_dataset"))
  message = "num_steps=650 is not a multiple of the agent's updates_per_call=100"
  with pytest.raises(ConfigError, match=message):
    run_experiment(small_config(catch_dataset, num_steps=650))
  with pytest.raises(ConfigError, match="does not fit task 'cartpole'"):
    run_experiment(small_config(catch_dataset, task="cartpole"))
  with pytest.raises(ConfigError, match="unknown task"):
    run_experiment(small_config(catch_dataset, task="pong"))
  with pytest.raises(ConfigError, match="needs a dataset"):
    ExperimentConfig(agent="B").validate()
  with pytest.raises(ConfigError, match="\\['checkpoints'\\] are not options of loader 'rlds': it takes discount"):
    small_config(catch_dataset, load_kwargs={"checkpoints": [0]}).validate()
  with pytest.raises(ConfigError, match="fraction=1.5: expected 0 < fraction <= 1"):
    small_config(catch_dataset, load_kwargs={"fraction": 1.5}).validate()
  with pytest.raises(ConfigError, match="return_bin='top' \\(rlu_atari\\)"):
    small_config(catch_dataset, loader="rlu_atari", load_kwargs={"return_bin": "top"}).validate()
  small_config(catch_dataset, loader="rlu_atari", load_kwargs={"checkpoints": [0]}).validate()
  with pytest.raises(ConfigError, match="loader 'tfrecord': expected one of rlds, rlu_atari"):
    small_config(catch_dataset, loader="tfrecord").validate()
  with pytest.raises(ConfigError, match="eval_envs must be a positive integer"):
    small_config(catch_dataset, eval_envs=0).validate()
  # Without an explicit updates_per_call, K is the largest common divisor of the cadences up to
  # the default.
  auto = ExperimentConfig(agent="B", dataset=str(catch_dataset), num_steps=3000, eval_every=1500)
  assert choose_updates_per_call(auto, None, 1000) == 750
  assert choose_updates_per_call(auto.replace(log_every=100), None, 1000) == 100


def test_lockstep_evaluation_is_seeded_and_differs_from_sequential_only_in_play(catch_dataset):
  """eval_envs = 4: the same config gives the same evaluations; the trained parameters are those
  of the sequential evaluation's run (evaluation never touches training)."""
  cfg = small_config(catch_dataset, num_steps=200, eval_every=200, eval_episodes=8)
  a = run_experiment(cfg.replace(eval_envs=4))
  b = run_experiment(cfg.replace(eval_envs=4))
  seq = run_experiment(cfg)
  assert a.evaluations == b.evaluations and a.evaluations[0]["episodes"] == 8
  _assert_bitwise_equal(a.state, seq.state)


def test_a_run_directory_of_an_older_version_is_refused_with_the_file_and_the_fix(catch_dataset, tmp_path):
  """Checkpoints without run.json (rbve before run records), or a record of another format version:
  a RunRecordError naming the file and the fix, not a traceback; the record lists every field."""
  from rbve.errors import RunRecordError
  from rbve.experiments import restore

  cfg = small_config(catch_dataset, tmp_path / "run", num_steps=200)
  run_experiment(cfg)
  record = json.loads((tmp_path / "run" / "run.json").read_text())
  assert record["format"] == "rbve.run" and record["version"] == 2
  assert record["agent"]["name"] == "B" and record["agent"]["target_update_period"] == 250
  assert record["agent"]["hidden_sizes"] == [56, 56] and "ranking_margin" in record["agent"]
  assert record["environment_spec"] == {"observation_shape": [50], "observation_dtype": "float32", "num_actions": 3}
  assert record["data"]["loader"] == "rlds" and record["evaluation"]["task"] == "catch"
  assert record["training"] == {"seed": 0, "num_steps": 200, "updates_per_call": 100, "traced": []}
  # a version-1 record (before plans: no training.traced) is still read, and the run resumes from it
  v1 = dict(record, version=1, training={k: v for k, v in record["training"].items() if k != "traced"})
  (tmp_path / "run" / "run.json").write_text(json.dumps(v1))
  assert restore.read_record(tmp_path / "run")["training"]["traced"] == []
  assert restore.restore_agent(tmp_path / "run").step == 200
  assert run_experiment(cfg.replace(num_steps=300)).resumed_from == 200
  (tmp_path / "run" / "run.json").write_text(json.dumps(dict(record, version=0)))
  with pytest.raises(RunRecordError, match="run.json: run record version 0.*Retrain"):
    run_experiment(cfg)
  with pytest.raises(RunRecordError, match="version 0"):
    restore.restore_agent(tmp_path / "run")
  (tmp_path / "run" / "run.json").unlink()
  with pytest.raises(RunRecordError, match="run.json: no run record.*retrain"):
    run_experiment(cfg)
  with pytest.raises(RunRecordError, match="no run record"):
    restore.restore_agent(tmp_path / "run" / "checkpoints")


@pytest.mark.parametrize("agent", ["BR", "BRr"])
def test_br_and_brr_beat_a_random_policy_on_catch(catch_dataset, agent):
  random_score = (
    actors.EvaluatorActor(actors.random_policy(3), environments.environment_factory("catch"))
    .run_episodes(None, 100, seed=0)
    .mean_return
  )
  assert random_score < -0.3
  result = run_experiment(
    ExperimentConfig(
      agent=agent,
      dataset=str(catch_dataset),
      task="catch",
      num_steps=8000,
      eval_every=4000,
      eval_episodes=50,
      progress=False,
      tensorboard=False,
      seed=0,
    )
  )
  scores = [(e["step"], e["mean_return"]) for e in result.evaluations]
  assert result.final_score >= 0.6 and result.final_score > random_score + 1.0, (agent, scores)


def test_streaming_runs_learn_catch(catch_dataset, tmp_path):
  """config.streaming reads through the tf.data iterator (update_batches) instead of a device store; that
  a streaming run gives the same numbers again is the resume test's below (bitwise against a whole run)."""
  cfg = ExperimentConfig(
    agent="BR",
    dataset=str(catch_dataset),
    task="catch",
    num_steps=3000,
    eval_every=1500,
    eval_episodes=40,
    progress=False,
    tensorboard=False,
    seed=0,
    streaming=True,
    shuffle_buffer=2000,
    agent_overrides={"updates_per_call": 500},
  )
  a = run_experiment(cfg.replace(workdir=str(tmp_path / "a")))
  assert a.final_step == 3000 and a.final_score >= 0.6, a.evaluations
  with pytest.raises(ConfigError, match="different configuration"):
    run_experiment(cfg.replace(workdir=str(tmp_path / "a"), streaming=False, num_steps=9000))


def test_a_resumed_streaming_run_reads_the_batches_of_an_uninterrupted_one(catch_dataset, tmp_path):
  """Each checkpoint of a streaming run holds the stream's position (tf.data iterator, shuffle
  buffer, generator), so killing and resuming it ends with the same numbers."""
  cfg = small_config(catch_dataset, agent="BR", streaming=True, shuffle_buffer=700)
  whole = run_experiment(cfg.replace(workdir=str(tmp_path / "whole")))

  def kill(step, state):
    if step == 500:
      raise Killed()

  with pytest.raises(Killed):
    run_experiment(cfg.replace(workdir=str(tmp_path / "killed")), callbacks=[kill])
  latest = checkpointing.latest_checkpoint(tmp_path / "killed" / "checkpoints")
  assert latest.name == "ckpt_0000000400"
  saved = latest / "stream"
  assert (saved / "buffer.npz").is_file() and (saved / "state.json").is_file()
  with np.load(saved / "buffer.npz") as buffer:
    assert buffer["buffer/action"].shape == (700,)  # the full buffer of transitions
  resumed = run_experiment(cfg.replace(workdir=str(tmp_path / "killed")))
  assert resumed.resumed_from == 400 and resumed.completed
  _assert_bitwise_equal(resumed.state, whole.state)
  assert resumed.evaluations == whole.evaluations
  # Without the saved position the stream restarts and the numbers differ (the test can fail).
  import shutil

  shutil.rmtree(saved)
  shutil.rmtree(tmp_path / "killed" / "checkpoints" / "ckpt_0000000600")  # back to step 400
  (tmp_path / "killed" / "checkpoints" / "latest").unlink()
  with pytest.warns(UserWarning, match="no saved stream position"):
    restarted = run_experiment(cfg.replace(workdir=str(tmp_path / "killed")))
  assert restarted.resumed_from == 400
  assert not np.array_equal(
    np.asarray(jax.tree_util.tree_leaves(restarted.state.params)[0]),
    np.asarray(jax.tree_util.tree_leaves(whole.state.params)[0]),
  )
  # The shuffle buffer is part of the stream's state: another size cannot resume it.
  with pytest.raises(ConfigError, match="different configuration"):
    run_experiment(cfg.replace(workdir=str(tmp_path / "whole"), shuffle_buffer=800))
