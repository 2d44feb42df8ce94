"""A dm_env adapter over DeepMind Lab's Python module (`deepmind_lab`) with the R2D2 action set.

For users who have DeepMind Lab built; it is not exercised on machines without it (deepmind_lab is not
on PyPI: it is built from source with Bazel, see DeepMind Lab's repository, deepmind/lab on GitHub,
`python/pip_package`). The module is imported only when an environment is made, and a missing module
raises a ConfigError saying how to get it. The pure parts (action set, observation conversion) are
unit-tested; the stepping logic is tested against a stand-in module.

Action set: the 15 actions of R2D2 on DMLab (and of the RL Unplugged DMLab data, whose
`observations_action` are 15-way one-hots), over DMLab's 7 action dimensions in the order of
`lab.action_spec()`:
  (LOOK_LEFT_RIGHT_PIXELS_PER_FRAME, LOOK_DOWN_UP_PIXELS_PER_FRAME, STRAFE_LEFT_RIGHT, MOVE_BACK_FORWARD,
   FIRE, JUMP, CROUCH).
Compared with IMPALA's 9-action set it splits the look actions into small (10) and large (60) turns and
adds looking up and down; like it, it has no jump, crouch or idle action (see ACTION_NAMES). A positive
LOOK_DOWN_UP is labelled 'look down', as in the public DMLab action sets this one follows; names are
labels only: what must match the RLU data is the index order (actions are stored as indices 0..14).
Each action is repeated 4 times (`action_repeat`), rewards summed; at DMLab's default 60 frames/s that
gives the RLU episode lengths (seekavoid_arena_01: 20 s -> 300 actions, 301 observations; rooms_watermaze:
120 s -> 1800). Observations: RGB_INTERLEAVED at 96 x 72 (width x height) -> uint8 [72, 96, 3]; the
language INSTR observation, where a level has one, is dropped. Episodes end by time limit, so the last
timestep is a truncation (discount 1), as the RLU data records (is_terminal False).
"""

from __future__ import annotations

from typing import Any, Mapping

import dm_env
import numpy as np
from dm_env import specs

from rbve.errors import ConfigError

ACTION_DIMENSIONS = (
  "LOOK_LEFT_RIGHT_PIXELS_PER_FRAME",
  "LOOK_DOWN_UP_PIXELS_PER_FRAME",
  "STRAFE_LEFT_RIGHT",
  "MOVE_BACK_FORWARD",
  "FIRE",
  "JUMP",
  "CROUCH",
)
ACTION_SET: tuple[tuple[int, ...], ...] = (
  (0, 0, 0, 1, 0, 0, 0),  # forward
  (0, 0, 0, -1, 0, 0, 0),  # backward
  (0, 0, -1, 0, 0, 0, 0),  # strafe left
  (0, 0, 1, 0, 0, 0, 0),  # strafe right
  (-10, 0, 0, 0, 0, 0, 0),  # small look left
  (10, 0, 0, 0, 0, 0, 0),  # small look right
  (-60, 0, 0, 0, 0, 0, 0),  # large look left
  (60, 0, 0, 0, 0, 0, 0),  # large look right
  (0, 10, 0, 0, 0, 0, 0),  # look down
  (0, -10, 0, 0, 0, 0, 0),  # look up
  (-10, 0, 0, 1, 0, 0, 0),  # forward + small look left
  (10, 0, 0, 1, 0, 0, 0),  # forward + small look right
  (-60, 0, 0, 1, 0, 0, 0),  # forward + large look left
  (60, 0, 0, 1, 0, 0, 0),  # forward + large look right
  (0, 0, 0, 0, 1, 0, 0),  # fire
)
ACTION_NAMES = (
  "forward",
  "backward",
  "strafe_left",
  "strafe_right",
  "look_left_small",
  "look_right_small",
  "look_left_large",
  "look_right_large",
  "look_down",
  "look_up",
  "forward_look_left_small",
  "forward_look_right_small",
  "forward_look_left_large",
  "forward_look_right_large",
  "fire",
)
NUM_ACTIONS = len(ACTION_SET)
ACTION_REPEAT = 4
HEIGHT, WIDTH = 72, 96
OBSERVATION_SHAPE = (HEIGHT, WIDTH, 3)
RGB = "RGB_INTERLEAVED"
INSTRUCTION = "INSTR"
# DMLab-30 levels live below contributed/dmlab30/; seekavoid_arena_01 is one of DMLab's own levels.
LEVEL_SCRIPTS = {
  "seekavoid_arena_01": "seekavoid_arena_01",
  "explore_object_rewards_few": "contributed/dmlab30/explore_object_rewards_few",
  "explore_object_rewards_many": "contributed/dmlab30/explore_object_rewards_many",
  "rooms_select_nonmatching_object": "contributed/dmlab30/rooms_select_nonmatching_object",
  "rooms_watermaze": "contributed/dmlab30/rooms_watermaze",
}

