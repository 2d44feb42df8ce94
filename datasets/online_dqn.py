"""A small online DQN (Mnih et al. 2015) in JAX/Haiku that generates the bsuite datasets (app. C.1).

Self-contained on purpose: the data generator must not depend on the offline agents it feeds.
  Q-network    MLP (56, 56) -> num_actions (table 4)
  loss         Huber_delta(y - Q(s_t, a_t)), y = R_t^(n) + gamma_t^(n) max_a Q_target(s_{t+n}, a)
               with R_t^(n) = sum_{k<n} (prod_{j<k} gamma d_{t+j}) r_{t+k},
               gamma_t^(n) = prod_{k<n} gamma d_{t+k} (d = the environment's discount, 0 at a
               terminal step); double_q=True picks the argmax with the online network.
  optimiser    Adam
  replay       uniform, numpy ring buffer of n-step transitions
  exploration  epsilon-greedy, epsilon decayed linearly from epsilon_start to epsilon_end over
               epsilon_decay_steps actor steps
  learning     once the replay holds min_replay_size transitions, one update per steps_per_update
               actor steps; updates_per_call updates are fused in one jit call (lax.scan over
               host-sampled batches) to amortise dispatch; the target network is copied every
               target_update_period updates.
Acting is one tiny jit call (greedy argmax) per greedy step; exploratory steps skip the network.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import numpy as np

from rbve.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class OnlineDQNConfig:
  """Online DQN settings; the defaults are table 4's online column (steps are actor steps)."""

  hidden_sizes: tuple[int, ...] = (56, 56)
  learning_rate: float = 1e-3  # not in table 4: Acme's DQN default
  discount: float = 0.99
  batch_size: int = 128
  n_step: int = 1  # not in table 4 (Acme's default is 5)
  target_update_period: int = 2500  # learner updates between target-network copies
  min_replay_size: int = 20_000
  max_replay_size: int = 1_000_000
  epsilon_start: float = 1.0
  epsilon_end: float = 0.01
  epsilon_decay_steps: int = 250_000
  steps_per_update: int = 1  # actor steps per learner update (Acme: batch_size / samples_per_insert)
  updates_per_call: int = 1  # learner updates fused into one jit call
  huber_delta: float = 1.0
  double_q: bool = False
  adam_eps: float = 1e-8

  def validate(self) -> "OnlineDQNConfig":
    positive = (
      "learning_rate",
      "batch_size",
      "n_step",
      "target_update_period",
      "max_replay_size",
      "steps_per_update",
      "updates_per_call",
      "huber_delta",
    )
    for name in positive:
      if not getattr(self, name) > 0:
        raise ConfigError(f"OnlineDQNConfig.{name} must be > 0; found {getattr(self, name)}")
    if not 0.0 <= self.epsilon_end <= self.epsilon_start <= 1.0:
      raise ConfigError(
        "OnlineDQNConfig: need 0 <= epsilon_end <= epsilon_start <= 1; found "
        f"{self.epsilon_start} -> {self.epsilon_end}"
      )
    if self.min_replay_size < 0 or self.epsilon_decay_steps < 0:
      raise ConfigError("OnlineDQNConfig: min_replay_size and epsilon_decay_steps must be >= 0")
    if not 0.0 <= self.discount <= 1.0:
      raise ConfigError(f"OnlineDQNConfig.discount must lie in [0, 1]; found {self.discount}")
    return self


TABLE4_ONLINE = OnlineDQNConfig()

# Per-task settings (docs/data.md, 'bsuite datasets', says why each differs from table 4): table 4's 20k minimum
# replay and 250k-step epsilon decay exceed or dwarf the episode budgets, so the replay warm-up, the
# decay and the target period are scaled to each run's length, as Acme's bsuite defaults are.
TASK_CONFIGS: dict[str, OnlineDQNConfig] = {
  "catch": OnlineDQNConfig(
    min_replay_size=500,
    epsilon_decay_steps=5_000,
    target_update_period=100,
    steps_per_update=1,
    updates_per_call=8,
  ),
  "cartpole": OnlineDQNConfig(
    n_step=5,
    min_replay_size=1_000,
    epsilon_decay_steps=20_000,
    target_update_period=250,
    steps_per_update=4,
    updates_per_call=8,
  ),
  "mountain_car": OnlineDQNConfig(
    n_step=5,
    min_replay_size=1_000,
    epsilon_decay_steps=20_000,
    target_update_period=250,
    steps_per_update=2,
    updates_per_call=8,
  ),
}


