"""A trained policy leaves the library: rbve.load_policy acts (batched and unbatched, every action kind,
recurrent with its state), rollout plays dm_env and gymnasium environments, and `rbve export` writes
StableHLO and SavedModel files that a process without rbve reloads and that act as the restored
agent does on the run's own dataset: a bsuite run, an Atari (Nature-DQN) run, a float-action run, a
recurrent run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import rbve
from rbve import cli
from rbve.agents.config import AgentConfig
from rbve.datasets import loaders
from rbve.datasets import options as options_lib
from rbve.errors import ConfigError
from rbve.experiments.config import ExperimentConfig
from rbve.experiments.run import run_experiment

_LOADER = r"""
import json, sys, traceback
sys.modules["rbve"] = None  # rbve must not be needed: importing it now raises ImportError
fmt = sys.argv[1]
import numpy as np
if fmt == "stablehlo":
  sys.modules["tensorflow"] = None
  import jax
else:
  sys.modules["jax"] = None
  import tensorflow as tf
for line in sys.stdin:
  d, inputs_path, out_path = json.loads(line)
  try:
    spec = json.load(open(d + "/spec.json"))
    inputs = np.load(inputs_path)
    args = [inputs[s["name"]] for s in spec["inputs"]]
    if fmt == "stablehlo":
      out = jax.export.deserialize(open(d + "/policy.stablehlo", "rb").read()).call(*args)
    else:
      out = tf.saved_model.load(d).greedy(*args)
    flat = {k: np.asarray(v) for k, v in out.items() if k != "state"}
    flat.update({f"state_{i}": np.asarray(x) for i, x in enumerate(out.get("state", []))})
    np.savez(out_path, **flat)
    reply = {"ok": True}
  except Exception:
    reply = {"ok": False, "error": traceback.format_exc()}
  print("RELOADED " + json.dumps(reply), flush=True)
"""


class Reloaders:
  """One process per format, started on first use and kept for the module, that has neither rbve nor
  the other format's runtime (JAX for SavedModel, TensorFlow for StableHLO) and reloads every export it
  is sent: what a user's serving process does, without an interpreter start-up per export."""

  def __init__(self, log_dir: Path):
    self.log_dir, self.procs = log_dir, {}

  def __call__(self, fmt: str, directory: Path, inputs: dict, tmp_path: Path) -> dict:
    np.savez(tmp_path / "inputs.npz", **inputs)
    proc = self.procs.get(fmt)
    if proc is None:
      log = open(self.log_dir / f"{fmt}.stderr", "w+")
      proc = subprocess.Popen(
        [sys.executable, "-c", _LOADER, fmt], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, text=True
      )
      proc.log = log
      self.procs[fmt] = proc
    proc.stdin.write(json.dumps([str(directory), str(tmp_path / "inputs.npz"), str(tmp_path / "out.npz")]) + "\n")
    proc.stdin.flush()
    for line in proc.stdout:
      if line.startswith("RELOADED "):
        reply = json.loads(line[len("RELOADED ") :])
        assert reply["ok"], reply["error"]
        return dict(np.load(tmp_path / "out.npz"))
    proc.log.seek(0)
    raise AssertionError(f"the {fmt} reloader ended: {proc.log.read()[-3000:]}")

  def close(self):
    for proc in self.procs.values():
      proc.stdin.close()
      proc.wait(timeout=60)
      proc.log.close()


@pytest.fixture(scope="module")
def reload(tmp_path_factory):
  reloaders = Reloaders(tmp_path_factory.mktemp("reloaders"))
  yield reloaders
  reloaders.close()


def _observations(run: Path, count: int = 16) -> np.ndarray:
  """The first `count` observations of the run's own dataset, as its loader reads them."""
  record = json.loads((run / "run.json").read_text())
  data = record["data"]
  agent = AgentConfig.from_dict(record["agent"])
  options = options_lib.options_for(data["loader"], agent, data["load_kwargs"])
  store = loaders.get(data["loader"]).load(data["dataset"], options)
  if hasattr(store, "frames"):
    from rbve.datasets import device_store

    stored = device_store(store)
    batch = stored.gather(np.arange(min(count, stored.size)))
    return np.asarray(batch.observation)
  return np.asarray(store.observation[:count])


