"""The evaluator actor: runs a given greedy policy in a dm_env environment.

The actor knows nothing about the agent: it receives a policy

  policy(policy_params, key, observation) -> (action, q_of_action)

(greedy w.r.t. the agent's action values with evaluation epsilon 0.4**8, as built by
`AgentBuilder.make_policy(networks, evaluation=True)`), plays whole episodes, and keeps, for every
step t, the predicted Q^pi(s_t, a_t) of the action it chose beside the realised discounted return
of the evaluated episode from that step on,

  G^pi(s_t) = sum_{k>=0} gamma^k r_{t+k},

which gives the paper's over-estimation error (section 3.2)

  overestimation_error = mean_t max(Q^pi(s_t, a_t) - G^pi(s_t), 0)^2

and the signed value error mean_t (Q - G) of appendix B.5 (negative: under-estimation).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional, Union

import dm_env
import jax
import jax.numpy as jnp
import numpy as np

from rbve.agents import sequence_losses
from rbve.agents.constants import EVALUATION_EPSILON  # noqa: F401 (the one definition)

Policy = Callable[[Any, jax.Array, Any], tuple[Any, Any]]
EnvironmentFactory = Callable[[int], dm_env.Environment]


@dataclasses.dataclass(frozen=True)
class EvalResult:
  """What one evaluation (a batch of episodes) measured.

  Per-step arrays are concatenated over episodes in the order they were played; `step_episode[i]` is
  the episode index of step i.
  """

  episode_returns: np.ndarray  # [E] undiscounted return of each episode
  episode_lengths: np.ndarray  # [E] number of agent steps of each episode
  predicted_q: np.ndarray  # [T] Q^pi(s_t, a_t) of the chosen action, as the policy reported it
  realised_returns: np.ndarray  # [T] G^pi(s_t) = sum_k gamma^k r_{t+k} of the evaluated episode
  step_episode: np.ndarray  # [T] episode index of each step
  discount: float  # gamma used for G^pi

  @property
  def num_episodes(self) -> int:
    return int(self.episode_returns.shape[0])

  @property
  def mean_return(self) -> float:
    """Mean undiscounted episode return: the evaluation score."""
    return float(np.mean(self.episode_returns)) if self.num_episodes else float("nan")

  @property
  def value_errors(self) -> np.ndarray:
    """Q^pi(s_t, a_t) - G^pi(s_t) per step (positive: over-estimation)."""
    return self.predicted_q - self.realised_returns

  @property
  def overestimation_error(self) -> float:
    """Section 3.2: mean over steps of max(Q - G, 0)^2."""
    return overestimation_error(self.predicted_q, self.realised_returns)

  @property
  def value_error(self) -> float:
    """Mean over steps of Q - G (appendix B.5, figure 14)."""
    errors = self.value_errors
    return float(np.mean(errors)) if errors.size else float("nan")

  @property
  def squared_value_error(self) -> float:
    """Mean over steps of (Q - G)^2 (appendix B.5, figure 15)."""
    errors = self.value_errors
    return float(np.mean(errors**2)) if errors.size else float("nan")

  def summary(self) -> dict[str, float]:
    """Scalars for loggers (one CSV row per evaluation)."""
    return {
      "mean_return": self.mean_return,
      "std_return": float(np.std(self.episode_returns)) if self.num_episodes else float("nan"),
      "overestimation_error": self.overestimation_error,
      "value_error": self.value_error,
      "squared_value_error": self.squared_value_error,
      "q_mean": float(np.mean(self.predicted_q)) if self.predicted_q.size else float("nan"),
      "episodes": float(self.num_episodes),
      "episode_length": (float(np.mean(self.episode_lengths)) if self.num_episodes else float("nan")),
    }


def discounted_returns(rewards: np.ndarray, discount: float) -> np.ndarray:
  """G_t = sum_{k>=0} gamma^k r_{t+k} for one episode: G_t = r_t + gamma G_{t+1}, G_T = 0.

  Computed backwards in float64.
  """
  rewards = np.asarray(rewards, np.float64)
  out = np.zeros_like(rewards)
  g = 0.0
  for t in range(rewards.shape[0] - 1, -1, -1):
    g = rewards[t] + discount * g
    out[t] = g
  return out


def overestimation_error(predicted_q: np.ndarray, realised_returns: np.ndarray) -> float:
  """Section 3.2: mean_t max(Q_t - G_t, 0)^2 (NaN for no steps)."""
  q = np.asarray(predicted_q, np.float64)
  g = np.asarray(realised_returns, np.float64)
  if q.shape != g.shape:
    raise ValueError(f"predicted_q {q.shape} and realised_returns {g.shape} differ in shape")
  if not q.size:
    return float("nan")
  return float(np.mean(np.maximum(q - g, 0.0) ** 2))


def episode_seed(seed: int, index: int) -> int:
  """A 31-bit seed for environment `index` of an evaluation seeded `seed` (stable across runs)."""
  return int(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(index)]).generate_state(1)[0] >> 1)


class EvaluatorActor:
  """Plays a policy in a dm_env environment and records returns and predicted Q-values.

  `environment` is either a `dm_env.Environment` (used as it is, its own RNG carrying over between
  calls) or a factory `seed -> dm_env.Environment`; with a factory every `run_episodes` call builds
  a fresh environment seeded from the call's seed, so an evaluation depends only on (params, seed).

  The policy is jit-compiled once per actor; one host call per environment step (cheap for bsuite).
  Per-step keys are fold_in(fold_in(key, episode), t), so results do not depend on episode lengths.
  With `num_envs` = N > 1 (a factory only) N environments play in lockstep, one batched policy call
  per step for all of them (the Atari evaluation: 100 long episodes); environment i is seeded
  episode_seed(seed, 1 + i) and plays episodes i, i + N, ... in turn, so the result depends only on
  (params, seed, N).
  """

  def __init__(
    self,
    policy: Policy,
    environment: Union[dm_env.Environment, EnvironmentFactory],
    *,
    discount: float = 0.99,
    seed: int = 0,
    jit: bool = True,
  ):
    if not 0.0 <= discount <= 1.0:
      raise ValueError(f"discount must lie in [0, 1], got {discount}")
    self._policy = policy
    self._discount = float(discount)
    self._seed = int(seed)
    self._calls = 0
    if isinstance(environment, dm_env.Environment):
      self._environment: dm_env.Environment | None = environment
      self._factory: EnvironmentFactory | None = None
    elif callable(environment):
      self._environment = None
      self._factory = environment
    else:
      raise TypeError(
        f"environment must be a dm_env.Environment or a seed -> environment factory, got {type(environment).__name__}"
      )

    def act(params, key, episode, t, observation):
      step_key = jax.random.fold_in(jax.random.fold_in(key, episode), t)
      return policy(params, step_key, observation)

    self._act = jax.jit(act) if jit else act
    batched = jax.vmap(act, in_axes=(None, None, 0, 0, 0))
    self._act_batch = jax.jit(batched) if jit else batched

  @property
  def discount(self) -> float:
    return self._discount

  def run_episodes(
    self,
    policy_params: Any,
    num_episodes: int,
    *,
    seed: int | None = None,
    key: jax.Array | None = None,
    num_envs: int = 1,
  ) -> EvalResult:
    """Plays `num_episodes` whole episodes greedily and returns what they measured.

    Args:
      policy_params: the pytree the policy consumes (`learner.policy_params(state)`).
      num_episodes: episodes to play.
      seed: seeds both the policy key (unless `key` is given) and, with an environment factory, the
        environment. Default: the actor's seed plus the number of earlier calls.
      key: the policy's PRNG key (raw uint32[2] or typed); default derived from `seed`.
      num_envs: environments played in lockstep with batched policy calls (needs a factory); 1
        plays the episodes one after the other in one environment.
    """
    if num_episodes < 0:
      raise ValueError(f"num_episodes must be >= 0, got {num_episodes}")
    if int(num_envs) != num_envs or num_envs < 1:
      raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
    if num_envs > 1 and self._factory is None:
      raise ValueError(
        "num_envs > 1 needs an environment factory (seed -> dm_env.Environment), not a single environment"
      )
    if seed is None:
      seed = self._seed + self._calls
    self._calls += 1
    if key is None:
      key = jax.random.PRNGKey(episode_seed(seed, 0))
    if num_envs > 1:
      return self._run_lockstep(policy_params, num_episodes, seed, key, int(num_envs))
    if self._factory is not None:
      environment = self._factory(episode_seed(seed, 1))
    else:
      environment = self._environment

    returns, lengths, qs, gs, owners = [], [], [], [], []
    for episode in range(num_episodes):
      timestep = environment.reset()
      rewards, episode_q = [], []
      t = 0
      while not timestep.last():
        action, q = self._act(policy_params, key, episode, t, timestep.observation)
        action = np.asarray(action)
        action = int(action) if action.ndim == 0 else action  # float action vectors pass as they are
        episode_q.append(float(np.asarray(q)))
        timestep = environment.step(action)
        rewards.append(0.0 if timestep.reward is None else float(timestep.reward))
        t += 1
      rewards_arr = np.asarray(rewards, np.float64)
      returns.append(float(np.sum(rewards_arr)))
      lengths.append(t)
      qs.append(np.asarray(episode_q, np.float64))
      gs.append(discounted_returns(rewards_arr, self._discount))
      owners.append(np.full((t,), episode, np.int32))

    return self._result(returns, lengths, qs, gs, owners)

  def _result(self, returns, lengths, qs, gs, owners) -> EvalResult:
    def cat(parts, dtype):
      return np.concatenate(parts).astype(dtype) if parts else np.zeros((0,), dtype)

    return EvalResult(
      episode_returns=np.asarray(returns, np.float64),
      episode_lengths=np.asarray(lengths, np.int32),
      predicted_q=cat(qs, np.float64),
      realised_returns=cat(gs, np.float64),
      step_episode=cat(owners, np.int32),
      discount=self._discount,
    )

  def _run_lockstep(
    self, policy_params: Any, num_episodes: int, seed: int, key: jax.Array, num_envs: int
  ) -> EvalResult:
    """`run_episodes` with N environments stepped together and one [N]-batched policy call per step.

    Finished slots are padded with another slot's observation (fixed batch shape: one compilation)
    and their outputs ignored; environment i plays episodes i, i + N, ... Results are in episode order.
    """
    n = min(num_envs, num_episodes)
    if n == 0:
      return self._result([], [], [], [], [])
    envs = [self._factory(episode_seed(seed, 1 + i)) for i in range(n)]
    episode = list(range(n))  # the episode each slot plays (>= num_episodes: the slot is done)
    timesteps: list[Any] = [None] * n
    t = [0] * n
    rewards: list[list[float]] = [[] for _ in range(n)]
    q_values: list[list[float]] = [[] for _ in range(n)]
    done: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # episode -> (rewards, predicted q)

    def begin(i: int) -> None:
      """Resets slot i for its episode; an episode whose first timestep is already last is empty."""
      while episode[i] < num_episodes:
        timesteps[i] = envs[i].reset()
        if not timesteps[i].last():
          return
        done[episode[i]] = (np.zeros((0,)), np.zeros((0,)))
        episode[i] += n

    for i in range(n):
      begin(i)
    while True:
      active = [i for i in range(n) if episode[i] < num_episodes]
      if not active:
        break
      rows = [i if i in active else active[0] for i in range(n)]
      obs = np.stack([np.asarray(timesteps[i].observation) for i in rows])
      actions, qs = self._act_batch(
        policy_params,
        key,
        np.asarray([episode[i] for i in rows], np.int32),
        np.asarray([t[i] for i in rows], np.int32),
        obs,
      )
      actions, qs = jax.device_get((actions, qs))
      for i in active:
        q_values[i].append(float(qs[i]))
        timesteps[i] = envs[i].step(int(actions[i]) if np.ndim(actions[i]) == 0 else actions[i])
        reward = timesteps[i].reward
        rewards[i].append(0.0 if reward is None else float(reward))
        t[i] += 1
        if timesteps[i].last():
          done[episode[i]] = (np.asarray(rewards[i], np.float64), np.asarray(q_values[i], np.float64))
          rewards[i], q_values[i], t[i] = [], [], 0
          episode[i] += n
          begin(i)
    returns, lengths, qs_out, gs, owners = [], [], [], [], []
    for e in range(num_episodes):
      r, q = done[e]
      returns.append(float(np.sum(r)))
      lengths.append(len(r))
      qs_out.append(q)
      gs.append(discounted_returns(r, self._discount))
      owners.append(np.full((len(r),), e, np.int32))
    return self._result(returns, lengths, qs_out, gs, owners)


def random_policy(num_actions: int) -> Policy:
  """A uniformly random policy (the baseline row of result tables); reports Q = NaN."""

  def policy(params, key, observation):
    del params, observation
    action = jax.random.randint(key, (), 0, num_actions)
    return action, jax.numpy.float32(np.nan)

  return policy


# ------------------------------------------------------------------------------------------------
# Acting and evaluation.


def make_recurrent_policy(
  networks: Any, epsilon: float, value_rescaling: bool = True
) -> Callable[..., tuple[jax.Array, jax.Array, Any]]:
  """policy(params, key, observation, prev_action, prev_reward, is_first, state)
      -> (action int32[], Q(s, action) in return units float32[], next state).

  Greedy w.r.t. the network's outputs with probability 1 - epsilon, uniform otherwise; Q is
  h^{-1}(output) when the agent was trained with value rescaling (the logit for BC).
  `policy.initial_state(batch_size)` is the networks' zero state (what RecurrentEvaluator starts
  every episode from).
  """
  num_actions = networks.num_actions

  def policy(params, key, observation, prev_action, prev_reward, is_first, state):
    q, state = networks.step(
      params,
      jnp.asarray(observation)[None],
      jnp.asarray(prev_action)[None],
      jnp.asarray(prev_reward, jnp.float32)[None],
      jnp.asarray(is_first)[None],
      state,
    )
    q = q[0]
    k_explore, k_action = jax.random.split(key)
    greedy = jnp.argmax(q).astype(jnp.int32)
    random_action = jax.random.randint(k_action, (), 0, num_actions, dtype=jnp.int32)
    action = jnp.where(jax.random.uniform(k_explore) < epsilon, random_action, greedy)
    value = sequence_losses.inverse_value_rescale(q[action]) if value_rescaling else q[action]
    return action, value, state

  policy.initial_state = networks.initial_state
  return policy


class RecurrentEvaluator:
  """Plays a recurrent policy in a dm_env environment (state, previous action and reward carried).

  `environment` is a dm_env.Environment (its RNG carries over between calls) or a factory
  seed -> environment, built afresh as factory(episode_seed(seed, 1)) by every run_episodes call (as
  EvaluatorActor does), so that an evaluation depends only on (params, seed).
  """

  def __init__(
    self,
    networks: Any,
    environment,
    *,
    epsilon: float = EVALUATION_EPSILON,
    discount: float = 0.997,
    value_rescaling: bool = True,
    seed: int = 0,
    policy: Optional[Callable[..., Any]] = None,
  ):
    self._environment = environment
    self._discount = float(discount)
    self._seed = int(seed)
    policy = policy or make_recurrent_policy(networks, epsilon, value_rescaling)
    self._initial_state = policy.initial_state
    self._act = jax.jit(policy)

  @classmethod
  def from_policy(
    cls, policy: Callable[..., Any], environment, *, discount: float = 0.997, seed: int = 0
  ) -> "RecurrentEvaluator":
    """The evaluator of a policy from make_recurrent_policy (AgentBuilder.make_actor)."""
    return cls(None, environment, discount=discount, seed=seed, policy=policy)

  def run_episodes(self, params: Any, num_episodes: int, *, seed: Optional[int] = None) -> EvalResult:
    """Whole episodes with `params` (or PolicyParams); returns rbve.agents.actors.EvalResult."""
    params = getattr(params, "params", params)  # PolicyParams or bare network params
    seed = self._seed if seed is None else int(seed)
    key = jax.random.PRNGKey(episode_seed(seed, 0))
    environment = self._environment
    if not isinstance(environment, dm_env.Environment) and callable(environment):
      environment = environment(episode_seed(seed, 1))
    returns, lengths, qs, gs, owners = [], [], [], [], []
    for episode in range(num_episodes):
      ts = environment.reset()
      state = self._initial_state(1)
      prev_action, prev_reward, first = 0, 0.0, True
      rewards, values, t = [], [], 0
      while not ts.last():
        k = jax.random.fold_in(jax.random.fold_in(key, episode), t)
        action, value, state = self._act(params, k, ts.observation, prev_action, prev_reward, first, state)
        action = int(action)
        ts = environment.step(action)
        reward = 0.0 if ts.reward is None else float(ts.reward)
        rewards.append(reward)
        values.append(float(value))
        prev_action, prev_reward, first, t = action, reward, False, t + 1
      r = np.asarray(rewards, np.float64)
      returns.append(float(r.sum()))
      lengths.append(t)
      qs.append(np.asarray(values, np.float64))
      gs.append(discounted_returns(r, self._discount))
      owners.append(np.full((t,), episode, np.int32))
    cat = lambda parts, dtype: np.concatenate(parts).astype(dtype) if parts else np.zeros((0,), dtype)  # noqa: E731
    return EvalResult(
      episode_returns=np.asarray(returns, np.float64),
      episode_lengths=np.asarray(lengths, np.int32),
      predicted_q=cat(qs, np.float64),
      realised_returns=cat(gs, np.float64),
      step_episode=cat(owners, np.int32),
      discount=self._discount,
    )
