"""dm-control through dm_env: the control-suite protocol (1000 steps, the suite's reward), the fixed key
order of the flattened observation, seeded determinism and the task registry."""

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "disable")  # no display here; nothing is rendered
pytest.importorskip("dm_control")

from dm_control import suite  # noqa: E402

from rbve.environments import control_envs as C  # noqa: E402
from rbve.environments.bsuite_envs import ENV_STREAM, derived_seed  # noqa: E402
from rbve.environments.tasks import environment_factory  # noqa: E402
from rbve.errors import ConfigError  # noqa: E402


def play(env, seed, episodes=1):
  """Returns, lengths and last discounts of `episodes` episodes of a seeded uniform random policy."""
  rng = np.random.default_rng(seed)
  spec = env.action_spec()
  out = []
  for _ in range(episodes):
    ts = env.reset()
    total, n = 0.0, 0
    while not ts.last():
      ts = env.step(rng.uniform(spec.minimum, spec.maximum).astype(np.float32))
      assert 0.0 <= ts.reward <= 1.0
      total += ts.reward
      n += 1
    out.append((total, n, ts.discount))
  return out


def test_protocol_is_1000_steps_truncated_with_the_suite_reward():
  env = environment_factory("control/cartpole/swingup")(0)
  ((ret, length, discount),) = play(env, seed=1)
  assert length == C.EPISODE_STEPS == 1000 and discount == 1.0
  assert env.observation_spec().shape == (5,) and env.observation_spec().dtype == np.float32
  assert env.action_spec().shape == (1,) and env.action_spec().minimum[0] == -1.0
  assert 0.0 < ret < 1000.0


def test_same_seed_same_returns_other_seed_other_returns():
  make = environment_factory("control/cartpole/swingup")
  a = play(make(3), seed=7, episodes=2)
  b = play(make(3), seed=7, episodes=2)
  c = play(make(4), seed=7, episodes=2)
  assert a == b
  assert a[0][0] != a[1][0]  # successive resets draw new initial states
  assert a[0][0] != c[0][0]


def test_observation_is_the_suite_dict_flattened_in_sorted_key_order():
  env = C.ControlEnvironment("walker", "walk", seed=5)
  raw = suite.load("walker", "walk", task_kwargs={"random": derived_seed(5, ENV_STREAM)}).reset().observation
  assert list(raw) == ["orientations", "height", "velocity"]  # the suite's own order ...
  assert env.observation_keys == ["height", "orientations", "velocity"]  # ... is not the one used
  assert env.flat_sizes == {"height": 1, "orientations": 14, "velocity": 9}
  expected = np.concatenate([np.ravel(raw[k]) for k in sorted(raw)]).astype(np.float32)
  np.testing.assert_array_equal(env.reset().observation, expected)


def test_names_actions_are_clipped_and_errors_are_clear():
  assert C.split_task("manipulator_insert_ball") == ("manipulator", "insert_ball")
  assert C.split_task("control/ball_in_cup/catch") == ("ball_in_cup", "catch")
  assert all(C.split_task(c) for c in C.RLU_CONFIGS)
  with pytest.raises(ConfigError, match="unknown control task"):
    environment_factory("control/cartpole/swingdown")(0)
  env = C.make_environment("cartpole/swingup", seed=0, episode_steps=3)
  env.reset()
  env.step(np.array([5.0], np.float32))
  np.testing.assert_array_equal(env.last_action, [1.0])
  env.step([0.0])
  assert env.step([0.0]).last()