def _check_export(run: Path, tmp_path: Path, reload: Reloaders) -> None:
  policy = rbve.load_policy(run)
  obs = _observations(run)
  want = policy.act(obs)
  values = policy.values(obs) if policy.has_values else None
  for fmt in ("stablehlo", "savedmodel"):
    out = tmp_path / fmt
    assert cli.main(["export", "--run", str(run), "--format", fmt, "--out", str(out)]) == 0
    spec = json.loads((out / "spec.json").read_text())
    assert spec["inputs"][0]["shape"] == ["b", *obs.shape[1:]] and spec["step"] == policy.step
    got = reload(fmt, out, {"observation": obs}, tmp_path)
    if policy.continuous:  # an actor's float action: within float rounding (batched matmuls)
      np.testing.assert_allclose(got["action"], want, rtol=1e-5, atol=1e-6)
    else:
      np.testing.assert_array_equal(got["action"], want)
    if values is not None:
      np.testing.assert_allclose(got["values"], values, rtol=1e-5, atol=1e-5)
    else:
      assert "values" not in got


def _catch_config(tmp_path, agent, dataset, **changes):
  base = dict(
    agent=agent,
    dataset=str(dataset),
    task="catch",
    num_steps=200,
    eval_every=200,
    eval_episodes=2,
    seed=0,
    workdir=str(tmp_path / agent),
    progress=False,
    print_evaluations=False,
    tensorboard=False,
    agent_overrides={"updates_per_call": 100, "batch_size": 16},
  )
  base.update(changes)
  return ExperimentConfig(**base)


@pytest.fixture(scope="module")
def catch_dataset(tmp_path_factory):
  from rbve.datasets import bsuite_generation

  root = tmp_path_factory.mktemp("catch")
  return bsuite_generation.generate_dataset("catch", 0.2, 0, root / "ds", episodes=30, fraction=1.0, progress=False)


@pytest.mark.parametrize("agent", ["BRr", "IQN", "BC"])
def test_bsuite_policies_act_batched_and_unbatched_and_export(catch_dataset, tmp_path, agent, reload):
  run = Path(run_experiment(_catch_config(tmp_path, agent, catch_dataset)).config.workdir)
  policy = rbve.load_policy(run)
  obs = _observations(run, 8)
  batch = policy.act(obs)
  assert batch.shape == (8,) and batch.dtype == np.int32
  assert [policy.act(o) for o in obs] == batch.tolist()  # one at a time: the same greedy actions
  assert policy.act(obs, epsilon=1.0, key=__import__("jax").random.PRNGKey(3)).shape == (8,)
  if agent == "BC":
    with pytest.raises(ValueError, match="not action values"):
      policy.values(obs)
  else:
    q = policy.values(obs)
    assert q.shape == (8, 3)
    if agent != "IQN":  # greedy w.r.t. its values
      np.testing.assert_array_equal(np.argmax(q, axis=-1), batch)
  with pytest.raises(ConfigError, match="observation of shape"):
    policy.act(np.zeros(7, np.float32))
  from rbve.environments import bsuite_envs

  played = rbve.rollout(policy, bsuite_envs.make_environment("catch", seed=0), episodes=3)
  assert len(played) == 3 and all(p["length"] == 9 and p["return"] in (-1.0, 1.0) for p in played)
  if agent == "BRr":
    _check_export(run, tmp_path, reload)


def test_a_policy_plays_a_gymnasium_environment(catch_dataset, tmp_path):
  gymnasium = pytest.importorskip("gymnasium")
  run = Path(run_experiment(_catch_config(tmp_path, "DDQN", catch_dataset)).config.workdir)
  policy = rbve.load_policy(run)

  class GymCatch(gymnasium.Env):  # bsuite catch behind gymnasium's API
    observation_space = gymnasium.spaces.Box(0.0, 1.0, (50,), np.float32)
    action_space = gymnasium.spaces.Discrete(3)

    def reset(self, *, seed=None, options=None):
      from rbve.environments import bsuite_envs

      self.env = bsuite_envs.make_environment("catch", seed=seed or 0)
      return np.asarray(self.env.reset().observation, np.float32).reshape(50), {}

    def step(self, action):
      ts = self.env.step(int(action))
      return np.asarray(ts.observation, np.float32).reshape(50), float(ts.reward), ts.last(), False, {}

  played = rbve.rollout(policy, GymCatch(), episodes=2, seed=5)
  assert [p["length"] for p in played] == [9, 9]


def test_an_atari_nature_dqn_policy_exports(tmp_path, reload):
  from rbve.datasets import atari_generation

  data = tmp_path / "rlu"
  atari_generation.generate_dataset("pong", data, episodes=1, max_frames=80, seed=0)
  config = ExperimentConfig(
    agent="DDQN",
    dataset="rlu_atari/Pong_run_1",
    task="atari/Pong",
    loader="rlu_atari",
    load_kwargs={"data_dir": str(data)},
    num_steps=2,
    eval_every=2,
    eval_episodes=1,
    workdir=str(tmp_path / "pong"),
    progress=False,
    print_evaluations=False,
    tensorboard=False,
    agent_overrides={"batch_size": 4},
    task_kwargs={"max_frames": 40},
  )
  run = Path(run_experiment(config).config.workdir)
  policy = rbve.load_policy(run)
  assert policy.observation_shape == (84, 84, 4) and policy.observation_dtype == np.uint8
  _check_export(run, tmp_path, reload)