def online_dqn_config(task: str, **overrides: Any) -> OnlineDQNConfig:
  """The per-task online DQN config, with field overrides."""
  if task not in TASK_CONFIGS:
    raise ConfigError(f"no online DQN config for task {task!r}: expected one of {', '.join(TASK_CONFIGS)}")
  fields = {f.name for f in dataclasses.fields(OnlineDQNConfig)}
  unknown = sorted(set(overrides) - fields)
  if unknown:
    raise ConfigError(f"unknown OnlineDQNConfig field(s) {unknown}: expected some of {sorted(fields)}")
  return dataclasses.replace(TASK_CONFIGS[task], **overrides).validate()


def config_to_dict(config: OnlineDQNConfig) -> dict[str, Any]:
  d = dataclasses.asdict(config)
  d["hidden_sizes"] = list(d["hidden_sizes"])
  return d


class ReplayBuffer:
  """Uniform replay of n-step transitions in growing numpy arrays (capacity max_size, FIFO)."""

  def __init__(self, obs_shape: tuple[int, ...], max_size: int, initial: int = 4096):
    self._obs_shape = tuple(obs_shape)
    self._max = int(max_size)
    self._cap = 0
    self._size = 0
    self._next = 0
    self._data: dict[str, np.ndarray] = {}
    self._grow(min(initial, self._max))

  def _grow(self, capacity: int) -> None:
    new = {
      "observation": np.zeros((capacity,) + self._obs_shape, np.float32),
      "action": np.zeros((capacity,), np.int32),
      "reward": np.zeros((capacity,), np.float32),
      "discount": np.zeros((capacity,), np.float32),
      "next_observation": np.zeros((capacity,) + self._obs_shape, np.float32),
    }
    for k, v in self._data.items():
      new[k][: self._size] = v[: self._size]
    self._data = new
    self._cap = capacity

  def __len__(self) -> int:
    return self._size

  def add(self, observation, action, reward, discount, next_observation) -> None:
    if self._next >= self._cap and self._cap < self._max:
      self._grow(min(2 * self._cap, self._max))
    i = self._next
    d = self._data
    d["observation"][i] = observation
    d["action"][i] = action
    d["reward"][i] = reward
    d["discount"][i] = discount
    d["next_observation"][i] = next_observation
    self._next = (i + 1) % self._max
    self._size = min(self._size + 1, self._max)

  def sample(self, rng: np.random.Generator, shape: tuple[int, ...]) -> dict[str, np.ndarray]:
    idx = rng.integers(self._size, size=shape)
    return {k: v[idx] for k, v in self._data.items()}


class LearnerState(NamedTuple):
  params: Any
  target_params: Any
  opt_state: Any
  num_updates: Any


