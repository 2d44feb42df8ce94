"""bsuite environments made stochastic by random action replacement (appendix C.1).

With probability epsilon the environment executes a uniformly random action a ~ U{0..A-1} instead
of the agent's action (the random action may coincide with the agent's, so the executed action
differs from the agent's with probability epsilon * (A - 1) / A). epsilon = 0 is the original,
deterministic environment, also the noise-free evaluation environment of the offline agents.

The noise has its own seeded RNG. Every step draws u ~ U[0, 1) and then b ~ U{0..A-1} from it,
whatever epsilon is, and executes b if u < epsilon, else the agent's action: the noise stream
therefore stays aligned across epsilons, and at epsilon = 1 the executed actions are exactly the b's
of that stream.
"""

from __future__ import annotations

from typing import Any

import dm_env
import numpy as np
from dm_env import specs

from rbve.errors import ConfigError

TASKS: tuple[str, ...] = ("catch", "cartpole", "mountain_car")

# Stream ids for np.random.SeedSequence([seed, stream]): one independent RNG per use of the seed.
ENV_STREAM = 0
NOISE_STREAM = 1


def check_task(task: str) -> str:
  if task not in TASKS:
    raise ConfigError(f"unknown bsuite task {task!r}: expected one of {', '.join(TASKS)}")
  return task


def check_epsilon(epsilon: float) -> float:
  epsilon = float(epsilon)
  if not 0.0 <= epsilon <= 1.0:
    raise ConfigError(f"--epsilon must lie in [0, 1]; found {epsilon}")
  return epsilon


def derived_seed(seed: int, stream: int) -> int:
  """A 32-bit seed for stream `stream` of `seed` (independent streams from one user seed)."""
  return int(np.random.SeedSequence([int(seed), int(stream)]).generate_state(1)[0])


def noise_rng(seed: int) -> np.random.Generator:
  """The RNG the action-noise wrapper of `make_environment(..., seed=seed)` draws from."""
  return np.random.default_rng(np.random.SeedSequence([int(seed), NOISE_STREAM]))


def _bsuite_environment(task: str, seed: int) -> dm_env.Environment:
  # The '/0' settings of each bsuite experiment are the class defaults with seed None; we seed.
  from bsuite.environments import cartpole, catch, mountain_car

  env_seed = derived_seed(seed, ENV_STREAM)
  if task == "catch":
    return catch.Catch(seed=env_seed)
  if task == "cartpole":
    return cartpole.Cartpole(seed=env_seed)
  return mountain_car.MountainCar(seed=env_seed)


class NoisyActionEnvironment(dm_env.Environment):
  """Replaces the agent's action by a uniform random one with probability epsilon; flat float32 obs.

  `last_executed_action` / `last_agent_action` hold the actions of the latest `step` (None after a
  reset).
  """

  def __init__(self, environment: dm_env.Environment, *, epsilon: float, rng: np.random.Generator):
    self._env = environment
    self._epsilon = check_epsilon(epsilon)
    self._rng = rng
    self._num_actions = int(environment.action_spec().num_values)
    obs_spec = environment.observation_spec()
    self._obs_shape = (int(np.prod(obs_spec.shape)),)
    self._needs_reset = True
    self.last_agent_action: int | None = None
    self.last_executed_action: int | None = None

  @property
  def epsilon(self) -> float:
    return self._epsilon

  @property
  def num_actions(self) -> int:
    return self._num_actions

  def _flat(self, timestep: dm_env.TimeStep) -> dm_env.TimeStep:
    obs = np.asarray(timestep.observation, dtype=np.float32).reshape(self._obs_shape)
    return timestep._replace(observation=obs)

  def reset(self) -> dm_env.TimeStep:
    self._needs_reset = False
    self.last_agent_action = None
    self.last_executed_action = None
    return self._flat(self._env.reset())

  def step(self, action: Any) -> dm_env.TimeStep:
    if self._needs_reset:
      return self.reset()
    agent_action = int(action)
    if not 0 <= agent_action < self._num_actions:
      raise ConfigError(f"action {agent_action} outside [0, {self._num_actions})")
    u = self._rng.random()
    random_action = int(self._rng.integers(self._num_actions))
    executed = random_action if u < self._epsilon else agent_action
    self.last_agent_action = agent_action
    self.last_executed_action = executed
    timestep = self._flat(self._env.step(executed))
    self._needs_reset = timestep.last()
    return timestep

  def observation_spec(self) -> specs.Array:
    return specs.Array(shape=self._obs_shape, dtype=np.float32, name="observation")

  def action_spec(self) -> specs.DiscreteArray:
    return specs.DiscreteArray(num_values=self._num_actions, dtype=np.int64, name="action")

  def reward_spec(self):
    return self._env.reward_spec()

  def discount_spec(self):
    return self._env.discount_spec()

  def close(self) -> None:
    self._env.close()


def make_environment(task: str, *, epsilon: float = 0.0, seed: int = 0) -> NoisyActionEnvironment:
  """The bsuite `task` ('/0' settings, seeded) with action noise epsilon; float32 vector obs."""
  check_task(task)
  return NoisyActionEnvironment(_bsuite_environment(task, seed), epsilon=epsilon, rng=noise_rng(seed))


def environment_spec(task: str) -> tuple[tuple[int, ...], int]:
  """(flattened observation shape, number of actions) of `task`."""
  env = make_environment(task)
  return env.observation_spec().shape, env.num_actions
