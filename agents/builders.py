"""Agent builders (Acme's offline-builder shape): networks, learner, policy, actor, dataset.

Final public API (stable; rbve.experiments builds on it):

  EnvironmentSpec(observation_shape: tuple[int, ...], observation_dtype: np.dtype, num_actions: int)
    EnvironmentSpec.from_environment(environment: dm_env.Environment) -> EnvironmentSpec
    EnvironmentSpec.from_store(store) -> EnvironmentSpec (TransitionStore, DeviceStore, Transitions)
  AgentBuilder(config: AgentConfig)
    .config -> AgentConfig
    .make_networks(spec: EnvironmentSpec) -> AgentNetworks
    .make_learner(networks: AgentNetworks, spec: EnvironmentSpec | None = None, *,
                  updates_per_call: int | None = None) -> Learner
    .make_policy(networks: AgentNetworks, evaluation: bool = True, epsilon: float | None = None)
        -> policy(policy_params: PolicyParams, key, observation [*obs])
           -> (action int32[], q float32[])
    .make_actor(policy, environment, *, discount: float | None = None, seed: int = 0)
        -> rbve.agents.actors.EvaluatorActor
    .make_dataset_iterator(source, *, streaming: bool = False, loader: str = 'rlds', **load_kwargs)
        -> rbve.datasets.DeviceStore (default) or, streaming=True, an iterator of Transitions
           [K, sample_batch_size, ...] for Learner.update_batches
    .load_kwargs(**load_kwargs) -> dict   (discount, n_step, frame_stack from the config, then yours)
  stacked_batches(iterator, k) -> iterator of k consecutive batches stacked on a new leading axis
  builder_for(name: str, *, atari: bool = False, **overrides) -> AgentBuilder

The policy is greedy w.r.t. the agent's action values with probability 1 - epsilon (evaluation:
config.evaluation_epsilon = 0.4**8; evaluation=False: epsilon 0, purely greedy), uniform otherwise:
  plain / BCQ-Q heads: Q;  tanh head: alpha * Qhat (alpha = exp(log_alpha) from PolicyParams);
  REM: mean over heads;  IQN: mean over iqn_num_policy sampled quantiles;  BC: logits;
  BCQ: argmax of Q over the actions the BC head allows (pi(a|s) / max pi >= bcq_threshold).
q_of_action is the action value of the chosen action (the logit for BC).
"""

from __future__ import annotations

from typing import Any, Callable, Iterator, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from rbve.agents import losses
from rbve.agents.config import AgentConfig, agent_config, atari_config
from rbve.agents.learning import Learner, PolicyParams
from rbve.agents.networks import AgentNetworks, make_networks
from rbve.errors import ConfigError

Policy = Callable[[PolicyParams, jax.Array, Any], tuple[jax.Array, jax.Array]]


class EnvironmentSpec(NamedTuple):
  """What the networks need to know about the environment."""

  observation_shape: tuple[int, ...]
  observation_dtype: np.dtype
  num_actions: int

  @classmethod
  def from_environment(cls, environment) -> 'EnvironmentSpec':
    """From a dm_env environment: observation_spec() shape/dtype and action_spec().num_values."""
    obs_spec = environment.observation_spec()
    action_spec = environment.action_spec()
    num_actions = getattr(action_spec, 'num_values', None)
    if num_actions is None:
      maximum = getattr(action_spec, 'maximum', None)
      if maximum is None:
        raise ConfigError(f'environment {type(environment).__name__}: action_spec() must be a '
                          f'discrete spec (DiscreteArray), found {action_spec!r}')
      num_actions = int(np.asarray(maximum)) + 1
    return cls(tuple(int(d) for d in obs_spec.shape), np.dtype(obs_spec.dtype), int(num_actions))

  @classmethod
  def from_store(cls, store) -> 'EnvironmentSpec':
    """From a TransitionStore (observation_spec, num_actions), a DeviceStore or Transitions
    (num_actions = 1 + the largest action or next action in the data)."""
    spec = getattr(store, 'observation_spec', None)
    if spec is not None:
      shape, dtype = tuple(spec.shape), np.dtype(spec.dtype)
    elif hasattr(store, 'observation'):
      obs = store.observation
      shape, dtype = tuple(np.shape(obs)[1:]), np.dtype(obs.dtype)
    else:
      raise ConfigError(f'EnvironmentSpec.from_store: {type(store).__name__} has neither '
                        f'observation_spec nor observation; pass a TransitionStore or DeviceStore')
    num_actions = getattr(store, 'num_actions', None)
    if not num_actions:
      num_actions = int(max(np.max(np.asarray(store.action)),
                            np.max(np.asarray(store.next_action)))) + 1
    return cls(tuple(int(d) for d in shape), dtype, int(num_actions))


