"""Recurrent agents in the runtime: an AgentBuilder-shaped builder over what rbve.agents provides for
them today (recurrent networks, `SequenceLearner`, `RecurrentEvaluator`), so that run_experiment,
restore_agent and the evaluator treat sequence runs as they treat the others. When
rbve.agents.builders.builder_from_config builds recurrent agents, this module is the one place that
changes.

The recurrent network is part of the run record ("network": kind and keyword arguments, value
rescaling, burn-in); `default_network(spec, config)` picks it from the observations: images -> the
canonical R2D2 network (Nature-DQN torso, LSTM 512, dueling head), vectors -> the bsuite MLP torso
(config.hidden_sizes) + an LSTM of the last hidden size.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, NamedTuple

import dm_env
import jax
import numpy as np

from rbve.agents import recurrent_agents
from rbve.agents import recurrent_networks
from rbve.agents.config import AgentConfig
from rbve.errors import ConfigError

RECURRENT_AGENTS = recurrent_agents.RECURRENT_AGENTS


def resolve_config(name: str, overrides: Mapping[str, Any]) -> AgentConfig:
  """Recurrent agent `name` with table 6's settings (discount 0.997, target period 400, minibatch 8
  episodes, n = 5), then `overrides`."""
  return recurrent_agents.recurrent_config(name, **dict(overrides))


def default_network(spec: Any, config: AgentConfig) -> dict[str, Any]:
  """The recurrent network of observations `spec` (see the module docstring), as the record holds it."""
  if len(tuple(spec.observation_shape)) == 3:
    kind, kwargs = "r2d2", {"torso": "nature"}
  else:
    hidden = [int(h) for h in config.hidden_sizes]
    kind, kwargs = "mlp_lstm", {"hidden_sizes": hidden, "lstm_size": hidden[-1]}
  return {"kind": kind, "kwargs": kwargs, "value_rescaling": True, "burn_in": 0}


def configure(config: AgentConfig, spec: Any,
              overrides: Mapping[str, Any]) -> tuple[AgentConfig, dict[str, Any] | None]:
  """(agent config, the record's "network" entry) of a sequence run on observations `spec`.

  Where AgentConfig names recurrent cores itself (its `recurrent` property), the core follows the
  observations unless `overrides` set `network` ('r2d2' on images, 'mlp_lstm' on vectors) and the
  agent is built from the config alone (entry None); otherwise default_network gives the entry.
  """
  if hasattr(config, "recurrent"):
    kind = "r2d2" if len(tuple(spec.observation_shape)) == 3 else "mlp_lstm"
    if "network" not in overrides and config.network != kind:
      config = config.replace(network=kind)
    return config, None
  return config, default_network(spec, config)


class RecurrentPolicy(NamedTuple):
  """The acting side of a recurrent agent: its networks and exploration epsilon."""

  networks: Any
  epsilon: float
  value_rescaling: bool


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

  def __init__(self, make_actor: Callable[[dm_env.Environment], Any],
               environment_factory: Callable[[int], Any]):
    self._environment = _Reseedable(environment_factory)
    self._actor = make_actor(self._environment)

  def run_episodes(self, params: Any, num_episodes: int, *, seed: int = 0, num_envs: int = 1) -> Any:
    if int(num_envs) != 1:
      raise ConfigError(f"recurrent agents evaluate one environment at a time; found eval_envs="
                        f"{num_envs} (use 1)")
    self._environment.reseed(seed)
    return self._actor.run_episodes(params, num_episodes, seed=seed)


def is_recurrent(builder: Any) -> bool:
  """Whether `builder` builds a recurrent agent (this module's builder, or rbve.agents' for a config
  with a recurrent core)."""
  return isinstance(builder, RecurrentBuilder) or bool(getattr(builder.config, "recurrent", False))


def evaluation_actor(builder: Any, policy: Any, environment_factory: Callable[[int], Any]) -> Any:
  """The ReseedingActor of a recurrent agent's evaluation policy."""
  return ReseedingActor(lambda environment: builder.make_actor(policy, environment),
                        environment_factory)


class RecurrentBuilder:
  """make_networks / make_learner / make_policy / make_actor (AgentBuilder's interface) of a
  recurrent agent: `config` for the loss and optimiser, `network` (default_network's dict) for the
  recurrent Q-network."""

  def __init__(self, config: AgentConfig, network: Mapping[str, Any]):
    self._config = config
    self._network = dict(network)

  @property
  def config(self) -> AgentConfig:
    return self._config

  @property
  def network(self) -> dict[str, Any]:
    return dict(self._network)

  def make_networks(self, spec: Any) -> recurrent_networks.RecurrentNetworks:
    kwargs = dict(self._network["kwargs"])
    if "hidden_sizes" in kwargs:
      kwargs["hidden_sizes"] = tuple(kwargs["hidden_sizes"])
    make = recurrent_networks.network_factory(self._network["kind"], int(spec.num_actions), **kwargs)
    return recurrent_networks.make_recurrent_networks(make, int(spec.num_actions),
                                                      tuple(spec.observation_shape),
                                                      np.dtype(spec.observation_dtype))

  def make_learner(self, networks: Any, spec: Any = None, *,
                   updates_per_call: int | None = None) -> recurrent_agents.SequenceLearner:
    del spec
    return recurrent_agents.SequenceLearner(
        networks, self._config, updates_per_call=updates_per_call,
        value_rescaling=bool(self._network["value_rescaling"]),
        burn_in=int(self._network["burn_in"]))

  def make_policy(self, networks: Any, evaluation: bool = True,
                  epsilon: float | None = None) -> RecurrentPolicy:
    eps = float(epsilon if epsilon is not None else
                (self._config.evaluation_epsilon if evaluation else 0.0))
    return RecurrentPolicy(networks, eps, bool(self._network["value_rescaling"]))

  def make_actor(self, policy: RecurrentPolicy, environment: dm_env.Environment, *,
                 discount: float | None = None, seed: int = 0) -> Any:
    """A RecurrentEvaluator playing `policy` in `environment` (see ReseedingActor for fresh
    environments per evaluation)."""
    return recurrent_agents.RecurrentEvaluator(
        policy.networks, environment, epsilon=policy.epsilon, value_rescaling=policy.value_rescaling,
        discount=self._config.discount if discount is None else discount, seed=seed)


class _Stacked:
  """K consecutive sequence batches stacked on a new leading axis: [K, B, T, ...] for
  SequenceLearner.update_batches. Sequence streams have no saved position (no save_state)."""

  def __init__(self, iterator: Any, k: int):
    self._inner, self._k = iterator, int(k)

  def __iter__(self) -> "_Stacked":
    return self

  def __next__(self) -> Any:
    group = [next(self._inner) for _ in range(self._k)]
    return jax.tree.map(lambda *xs: np.stack(xs), *group)


def stacked(iterator: Any, k: int) -> _Stacked:
  return _Stacked(iterator, k)
