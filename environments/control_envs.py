"""dm-control suite tasks as dm_env environments: the control-suite evaluation protocol.

  * a task is '<domain>/<task>' of `dm_control.suite` (e.g. 'cartpole/swingup'); RL Unplugged's config
    names ('cartpole_swingup', 'manipulator_insert_ball') resolve to the same (`split_task`);
  * episodes of exactly EPISODE_STEPS = 1000 steps: the suite runs without its own time limit and the
    episode is truncated here at step 1000 (step type LAST, discount 1, as the suite's time limit does); a
    task that terminates earlier ends with the suite's discount 0. Every benchmark task of the suite and of
    RL Unplugged is 1000 control steps at its own control timestep, so this is the suite's protocol;
  * the suite's own reward (in [0, 1] per step), unchanged; the score of a policy is the mean episode
    return over episodes;
  * the observation dict flattened to one float32 vector in sorted key order (rbve.environments.
    observation_keys; `ControlEnvironment.observation_keys` lists it, `flat_sizes` the entries per key);
  * actions: float vectors in the suite's action bounds (float32 BoundedArray spec); an action outside
    them is clipped to them before the step, and `last_action` holds what was executed;
  * seeded: the task's random state is derived from the seed (`derived_seed(seed, ENV_STREAM)`, as the
    bsuite environments do), so the same seed and actions give the same episodes bit for bit; successive
    resets draw new initial states from that state.

dm_control (and MuJoCo) come with the `control` extra; rendering is never used (MUJOCO_GL defaults to
'disable' here, so no display is needed).
"""

from __future__ import annotations

import os
from typing import Any

import dm_env
import numpy as np
from dm_env import specs

from rbve.environments.bsuite_envs import ENV_STREAM, derived_seed
from rbve.environments.observation_keys import flat_sizes, flatten_observation, observation_keys
from rbve.errors import ConfigError

CONTROL_PREFIX = "control/"
EPISODE_STEPS = 1000
# RL Unplugged's rlu_control_suite configs (TFDS), '<domain>_<task>'.
RLU_CONFIGS: tuple[str, ...] = (
  "cartpole_swingup",
  "cheetah_run",
  "finger_turn_hard",
  "fish_swim",
  "humanoid_run",
  "manipulator_insert_ball",
  "manipulator_insert_peg",
  "walker_stand",
  "walker_walk",
)
_INSTALL = "pip install -e '.[control]' (dm-control, which installs MuJoCo)"


def _suite():
  # rbve never renders: without a display GLFW would warn on import; a chosen backend is kept.
  os.environ.setdefault("MUJOCO_GL", "disable")
  try:
    from dm_control import suite  # optional heavy dependency (MuJoCo): the `control` extra
  except ImportError as e:
    raise ConfigError(f"the control-suite tasks need dm_control ({type(e).__name__}: {e}). Fix: {_INSTALL}") from None
  return suite


def suite_tasks() -> tuple[str, ...]:
  """Every '<domain>/<task>' of dm_control.suite."""
  return tuple(f"{d}/{t}" for d, t in _suite().ALL_TASKS)


def split_task(name: str) -> tuple[str, str]:
  """'cartpole/swingup', 'control/cartpole/swingup' or 'cartpole_swingup' -> ('cartpole', 'swingup')."""
  text = name[len(CONTROL_PREFIX) :] if name.startswith(CONTROL_PREFIX) else name
  pairs = [tuple(t.split("/")) for t in suite_tasks()]
  if "/" in text:
    pair = tuple(text.split("/", 1))
    if pair in pairs:
      return pair  # type: ignore[return-value]
  else:
    for d, t in pairs:
      if f"{d}_{t}" == text:
        return d, t
  raise ConfigError(
    f"unknown control task {name!r}: expected '<domain>/<task>' of dm_control.suite, e.g. "
    f"cartpole/swingup, or an RL Unplugged config such as cartpole_swingup (tasks: "
    f"{', '.join(suite_tasks())})"
  )