class OnlineDQN:
  """Epsilon-greedy DQN actor and learner: observe_first(obs), then act(obs) / observe(...)."""

  def __init__(self, obs_shape: tuple[int, ...], num_actions: int, config: OnlineDQNConfig, seed: int):
    import haiku as hk
    import jax
    import jax.numpy as jnp
    import optax
    from jax.flatten_util import ravel_pytree

    self.config = config = config.validate()
    self.num_actions = int(num_actions)
    self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7]))

    def q_fn(obs):
      return hk.nets.MLP(list(config.hidden_sizes) + [self.num_actions])(obs)

    net = hk.without_apply_rng(hk.transform(q_fn))
    optimizer = optax.adam(config.learning_rate, eps=config.adam_eps)
    params = net.init(jax.random.PRNGKey(int(seed)), jnp.zeros((1,) + tuple(obs_shape), jnp.float32))
    target_params = jax.tree.map(jnp.copy, params)  # separate buffers: the update donates its state
    self._state = LearnerState(params, target_params, optimizer.init(params), jnp.zeros((), jnp.int32))

    def loss_fn(params, target_params, batch):
      q_tm1 = net.apply(params, batch["observation"])
      q_t_target = net.apply(target_params, batch["next_observation"])
      if config.double_q:
        a_t = jnp.argmax(net.apply(params, batch["next_observation"]), axis=-1)
      else:
        a_t = jnp.argmax(q_t_target, axis=-1)
      v_t = jnp.take_along_axis(q_t_target, a_t[:, None], axis=-1)[:, 0]
      target = jax.lax.stop_gradient(batch["reward"] + batch["discount"] * v_t)
      q_a = jnp.take_along_axis(q_tm1, batch["action"][:, None], axis=-1)[:, 0]
      td = target - q_a
      abs_td = jnp.abs(td)
      quad = jnp.minimum(abs_td, config.huber_delta)
      loss = 0.5 * quad**2 + config.huber_delta * (abs_td - quad)
      return jnp.mean(loss), jnp.mean(q_a)

    def one_update(state: LearnerState, batch):
      (loss, q_mean), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, state.target_params, batch)
      updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
      params = optax.apply_updates(state.params, updates)
      num_updates = state.num_updates + 1
      copy = num_updates % config.target_update_period == 0
      target_params = jax.tree.map(lambda p, t: jnp.where(copy, p, t), params, state.target_params)
      return LearnerState(params, target_params, opt_state, num_updates), (loss, q_mean)

    def update(state: LearnerState, batches):
      state, (loss, q_mean) = jax.lax.scan(one_update, state, batches)
      return state, ravel_pytree(state.params)[0], jnp.mean(loss), jnp.mean(q_mean)

    # The actor reads the parameters as one flat vector: a jit call with one array argument
    # dispatches about twice as fast as one with the parameter pytree (25 vs 50 us per call here).
    flat, unravel = ravel_pytree(params)
    self._flat_params = flat
    self._update = jax.jit(update, donate_argnums=0)
    self._greedy = jax.jit(lambda flat, obs: jnp.argmax(net.apply(unravel(flat), obs[None])[0]))
    self.q_values = jax.jit(net.apply)
    self._replay = ReplayBuffer(tuple(obs_shape), config.max_replay_size)
    # (obs, action, reward, d) of the open n-step window
    self._pending: list[tuple[np.ndarray, int, float, float]] = []
    self._last_obs: np.ndarray | None = None
    self.actor_steps = 0
    self.num_updates = 0
    self.last_loss = float("nan")

  @property
  def params(self):
    return self._state.params

  def epsilon(self) -> float:
    c = self.config
    if c.epsilon_decay_steps == 0:
      return c.epsilon_end
    frac = min(self.actor_steps / c.epsilon_decay_steps, 1.0)
    return c.epsilon_start + frac * (c.epsilon_end - c.epsilon_start)

  def act(self, observation: np.ndarray) -> int:
    """Epsilon-greedy action for one observation."""
    if self._rng.random() < self.epsilon():
      return int(self._rng.integers(self.num_actions))
    return self.greedy_action(observation)

  def greedy_action(self, observation: np.ndarray) -> int:
    """argmax_a Q(observation, a) under the current parameters."""
    return int(self._greedy(self._flat_params, observation))

  def observe_first(self, observation: np.ndarray) -> None:
    self._pending.clear()
    self._last_obs = observation

  def observe(self, action: int, reward: float, discount: float, next_observation: np.ndarray, last: bool) -> None:
    """Records (s, a, r, d, s'), emits n-step transitions to the replay and learns when due."""
    c = self.config
    self._pending.append((self._last_obs, int(action), float(reward), float(discount)))
    self._last_obs = next_observation
    if len(self._pending) == c.n_step:
      self._emit(next_observation)
    if last:
      while self._pending:
        self._emit(next_observation)
    self.actor_steps += 1
    period = c.steps_per_update * c.updates_per_call
    if self.actor_steps % period == 0 and len(self._replay) >= max(c.min_replay_size, c.batch_size):
      self.learn()

  def _emit(self, bootstrap_obs: np.ndarray) -> None:
    gamma = self.config.discount
    ret, disc = 0.0, 1.0
    for _, _, r, d in self._pending:
      ret += disc * r
      disc *= gamma * d
    obs, action = self._pending[0][0], self._pending[0][1]
    self._replay.add(obs, action, ret, disc, bootstrap_obs)
    self._pending.pop(0)

  def learn(self) -> None:
    c = self.config
    batches = self._replay.sample(self._rng, (c.updates_per_call, c.batch_size))
    self._state, self._flat_params, loss, _ = self._update(self._state, batches)
    self.num_updates += c.updates_per_call
    self.last_loss = loss
