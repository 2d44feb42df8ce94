"""A trained policy outside the library: load a run's policy, act with it, roll it out.

  policy = rbve.load_policy("runs/brr")            # the newest checkpoint (step=N: that one)
  action = policy.act(observation)                 # greedy; one observation, or a batch [B, ...]
  action = policy.act(observation, key, epsilon=0.05)
  q = policy.values(observation)                   # Q(s, .) where the agent has action values
  returns = rollout(policy, environment, episodes=10)   # a dm_env or gymnasium environment

What `act` returns follows the run's actions: an int action index per observation (discrete), a float32
vector [D] (float actions: the decoupled heads' bin values, TD3BC's actor, CRR's Gaussian mean). With
`key=None` every row uses PRNGKey(0), so the greedy action is a function of the observation alone (IQN's
quantile fractions are then the same draw for every row); a key is split across the rows.

`values` gives Q(s, .) [A] per observation for the discrete heads (alpha Qhat for reparametrised ones,
the mean over heads for REM, over the drawn quantiles for IQN), the per-dimension values [D, K] of the
decoupled heads, and Q_1(s, pi(s)) for TD3BC and CRR; BC's policy has none (ValueError).

A recurrent policy carries its state explicitly:

  state = policy.initial_state(batch_size=None)
  action, state = policy.act(observation, state=state, prev_action=a, prev_reward=r, is_first=first)

`values(..., state=...)` returns (Q(s, .), next state) likewise. The observation, previous action and
reward and is_first are per observation (or [B] rows), as RecurrentEvaluator feeds them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from rbve.agents import sequence_losses
from rbve.errors import ConfigError
from rbve.experiments import restore as restore_lib


class Policy:
  """The policy of one checkpoint of a run (module docstring)."""

  def __init__(self, restored: restore_lib.RestoredAgent):
    self.restored = restored
    self.run_dir: Path = restored.run_dir
    self.step: int = restored.step
    self.config = restored.config
    self.spec = restored.spec
    self.head = restored.builder.head
    self.recurrent = bool(restored.config.recurrent)
    self.continuous = bool(restored.spec.continuous)
    self.has_values = bool(self.head.has_values)
    self.observation_shape = tuple(int(d) for d in restored.spec.observation_shape)
    self.observation_dtype = np.dtype(restored.spec.observation_dtype)
    self.params = restored.policy_params
    self._acting: dict[float, Callable] = {}
    self._values: Callable | None = None

  def __repr__(self) -> str:
    return f"Policy(agent={self.config.name}, run={str(self.run_dir)!r}, step={self.step})"

  @property
  def action_shape(self) -> tuple[int, ...]:
    """() for an action index, (D,) for float action vectors."""
    return (len(self.spec.action_minimum),) if self.continuous else ()

  # -- inputs ------------------------------------------------------------------------------------

  def _batch(self, observation: Any) -> tuple[np.ndarray, bool]:
    obs = np.asarray(observation)
    if tuple(obs.shape) == self.observation_shape:
      return obs[None].astype(self.observation_dtype, copy=False), False
    if tuple(obs.shape[1:]) == self.observation_shape and obs.ndim == len(self.observation_shape) + 1:
      return obs.astype(self.observation_dtype, copy=False), True
    raise ConfigError(
      f"{self}: observation of shape {tuple(obs.shape)}; the run was trained on {self.observation_shape} "
      f"(one observation) or [B, *{self.observation_shape}] (a batch)"
    )

  def _keys(self, key: Any, rows: int) -> jax.Array:
    if key is None:
      return jnp.broadcast_to(jax.random.PRNGKey(0), (rows, 2))
    return jax.random.split(key, rows)

  # -- feed-forward --------------------------------------------------------------------------------

  def _acting_fn(self, epsilon: float) -> Callable:
    epsilon = float(epsilon)
    if epsilon not in self._acting:
      one = self.restored.builder.make_policy(self.restored.networks, evaluation=False, epsilon=epsilon)
      self._acting[epsilon] = jax.jit(jax.vmap(lambda p, k, o: one(p, k, o)[0], in_axes=(None, 0, 0)))
    return self._acting[epsilon]

  def act(self, observation: Any, key: Any = None, *, epsilon: float = 0.0, state: Any = None, **step: Any) -> Any:
    """The action(s) for one observation or a batch (module docstring); recurrent: (action, state)."""
    if not 0.0 <= float(epsilon) <= 1.0:
      raise ConfigError(f"epsilon must lie in [0, 1], found {epsilon}")
    if self.recurrent:
      action, _, state = self._recurrent_step(observation, key, epsilon, state, **step)
      return action, state
    if state is not None or step:
      raise ConfigError(f"{self}: a feed-forward policy takes no state, previous action, reward or is_first")
    obs, batched = self._batch(observation)
    action = np.asarray(self._acting_fn(epsilon)(self.params, self._keys(key, obs.shape[0]), obs))
    return action if batched else (action[0] if action.shape[1:] else action[0].item())

  def values(self, observation: Any, key: Any = None, *, state: Any = None, **step: Any) -> Any:
    """Q(s, .) per observation (module docstring); recurrent: (values, state)."""
    if not self.has_values:
      raise ValueError(f"{self}: {self.config.name}'s outputs are not action values (a BC policy has none)")
    if self.recurrent:
      _, values, state = self._recurrent_step(observation, key, 0.0, state, **step)
      return values, state
    obs, batched = self._batch(observation)
    if self._values is None:
      one = lambda p, k, o: self.head.policy_values(self.restored.networks, p, k, o)  # noqa: E731
      self._values = jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))
    out = np.asarray(self._values(self.params, self._keys(key, obs.shape[0]), obs))
    return out if batched else out[0]

  # -- recurrent -----------------------------------------------------------------------------------

  def initial_state(self, batch_size: int | None = None) -> Any:
    """A recurrent policy's state at an episode start (batch_size None: for one observation)."""
    if not self.recurrent:
      raise ConfigError(f"{self}: a feed-forward policy has no state")
    return jax.device_get(self.restored.networks.initial_state(1 if batch_size is None else int(batch_size)))

  def _recurrent_step(self, observation, key, epsilon, state, *, prev_action=None, prev_reward=None, is_first=None):
    obs, batched = self._batch(observation)
    rows = obs.shape[0]
    if state is None:
      raise ConfigError(f"{self}: a recurrent policy needs its state: state=policy.initial_state(...)")
    as_rows = lambda x, dtype, default: np.broadcast_to(np.asarray(default if x is None else x, dtype), (rows,))  # noqa: E731
    fn = recurrent_step_fn(self.restored.networks, self.head)
    action, values, state = fn(
      self.params,
      obs,
      as_rows(prev_action, np.int32, 0),
      as_rows(prev_reward, np.float32, 0.0),
      as_rows(is_first, bool, False),
      state,
      self._keys(key, rows),
      jnp.float32(epsilon),
    )
    action, values, state = jax.device_get((action, values, state))
    if batched:
      return action, values, state
    return action[0].item(), values[0], state


