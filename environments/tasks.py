"""Evaluation environments by task name.

  'catch' | 'cartpole' | 'mountain_car'  bsuite '/0' settings without action noise (epsilon = 0,
                                         the paper's noise-free evaluation environment)
  'atari/<Game>' (e.g. 'atari/Pong')    the RL Unplugged evaluation protocol
                                         (rbve.environments.atari_envs)
  'control/<domain>/<task>'              dm-control, the control-suite protocol (1000-step episodes,
  (e.g. 'control/cartpole/swingup')      rbve.environments.control_envs; the `control` extra)
  'memory/<L>' (e.g. 'memory/10')       the memory chain of length L, noise-free
                                         (rbve.environments.memory_envs; option num_bits)
  'dmlab/<level>'                        DeepMind Lab through rbve.environments.dmlab_env (needs
                                         deepmind_lab: `unavailable(task)` says so when it is missing)
  'gym/<id>' (e.g. 'gym/CartPole-v1')    a gymnasium environment with discrete actions
                                         (rbve.environments.gymnasium_env; kwargs to gymnasium.make)

`environment_factory(task)` returns a callable seed -> dm_env.Environment, which is what the
evaluator actor takes so that every evaluation builds a freshly seeded environment.
"""

from __future__ import annotations

import importlib.util
from typing import Any, Callable

import dm_env

from rbve.environments import atari_envs, bsuite_envs, control_envs, dmlab_env, gymnasium_env, memory_envs
from rbve.errors import ConfigError

ATARI_PREFIX = "atari/"
MEMORY_PREFIX = "memory/"
DMLAB_PREFIX = "dmlab/"
EnvironmentFactory = Callable[[int], dm_env.Environment]


def bsuite_tasks() -> tuple[str, ...]:
  return tuple(bsuite_envs.TASKS)


def environment_factory(task: str, **kwargs: Any) -> EnvironmentFactory:
  """seed -> evaluation environment of `task`; kwargs go to the environment constructor."""
  if task.startswith(control_envs.CONTROL_PREFIX):
    name = task[len(control_envs.CONTROL_PREFIX) :]
    return lambda seed: control_envs.make_environment(name, seed=seed, **kwargs)
  if task.startswith(ATARI_PREFIX):
    game = task[len(ATARI_PREFIX) :]
    game = atari_envs.canonical_game(game)
    return lambda seed: atari_envs.make_environment(game, seed=seed, **kwargs)
  if task.startswith(MEMORY_PREFIX):
    length = task[len(MEMORY_PREFIX) :]
    if not length.isdigit():
      raise ConfigError(
        f"task {task!r}: expected '{MEMORY_PREFIX}<memory length>', e.g. "
        f"{MEMORY_PREFIX}{memory_envs.DEFAULT_MEMORY_LENGTH}"
      )
    num_bits = int(kwargs.pop("num_bits", memory_envs.DEFAULT_NUM_BITS))
    if kwargs:
      raise ConfigError(f"memory task {task!r} takes no options besides num_bits, got {sorted(kwargs)}")
    memory_envs.check_settings(int(length), num_bits)
    return lambda seed: memory_envs.make_environment(int(length), num_bits, seed=seed)
  if task.startswith(DMLAB_PREFIX):
    level = task[len(DMLAB_PREFIX) :]
    return lambda seed: dmlab_env.DMLabEnvironment(level, seed=seed, **kwargs)
  if task.startswith(gymnasium_env.GYM_PREFIX):
    env_id = task[len(gymnasium_env.GYM_PREFIX) :]
    return lambda seed: gymnasium_env.make_environment(env_id, seed=seed, **kwargs)
  tasks = bsuite_tasks()
  if task not in tasks:
    raise ConfigError(
      f"unknown task {task!r}: expected a bsuite task ({', '.join(tasks)}), "
      f"'{ATARI_PREFIX}<Game>' (e.g. {ATARI_PREFIX}Pong), '{MEMORY_PREFIX}<L>' or "
      f"'{DMLAB_PREFIX}<level>'"
    )
  epsilon = float(kwargs.pop("epsilon", 0.0))
  if kwargs:
    raise ConfigError(f"bsuite task {task!r} takes no options besides epsilon, got {sorted(kwargs)}")
  return lambda seed: bsuite_envs.make_environment(task, epsilon=epsilon, seed=seed)


def unavailable(task: str) -> str | None:
  """Why `task`'s environment cannot run here (a missing optional simulator), or None."""
  if task.startswith(DMLAB_PREFIX) and importlib.util.find_spec("deepmind_lab") is None:
    return "DeepMind Lab's Python module deepmind_lab is not installed (see docs/limitations.md)"
  return None


def make_environment(task: str, seed: int = 0, **kwargs: Any) -> dm_env.Environment:
  """The evaluation environment of `task`, seeded."""
  return environment_factory(task, **kwargs)(seed)