class AgentBuilder:
  """Builds everything one agent needs from its AgentConfig."""

  def __init__(self, config: AgentConfig):
    if not isinstance(config, AgentConfig):
      raise ConfigError(f'AgentBuilder needs an AgentConfig (rbve.agents.config.agent_config('
                        f'name)), found {type(config).__name__}')
    self._config = config

  @property
  def config(self) -> AgentConfig:
    return self._config

  def make_networks(self, spec: EnvironmentSpec) -> AgentNetworks:
    cfg = self._config
    return make_networks(
        cfg.network_head, spec.num_actions, spec.observation_shape, spec.observation_dtype,
        network=cfg.network, hidden_sizes=cfg.hidden_sizes, refine_gates=cfg.refine_gates,
        num_heads=cfg.rem_heads if cfg.head == 'rem' else 1, num_cosines=cfg.iqn_num_cosines)

  def make_learner(self, networks: AgentNetworks, spec: Optional[EnvironmentSpec] = None, *,
                   updates_per_call: Optional[int] = None) -> Learner:
    """The generic Learner for this config. `spec`, if given, is checked against the networks (a
    PRNG key passed here, as an earlier draft of the interface had it, is ignored: keys go to
    learner.init(key))."""
    if not hasattr(spec, 'num_actions'):
      spec = None
    if spec is not None and spec.num_actions != networks.num_actions:
      raise ConfigError(f'make_learner: spec has {spec.num_actions} actions, the networks '
                        f'{networks.num_actions}; build the networks from the same spec')
    return Learner(networks, self._config, updates_per_call=updates_per_call)

  def make_policy(self, networks: AgentNetworks, evaluation: bool = True,
                  epsilon: Optional[float] = None) -> Policy:
    """policy(policy_params, key, observation) -> (action, q_of_action); see the module doc."""
    cfg = self._config
    eps = float(epsilon if epsilon is not None else
                (cfg.evaluation_epsilon if evaluation else 0.0))
    head = networks.head
    num_actions = networks.num_actions

    def action_values(policy_params: PolicyParams, key, observation):
      obs = jnp.asarray(observation)[None]
      taus = None
      if head == 'iqn':
        taus = jax.random.uniform(key, (1, cfg.iqn_num_policy))
      head_weights = None
      if head == 'rem':  # the mean over heads, mixed in parameter space
        head_weights = jnp.full((networks.num_heads,), 1.0 / networks.num_heads, jnp.float32)
      out = networks.apply(policy_params.params, obs, taus, head_weights)
      if head == 'tanh':
        return jnp.exp(policy_params.log_alpha) * out.values, None
      if head == 'iqn':
        return jnp.mean(out.values, axis=1), None
      if head == 'bc':
        return out.logits, None
      if head == 'bcq':
        return out.values, losses.bcq_greedy_actions(out.values, out.logits, cfg.bcq_threshold)
      return out.values, None

    def policy(policy_params: PolicyParams, key, observation):
      k_values, k_explore, k_action = jax.random.split(key, 3)
      q, greedy = action_values(policy_params, k_values, observation)
      q = q[0]
      greedy = jnp.argmax(q).astype(jnp.int32) if greedy is None else greedy[0]
      explore = jax.random.uniform(k_explore) < eps
      random_action = jax.random.randint(k_action, (), 0, num_actions, dtype=jnp.int32)
      action = jnp.where(explore, random_action, greedy)
      return action, q[action]

    return policy

  def make_actor(self, policy: Policy, environment, *, discount: Optional[float] = None,
                 seed: int = 0):
    """An EvaluatorActor playing `policy` in `environment` (a dm_env or a seed -> env factory)."""
    from rbve.agents.actors import EvaluatorActor  # written on top of this module: import lazily

    return EvaluatorActor(policy, environment,
                          discount=self._config.discount if discount is None else discount,
                          seed=seed)

  def load_kwargs(self, **load_kwargs: Any) -> dict[str, Any]:
    """load_store keyword arguments: discount, n_step, frame_stack from the config, then yours."""
    cfg = self._config
    return {'discount': cfg.discount, 'n_step': cfg.n_step, 'frame_stack': cfg.frame_stack,
            **load_kwargs}

  def make_dataset_iterator(self, source, *, streaming: bool = False,
                            updates_per_call: Optional[int] = None, loader: str = "rlds",
                            **load_kwargs: Any):
    """DeviceStore of `source` (default), or with streaming=True an iterator of Transitions stacked
    [K, sample_batch_size, ...] (K = updates_per_call, default the learner's) for update_batches.
    `loader` names how the source is read (rbve.datasets.loaders: 'rlds', 'rlu_atari')."""
    from rbve import datasets  # lazily: the data layer pulls in TensorFlow
    from rbve.datasets import loaders

    read = loaders.get(loader)
    kwargs = self.load_kwargs(**load_kwargs)
    if not streaming:
      return datasets.device_store(read.load(source, **kwargs))
    k = updates_per_call or self._config.updates_per_call
    if k is None:
      from rbve.agents.learning import default_updates_per_call
      k = default_updates_per_call(self._config.network)
    stream = read.stream(source, self._config.sample_batch_size, **kwargs)
    return stacked_batches(stream, int(k))


class StackedBatches:
  """Groups K consecutive batches of an iterator into one pytree stacked on a new leading axis.

  A group is formed whole inside `__next__`, so between calls the position is the inner iterator's:
  `save_state` / `restore_state` pass through to it (the streaming iterator's checkpoint)."""

  def __init__(self, iterator: Iterator, k: int):
    self.inner, self.k = iterator, int(k)

  def __iter__(self) -> 'StackedBatches':
    return self

  def __next__(self):
    group = [next(self.inner) for _ in range(self.k)]  # StopIteration ends the stream
    return jax.tree.map(lambda *xs: np.stack(xs), *group)

  def save_state(self, directory) -> None:
    self.inner.save_state(directory)

  def restore_state(self, directory) -> None:
    self.inner.restore_state(directory)


def stacked_batches(iterator: Iterator, k: int) -> StackedBatches:
  """`StackedBatches(iterator, k)`."""
  return StackedBatches(iterator, k)


def builder_for(name: str, *, atari: bool = False, **overrides: Any) -> AgentBuilder:
  """AgentBuilder(agent_config(name, **overrides)); atari=True starts from table 5."""
  make = atari_config if atari else agent_config
  return AgentBuilder(make(name, **overrides))