def rlu_config(domain: str, task: str) -> str:
  """('cartpole', 'swingup') -> 'cartpole_swingup', the rlu_control_suite config name."""
  return f"{domain}_{task}"


class ControlEnvironment(dm_env.Environment):
  """A dm_control.suite task under the protocol of the module docstring; flat float32 observations."""

  def __init__(self, domain: str, task: str, *, seed: int = 0, episode_steps: int = EPISODE_STEPS):
    suite = _suite()
    if int(episode_steps) != episode_steps or episode_steps < 1:
      raise ConfigError(f"episode_steps={episode_steps}: expected an integer >= 1")
    self.domain, self.task = split_task(f"{domain}/{task}")
    random = derived_seed(seed, ENV_STREAM)
    try:  # no time limit of the suite's own: the episode length is counted here
      self._env = suite.load(self.domain, self.task, task_kwargs={"random": random, "time_limit": float("inf")})
    except TypeError:  # a task without the time_limit argument keeps its own (no benchmark task)
      self._env = suite.load(self.domain, self.task, task_kwargs={"random": random})
    self._episode_steps = int(episode_steps)
    spec = self._env.action_spec()
    self._minimum = np.broadcast_to(np.asarray(spec.minimum, np.float32), spec.shape).copy()
    self._maximum = np.broadcast_to(np.asarray(spec.maximum, np.float32), spec.shape).copy()
    obs_spec = self._env.observation_spec()
    example = {k: np.zeros(v.shape, np.float32) for k, v in obs_spec.items()}
    self.observation_keys: list[str] = observation_keys(example)
    self.flat_sizes: dict[str, int] = flat_sizes(example, batched=False)
    self._obs_size = int(sum(self.flat_sizes.values()))
    self._t = 0
    self._needs_reset = True
    self.last_action: np.ndarray | None = None
    self.last_dict_observation: Any = None  # the suite's observation dict of the latest timestep

  def _flat(self, timestep: dm_env.TimeStep) -> dm_env.TimeStep:
    self.last_dict_observation = timestep.observation
    obs = flatten_observation(timestep.observation, f"{self.domain}/{self.task}", batched=False)
    return timestep._replace(observation=obs.astype(np.float32))

  def reset(self) -> dm_env.TimeStep:
    self._t = 0
    self._needs_reset = False
    self.last_action = None
    return self._flat(self._env.reset())

  def step(self, action: Any) -> dm_env.TimeStep:
    if self._needs_reset:
      return self.reset()
    action = np.asarray(action, np.float32).reshape(self._minimum.shape)
    action = np.clip(action, self._minimum, self._maximum)
    self.last_action = action
    timestep = self._env.step(action.astype(np.float64))
    self._t += 1
    if self._t >= self._episode_steps and not timestep.last():
      timestep = dm_env.truncation(timestep.reward, timestep.observation)
    timestep = self._flat(timestep)
    self._needs_reset = timestep.last()
    return timestep

  def observation_spec(self) -> specs.Array:
    return specs.Array(shape=(self._obs_size,), dtype=np.float32, name="observation")

  def action_spec(self) -> specs.BoundedArray:
    return specs.BoundedArray(
      shape=self._minimum.shape, dtype=np.float32, minimum=self._minimum, maximum=self._maximum, name="action"
    )

  def dict_observation_spec(self):
    """The suite's own observation dict spec (before flattening)."""
    return self._env.observation_spec()

  def reward_spec(self):
    return specs.Array(shape=(), dtype=np.float64, name="reward")

  def discount_spec(self):
    return self._env.discount_spec()

  @property
  def physics(self):
    return self._env.physics

  def close(self) -> None:
    self._env.close()


def make_environment(name: str, *, seed: int = 0, episode_steps: int = EPISODE_STEPS) -> ControlEnvironment:
  """The control task `name` ('cartpole/swingup' or 'cartpole_swingup'), seeded."""
  domain, task = split_task(name)
  return ControlEnvironment(domain, task, seed=seed, episode_steps=episode_steps)
