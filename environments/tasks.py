"""Evaluation environments by task name.

  'catch' | 'cartpole' | 'mountain_car'  bsuite '/0' settings without action noise (epsilon = 0,
                                         the paper's noise-free evaluation environment)
  'atari/<Game>' (e.g. 'atari/Pong')    the RL Unplugged evaluation protocol
                                         (rbve.environments.atari_envs)
  'control/<domain>/<task>'              dm-control, the control-suite protocol (1000-step episodes,
  (e.g. 'control/cartpole/swingup')      rbve.environments.control_envs; the `control` extra)

`environment_factory(task)` returns a callable seed -> dm_env.Environment, which is what the
evaluator actor takes so that every evaluation builds a freshly seeded environment.
"""

from __future__ import annotations

from typing import Any, Callable

import dm_env

from rbve.environments import bsuite_envs
from rbve.errors import ConfigError
from rbve.environments import atari_envs
from rbve.environments import control_envs

ATARI_PREFIX = "atari/"
EnvironmentFactory = Callable[[int], dm_env.Environment]


def bsuite_tasks() -> tuple[str, ...]:
  return tuple(bsuite_envs.TASKS)


def environment_factory(task: str, **kwargs: Any) -> EnvironmentFactory:
  """seed -> evaluation environment of `task`; kwargs go to the environment constructor."""
  if task.startswith(control_envs.CONTROL_PREFIX):
    name = task[len(control_envs.CONTROL_PREFIX):]
    return lambda seed: control_envs.make_environment(name, seed=seed, **kwargs)
  if task.startswith(ATARI_PREFIX):
    game = task[len(ATARI_PREFIX):]
    game = atari_envs.canonical_game(game)
    return lambda seed: atari_envs.make_environment(game, seed=seed, **kwargs)
  tasks = bsuite_tasks()
  if task not in tasks:
    raise ConfigError(f"unknown task {task!r}: expected a bsuite task ({', '.join(tasks)}) or "
                      f"'{ATARI_PREFIX}<Game>' (e.g. {ATARI_PREFIX}Pong)")
  epsilon = float(kwargs.pop("epsilon", 0.0))
  if kwargs:
    raise ConfigError(f"bsuite task {task!r} takes no options besides epsilon, got "
                      f"{sorted(kwargs)}")
  return lambda seed: bsuite_envs.make_environment(task, epsilon=epsilon, seed=seed)


def make_environment(task: str, seed: int = 0, **kwargs: Any) -> dm_env.Environment:
  """The evaluation environment of `task`, seeded."""
  return environment_factory(task, **kwargs)(seed)