_RECURRENT: dict[int, Callable] = {}


def recurrent_step_fn(networks: Any, head: Any) -> Callable:
  """fn(params, obs [B], prev_action [B], prev_reward [B], is_first [B], state, keys [B], epsilon) ->
  (action [B], values [B, A] in return units, next state): one jitted step of a recurrent policy."""
  key = id(networks)
  if key not in _RECURRENT:
    rescale = head.value_rescaling and head.has_values

    def step(params, obs, prev_action, prev_reward, is_first, state, keys, epsilon):
      q, state = networks.step(params.params, obs, prev_action, prev_reward, is_first, state)
      greedy = jnp.argmax(q, axis=-1).astype(jnp.int32)
      explore = jax.vmap(lambda k: jax.random.uniform(jax.random.fold_in(k, 1)))(keys) < epsilon
      random = jax.vmap(lambda k: jax.random.randint(jax.random.fold_in(k, 2), (), 0, q.shape[-1], jnp.int32))(keys)
      values = sequence_losses.inverse_value_rescale(q) if rescale else q
      return jnp.where(explore, random, greedy), values, state

    _RECURRENT[key] = (networks, jax.jit(step))
  return _RECURRENT[key][1]


def load_policy(run: str | Path, step: int | None = None) -> Policy:
  """The policy of run directory `run` at its newest checkpoint (or the one at `step`)."""
  return Policy(restore_lib.restore_agent(run, step))


# ------------------------------------------------------------------------------------------------
# Rollouts.


def _is_gymnasium(environment: Any) -> bool:
  return not hasattr(environment, "observation_spec") and hasattr(environment, "action_space")


def rollout(policy: Policy, environment: Any, episodes: int = 1, *, seed: int = 0, epsilon: float = 0.0) -> list[dict]:
  """Plays `episodes` episodes of `policy` in a dm_env or gymnasium environment; one dict per episode:
  return (undiscounted), length. The policy's keys come from `seed` (they matter for epsilon > 0 and
  IQN); a gymnasium environment is reset with seed, seed + 1, ..."""
  if episodes < 1:
    raise ConfigError(f"rollout: episodes must be >= 1, found {episodes}")
  gym = _is_gymnasium(environment)
  out = []
  key = jax.random.PRNGKey(int(seed))
  for e in range(int(episodes)):
    if gym:
      observation, _ = environment.reset(seed=int(seed) + e)
    else:
      ts = environment.reset()
      observation = ts.observation
    state = policy.initial_state() if policy.recurrent else None
    prev_action, prev_reward, first = 0, 0.0, True
    total, length, done = 0.0, 0, False
    while not done:
      key, act_key = jax.random.split(key)
      obs = np.asarray(observation, policy.observation_dtype).reshape(policy.observation_shape)
      if policy.recurrent:
        action, state = policy.act(
          obs, act_key, epsilon=epsilon, state=state, prev_action=prev_action, prev_reward=prev_reward, is_first=first
        )
      else:
        action = policy.act(obs, act_key, epsilon=epsilon)
      if gym:
        observation, reward, terminated, truncated, _ = environment.step(action)
        done = bool(terminated or truncated)
      else:
        ts = environment.step(action)
        observation, reward, done = ts.observation, ts.reward, ts.last()
      reward = float(reward or 0.0)
      total += reward
      length += 1
      prev_action, prev_reward, first = (0 if policy.continuous else int(action)), reward, False
    out.append({"return": total, "length": length})
  return out


__all__ = ["Policy", "load_policy", "recurrent_step_fn", "rollout"]
