"""gymnasium environments as dm_env environments (task 'gym/<id>', e.g. 'gym/CartPole-v1').

  reset()            gymnasium reset(seed=seed) on the first episode, unseeded (the env's own RNG
                     continues) afterwards -> dm_env.restart(observation)
  step(a)            terminated -> termination(r, o) (discount 0); truncated -> truncation(r, o)
                     (discount 1, a time-limit end); otherwise transition(r, o); the step after a
                     last one resets, as dm_env asks.

Observations keep the Box's dtype; actions must be Discrete(n) starting at 0 (DiscreteArray(n)).
The environment is made with `gymnasium.make(id, **kwargs)` (e.g. max_episode_steps), so its
registered time limit applies unless kwargs change it.
"""

from __future__ import annotations

from typing import Any

import dm_env
import numpy as np
from dm_env import specs

from rbve.errors import ConfigError

GYM_PREFIX = "gym/"


def _gymnasium():
  try:
    import gymnasium  # an optional dependency (it comes with the `minari` extra)
  except ImportError as e:
    raise ConfigError(
      f"task '{GYM_PREFIX}<id>' needs the gymnasium package ({e}). Fix: pip install "
      f"gymnasium (or the `minari` extra of rbve)"
    ) from None
  return gymnasium


class GymnasiumEnvironment(dm_env.Environment):
  """One gymnasium environment behind the dm_env interface (see the module docstring)."""

  def __init__(self, env_id: str, seed: int = 0, **kwargs: Any):
    gym = _gymnasium()
    try:
      self._env = gym.make(env_id, **kwargs)
    except gym.error.Error as e:
      raise ConfigError(
        f"task {GYM_PREFIX}{env_id}: gymnasium cannot make it ({e}). Fix: pass a "
        f"registered environment id, e.g. {GYM_PREFIX}CartPole-v1"
      ) from None
    space = self._env.action_space
    if type(space).__name__ != "Discrete" or int(getattr(space, "start", 0)) != 0:
      raise ConfigError(
        f"task {GYM_PREFIX}{env_id}: action space {space}; expected Discrete(n) starting "
        f"at 0 (the agents here choose among discrete actions)"
      )
    obs_space = self._env.observation_space
    if not getattr(obs_space, "shape", None):
      raise ConfigError(f"task {GYM_PREFIX}{env_id}: observation space {obs_space}; expected a Box")
    self._num_actions = int(space.n)
    self._obs_spec = specs.Array(tuple(obs_space.shape), np.dtype(obs_space.dtype), "observation")
    self._seed = int(seed)
    self._seeded = False
    self._reset_next = True

  def _observation(self, obs: Any) -> np.ndarray:
    return np.asarray(obs, self._obs_spec.dtype)

  def reset(self) -> dm_env.TimeStep:
    obs, _ = self._env.reset(seed=None if self._seeded else self._seed)
    self._seeded = True
    self._reset_next = False
    return dm_env.restart(self._observation(obs))

  def step(self, action) -> dm_env.TimeStep:
    if self._reset_next:
      return self.reset()
    obs, reward, terminated, truncated, _ = self._env.step(int(np.asarray(action)))
    obs = self._observation(obs)
    if terminated:
      self._reset_next = True
      return dm_env.termination(float(reward), obs)
    if truncated:
      self._reset_next = True
      return dm_env.truncation(float(reward), obs)
    return dm_env.transition(float(reward), obs)

  def observation_spec(self):
    return self._obs_spec

  def action_spec(self):
    return specs.DiscreteArray(self._num_actions, dtype=np.int64, name="action")

  def close(self) -> None:
    self._env.close()


def make_environment(env_id: str, seed: int = 0, **kwargs: Any) -> GymnasiumEnvironment:
  return GymnasiumEnvironment(env_id, seed=seed, **kwargs)