_HOW_TO_GET = (
  "DeepMind Lab's Python module `deepmind_lab` is not installed (it is not on PyPI). Build it "
  "from DeepMind Lab's repository (deepmind/lab on GitHub) with Bazel: `bazel build -c opt "
  "//python/pip_package:build_pip_package`, run the built script to make a wheel, and pip "
  "install that wheel into this environment. The offline datasets (rlu_dmlab_*) do not need "
  "it: only evaluation in the live environment does."
)


def action_array(action: int) -> np.ndarray:
  """The DMLab action vector (np.intc [7]) of R2D2 action index `action` in 0..14."""
  a = int(action)
  if not 0 <= a < NUM_ACTIONS:
    raise ConfigError(f"DMLab action {action!r}: expected an index in 0..{NUM_ACTIONS - 1} of the R2D2 set")
  return np.asarray(ACTION_SET[a], np.intc)


def convert_observation(observations: Mapping[str, Any]) -> np.ndarray:
  """DMLab's observation dict -> uint8 pixels [72, 96, 3] (RGB_INTERLEAVED; INSTR and others dropped)."""
  if RGB not in observations:
    raise ConfigError(
      f"DMLab observations lack {RGB!r} (found {sorted(observations)}); make the Lab with observations=[{RGB!r}]"
    )
  pixels = np.asarray(observations[RGB])
  if pixels.shape != OBSERVATION_SHAPE:
    raise ConfigError(
      f"DMLab {RGB} has shape {pixels.shape}; expected {OBSERVATION_SHAPE} (config width={WIDTH}, height={HEIGHT})"
    )
  if pixels.dtype != np.uint8:
    if pixels.min() < 0 or pixels.max() > 255:
      raise ConfigError(f"DMLab {RGB} values outside [0, 255] (dtype {pixels.dtype})")
    pixels = pixels.astype(np.uint8)
  return np.ascontiguousarray(pixels)


def level_script(level: str) -> str:
  """The DMLab level script of a level name ('rooms_watermaze' -> 'contributed/dmlab30/rooms_watermaze')."""
  if level in LEVEL_SCRIPTS:
    return LEVEL_SCRIPTS[level]
  if "/" in level:  # a script path already
    return level
  return f"contributed/dmlab30/{level}"


def import_deepmind_lab():
  try:
    import deepmind_lab  # type: ignore[import-not-found]
  except ImportError as e:
    raise ConfigError(_HOW_TO_GET) from e
  return deepmind_lab


class DMLabEnvironment(dm_env.Environment):
  """dm_env over `deepmind_lab.Lab`: R2D2 actions (15), action repeat 4, uint8 [72, 96, 3] pixels.

  `lab_module` replaces the `deepmind_lab` module (tests pass a stand-in); `config` adds Lab settings.
  """

  def __init__(
    self,
    level: str,
    *,
    seed: int = 0,
    action_repeat: int = ACTION_REPEAT,
    renderer: str = "hardware",
    config: Mapping[str, str] | None = None,
    lab_module: Any = None,
  ):
    if int(action_repeat) < 1:
      raise ConfigError(f"action_repeat={action_repeat}: expected >= 1")
    lab = lab_module if lab_module is not None else import_deepmind_lab()
    settings = {"width": str(WIDTH), "height": str(HEIGHT)}
    settings.update({k: str(v) for k, v in (config or {}).items()})
    self._lab = lab.Lab(level_script(level), [RGB], config=settings, renderer=renderer)
    self._level = level
    self._action_repeat = int(action_repeat)
    self._rng = np.random.default_rng(seed)
    self._last = np.zeros(OBSERVATION_SHAPE, np.uint8)
    self._needs_reset = True

  def reset(self) -> dm_env.TimeStep:
    self._lab.reset(seed=int(self._rng.integers(2**31 - 1)))
    self._last = convert_observation(self._lab.observations())
    self._needs_reset = False
    return dm_env.restart(self._last)

  def step(self, action: Any) -> dm_env.TimeStep:
    if self._needs_reset:
      return self.reset()
    reward = float(self._lab.step(action_array(action), num_steps=self._action_repeat))
    if not self._lab.is_running():  # time limit: no observation past the end, keep the last one
      self._needs_reset = True
      return dm_env.truncation(reward, self._last)
    self._last = convert_observation(self._lab.observations())
    return dm_env.transition(reward, self._last)

  def observation_spec(self) -> specs.Array:
    return specs.Array(OBSERVATION_SHAPE, np.uint8, "pixels")

  def action_spec(self) -> specs.DiscreteArray:
    return specs.DiscreteArray(NUM_ACTIONS, name="action")

  def close(self) -> None:
    close = getattr(self._lab, "close", None)
    if close is not None:
      close()
