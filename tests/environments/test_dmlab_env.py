"""The DMLab adapter's pure parts, and its stepping logic against a stand-in deepmind_lab module."""

import importlib.util
import types

import numpy as np
import pytest

from rbve.environments import dmlab_env as E
from rbve.errors import ConfigError


def test_action_set_is_the_15_action_r2d2_set():
  assert E.NUM_ACTIONS == 15 and len(E.ACTION_NAMES) == 15 and len(set(E.ACTION_SET)) == 15
  assert all(len(a) == 7 for a in E.ACTION_SET)
  np.testing.assert_array_equal(E.action_array(0), [0, 0, 0, 1, 0, 0, 0])  # forward
  np.testing.assert_array_equal(E.action_array(7), [60, 0, 0, 0, 0, 0, 0])  # large look right
  np.testing.assert_array_equal(E.action_array(8), [0, 10, 0, 0, 0, 0, 0])  # look down
  np.testing.assert_array_equal(E.action_array(12), [-60, 0, 0, 1, 0, 0, 0])  # forward + large left
  np.testing.assert_array_equal(E.action_array(14), [0, 0, 0, 0, 1, 0, 0])  # fire
  assert E.action_array(3).dtype == np.intc
  # No jump or crouch, no idle action.
  assert all(a[5] == 0 and a[6] == 0 and any(a) for a in E.ACTION_SET)
  with pytest.raises(ConfigError):
    E.action_array(15)


def test_observation_conversion_keeps_rgb_and_drops_the_instruction():
  pixels = np.arange(72 * 96 * 3).reshape(72, 96, 3) % 256
  out = E.convert_observation({"RGB_INTERLEAVED": pixels.astype(np.int32), "INSTR": "go left"})
  assert out.dtype == np.uint8 and out.shape == (72, 96, 3)
  np.testing.assert_array_equal(out, pixels)
  with pytest.raises(ConfigError, match="shape"):
    E.convert_observation({"RGB_INTERLEAVED": np.zeros((84, 84, 3), np.uint8)})
  with pytest.raises(ConfigError, match="lack"):
    E.convert_observation({"INSTR": "x"})
  assert E.level_script("rooms_watermaze") == "contributed/dmlab30/rooms_watermaze"
  assert E.level_script("seekavoid_arena_01") == "seekavoid_arena_01"


class FakeLab:
  """Stand-in for deepmind_lab.Lab: 3 agent steps per episode, reward = frames stepped."""

  made: list = []

  def __init__(self, level, observations, config, renderer):
    FakeLab.made.append((level, tuple(observations), dict(config), renderer))
    self.frames = 0
    self.steps = []

  def reset(self, seed):
    self.frames = 0

  def is_running(self):
    return self.frames < 12

  def observations(self):
    if not self.is_running():
      raise RuntimeError("no observations after the episode ended")
    return {"RGB_INTERLEAVED": np.full((72, 96, 3), self.frames, np.uint8), "INSTR": "x"}

  def step(self, action, num_steps):
    assert action.dtype == np.intc and action.shape == (7,)
    self.steps.append(action.copy())
    self.frames += num_steps
    return float(num_steps)


def test_environment_loop_repeats_actions_and_truncates_at_the_time_limit():
  fake = types.SimpleNamespace(Lab=FakeLab)
  env = E.DMLabEnvironment("rooms_watermaze", seed=3, lab_module=fake)
  level, observations, config, _ = FakeLab.made[-1]
  assert level == "contributed/dmlab30/rooms_watermaze" and observations == ("RGB_INTERLEAVED",)
  assert config["width"] == "96" and config["height"] == "72"
  ts = env.reset()
  assert ts.first() and ts.observation.shape == (72, 96, 3) and int(ts.observation[0, 0, 0]) == 0
  ts = env.step(5)
  assert ts.reward == 4.0 and int(ts.observation[0, 0, 0]) == 4  # 4 frames per agent step
  np.testing.assert_array_equal(env._lab.steps[-1], E.ACTION_SET[5])
  ts = env.step(0)
  ts = env.step(0)
  assert ts.last() and ts.discount == 1.0  # time limit: truncation, not termination
  assert int(ts.observation[0, 0, 0]) == 8  # the last observation seen is repeated
  assert env.step(0).first()  # stepping after the end starts a new episode
  assert env.action_spec().num_values == 15


@pytest.mark.skipif(importlib.util.find_spec("deepmind_lab") is not None, reason="deepmind_lab is installed")
def test_missing_deepmind_lab_says_how_to_get_it():
  with pytest.raises(ConfigError, match="Bazel"):
    E.DMLabEnvironment("seekavoid_arena_01")
