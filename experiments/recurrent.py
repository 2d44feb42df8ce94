"""Recurrent agents in the runtime: what a sequence run adds to the shared path.

rbve.agents builds recurrent agents from their AgentConfig alone (a recurrent core in `network`:
builders.builder_from_config); this module picks the core from the observations when the command
line did not ('r2d2' on images, 'mlp_lstm' on vectors), plays a fresh environment per evaluation
seed with the builder's recurrent evaluator (ReseedingActor), and stacks K sequence batches of a
stream for update_batches.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

import dm_env

from rbve.agents import recurrent_agents
from rbve.agents.config import AgentConfig
from rbve.errors import ConfigError

RECURRENT_AGENTS = recurrent_agents.RECURRENT_AGENTS


def resolve_config(name: str, overrides: Mapping[str, Any]) -> AgentConfig:
  """Recurrent agent `name` with table 6's settings (discount 0.997, target period 400, minibatch 8
  episodes, n = 5), then `overrides`."""
  return recurrent_agents.recurrent_config(name, **dict(overrides))


def configure(config: AgentConfig, spec: Any, overrides: Mapping[str, Any]) -> AgentConfig:
  """The agent config of a sequence run on observations `spec`: its recurrent core follows the
  observations ('r2d2' on images, 'mlp_lstm' on vectors) unless `overrides` set `network`."""
  kind = "r2d2" if len(tuple(spec.observation_shape)) == 3 else "mlp_lstm"
  if "network" not in overrides and config.network != kind:
    config = config.replace(network=kind)
  return config


class _Reseedable(dm_env.Environment):
  """A dm_env that is `factory(seed)` for the seed of the latest `reseed` (one compiled policy of a
  RecurrentEvaluator then plays freshly seeded environments)."""

  def __init__(self, factory: Callable[[int], dm_env.Environment]):
    self._factory = factory
    self._env = factory(0)

  def reseed(self, seed: int) -> None:
    self._env = self._factory(int(seed))

  def reset(self) -> dm_env.TimeStep:
    return self._env.reset()

  def step(self, action: Any) -> dm_env.TimeStep:
    return self._env.step(action)

  def observation_spec(self) -> Any:
    return self._env.observation_spec()

  def action_spec(self) -> Any:
    return self._env.action_spec()


class ReseedingActor:
  """run_episodes(params, num_episodes, *, seed, num_envs=1) -> EvalResult, as EvaluatorActor does:
  the recurrent evaluator `make_actor(environment)` plays environment factory(seed) for evaluation
  seed `seed` (a fresh environment per evaluation, so a resumed run evaluates as an uninterrupted
  one), its policy compiled once."""

  def __init__(self, make_actor: Callable[[dm_env.Environment], Any], environment_factory: Callable[[int], Any]):
    self._environment = _Reseedable(environment_factory)
    self._actor = make_actor(self._environment)

  def run_episodes(self, params: Any, num_episodes: int, *, seed: int = 0, num_envs: int = 1) -> Any:
    if int(num_envs) != 1:
      raise ConfigError(f"recurrent agents evaluate one environment at a time; found eval_envs={num_envs} (use 1)")
    self._environment.reseed(seed)
    return self._actor.run_episodes(params, num_episodes, seed=seed)


def is_recurrent(builder: Any) -> bool:
  """Whether `builder` builds a recurrent agent (a config with a recurrent core)."""
  return bool(builder.config.recurrent)


def evaluation_actor(builder: Any, policy: Any, environment_factory: Callable[[int], Any]) -> Any:
  """The ReseedingActor of a recurrent agent's evaluation policy."""
  return ReseedingActor(lambda environment: builder.make_actor(policy, environment), environment_factory)