def test_float_action_policies_act_and_export(tmp_path, reload):
  pytest.importorskip("dm_control")
  from rbve.datasets import control_generation

  data = control_generation.generate_control_dataset(
    "point_mass", "easy", 3, tmp_path / "data", epsilon=0.5, seed=2, episode_steps=20
  )
  for agent in ("BR", "TD3BC"):
    config = ExperimentConfig(
      agent=agent,
      dataset=str(data),
      task="control/point_mass/easy",
      task_kwargs={"episode_steps": 20},
      loader="rlu_control",
      num_steps=20,
      eval_every=20,
      eval_episodes=1,
      workdir=str(tmp_path / agent),
      progress=False,
      print_evaluations=False,
      tensorboard=False,
      agent_overrides={"updates_per_call": 10, "batch_size": 16, "hidden_sizes": [16]},
    )
    run = Path(run_experiment(config).config.workdir)
    policy = rbve.load_policy(run)
    obs = _observations(run, 6)
    actions = policy.act(obs)
    assert actions.shape == (6, 2) and actions.dtype == np.float32 and policy.action_shape == (2,)
    assert np.all(actions >= -1.0) and np.all(actions <= 1.0)
    np.testing.assert_allclose(policy.act(obs[0]), actions[0], rtol=1e-5, atol=1e-6)
    values = policy.values(obs)
    assert values.shape == ((6, 2, 3) if agent == "BR" else (6,))
    _check_export(run, tmp_path / agent, reload)


def test_a_recurrent_policy_carries_its_state_and_exports(tmp_path, reload):
  from rbve.datasets import memory_generation

  data = memory_generation.ensure_dataset(0.1, 0, episodes=40, memory_length=3, root=tmp_path / "memory")
  config = ExperimentConfig(
    agent="BR",
    dataset=str(data),
    task="memory/3",
    loader="sequences",
    num_steps=20,
    eval_every=20,
    eval_episodes=2,
    workdir=str(tmp_path / "r"),
    progress=False,
    print_evaluations=False,
    tensorboard=False,
    agent_overrides={"updates_per_call": 10, "batch_size": 4},
  )
  run = Path(run_experiment(config).config.workdir)
  policy = rbve.load_policy(run)
  assert policy.recurrent
  with pytest.raises(ConfigError, match="needs its state"):
    policy.act(np.zeros(policy.observation_shape, np.float32))
  obs = np.random.default_rng(0).random((3, *policy.observation_shape)).astype(np.float32)
  state = policy.initial_state(3)
  a1, s1 = policy.act(obs, state=state, is_first=True)
  a2, s2 = policy.act(obs, state=s1, prev_action=a1, prev_reward=0.5)
  q, _ = policy.values(obs, state=s1, prev_action=a1, prev_reward=0.5)
  np.testing.assert_array_equal(np.argmax(q, axis=-1), a2)
  one, _ = policy.act(obs[0], state=policy.initial_state(), is_first=True)
  assert one == int(a1[0])  # one observation with its own state: the batch's first row
  from rbve.environments import environment_factory

  assert len(rbve.rollout(policy, environment_factory("memory/3")(0), episodes=2)) == 2
  leaves = __import__("jax").tree.leaves(s1)
  inputs = {
    "observation": obs,
    "prev_action": np.asarray(a1, np.int32),
    "prev_reward": np.full(3, 0.5, np.float32),
    "is_first": np.zeros(3, bool),
    **{f"state_{i}": np.asarray(x) for i, x in enumerate(leaves)},
  }
  for fmt in ("stablehlo", "savedmodel"):
    out = tmp_path / fmt
    assert cli.main(["export", "--run", str(run), "--format", fmt, "--out", str(out)]) == 0
    got = reload(fmt, out, inputs, tmp_path)
    np.testing.assert_array_equal(got["action"], a2)
    np.testing.assert_allclose(got["values"], q, rtol=1e-5, atol=1e-5)
    for i, x in enumerate(__import__("jax").tree.leaves(s2)):  # the state out equals the policy's next state
      np.testing.assert_allclose(got[f"state_{i}"], np.asarray(x), rtol=1e-5, atol=1e-6)
