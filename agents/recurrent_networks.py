"""Recurrent Q-networks for partially observable data: the canonical R2D2 network and an MLP + LSTM.

Both are one `RecurrentQNetwork`: torso(o_t) ++ one_hot(a_{t-1}) ++ tanh(r_{t-1}) -> LSTM -> dueling head
  Q(h_t, a) = V(h_t) + A(h_t, a) - mean_a' A(h_t, a')        (Wang et al., 2016)
with the LSTM state reset to its initial value (zeros) at every step whose `is_first` is True, so one
unroll over episodes laid end to end equals separate unrolls of each (hk.ResetCore).

Canonical R2D2 (Kapturowski et al., 2019; the paper's table 6 "Canonical R2D2"): the Nature-DQN conv
torso (32 8x8/4, 64 4x4/2, 64 3x3/1) with a 512-unit dense layer, an LSTM of 512 units that also takes
the previous action (one-hot) and reward, and a dueling head of 512 hidden units per stream. For
DeepMind Lab, R2D2's paper also reports a variant with the IMPALA "deep" ResNet torso (Espeholt et al.,
2018: three sections of 16, 32, 32 channels, each a 3x3 conv, a 3x3/2 max-pool and two residual
blocks, then a 256-unit dense layer), which Acme's R2D2 uses for DMLab: `torso='impala'` selects it.
The previous reward enters squashed by tanh (as in Acme's OAR embedding): DMLab rewards reach 10 and
R2D2 trains on unclipped rewards (value rescaling), so the raw reward would be a badly scaled input.

Shapes: one step takes observation [B, *obs], prev_action [B] int, prev_reward [B], is_first [B] bool;
`unroll` takes the same with a time axis [B, T, ...] (batch-major, as `Sequences`) and returns
q [B, T, A] and the final state. Call the modules inside hk.transform; `make_recurrent_networks`
gives the transformed pure functions.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Sequence

import haiku as hk
import jax
import jax.numpy as jnp
import numpy as np

from rbve.agents.modules import BsuiteMLP, NatureDQNTorso, preprocess
from rbve.errors import ConfigError

R2D2_LSTM_SIZE = 512
R2D2_HEAD_HIDDEN = 512
IMPALA_CHANNELS = (16, 32, 32)
IMPALA_HIDDEN = 256
MLP_LSTM_HIDDEN_SIZES = (56, 56)  # the bsuite torso (table 4)
MLP_LSTM_SIZE = 56
TORSOS = ("nature", "impala", "mlp")

RecurrentState = hk.LSTMState


class ImpalaTorso(hk.Module):
  """IMPALA's deep ResNet torso (Espeholt et al., 2018).  [B, H, W, C] -> [B, 256].

  Per section (channels 16, 32, 32): conv 3x3/1 SAME, max-pool 3x3/2 SAME, then twice
  x + conv(relu(conv(relu(x)))); after the sections relu, flatten, relu(Linear(256)).
  """

  def __init__(
    self, channels: Sequence[int] = IMPALA_CHANNELS, hidden: int = IMPALA_HIDDEN, name: str = "impala_torso"
  ):
    super().__init__(name=name)
    self._channels = tuple(channels)
    self._hidden = hidden

  def __call__(self, observation: jax.Array) -> jax.Array:
    x = preprocess(observation)
    if x.ndim != 4:
      raise ConfigError(
        f"ImpalaTorso: observations must be [B, H, W, C] frames, found shape "
        f"{tuple(x.shape)}; use torso='mlp' for vector observations"
      )
    for i, c in enumerate(self._channels):
      x = hk.Conv2D(c, 3, 1, padding="SAME", name=f"section_{i}_conv")(x)
      x = hk.max_pool(x, window_shape=(1, 3, 3, 1), strides=(1, 2, 2, 1), padding="SAME")
      for j in range(2):
        y = hk.Conv2D(c, 3, 1, padding="SAME", name=f"section_{i}_res_{j}_a")(jax.nn.relu(x))
        y = hk.Conv2D(c, 3, 1, padding="SAME", name=f"section_{i}_res_{j}_b")(jax.nn.relu(y))
        x = x + y
    x = hk.Flatten()(jax.nn.relu(x))
    return jax.nn.relu(hk.Linear(self._hidden, name="linear")(x))


class DuelingHead(hk.Module):
  """Q = V + A - mean_a A, each stream relu(Linear(hidden)) then Linear.  [B, d] -> [B, A]."""

  def __init__(self, num_actions: int, hidden: int, name: str = "dueling_head"):
    super().__init__(name=name)
    self._num_actions = num_actions
    self._hidden = hidden

  def __call__(self, h: jax.Array) -> jax.Array:
    value = hk.nets.MLP([self._hidden, 1], name="value")(h)
    advantage = hk.nets.MLP([self._hidden, self._num_actions], name="advantage")(h)
    return value + advantage - jnp.mean(advantage, axis=-1, keepdims=True)


class RecurrentQNetwork(hk.Module):
  """torso ++ one_hot(prev_action) ++ tanh(prev_reward) -> LSTM (reset at is_first) -> head."""

  def __init__(
    self,
    num_actions: int,
    torso: Callable[[], hk.Module],
    *,
    lstm_size: int,
    head_hidden: int,
    dueling: bool = True,
    name: str = "recurrent_q_network",
  ):
    super().__init__(name=name)
    if num_actions < 1:
      raise ConfigError(f"recurrent network: num_actions must be >= 1, found {num_actions}")
    self._num_actions = num_actions
    self._torso = torso()
    self._core = hk.ResetCore(hk.LSTM(lstm_size, name="lstm"))
    self._lstm_size = lstm_size
    self._head = (
      DuelingHead(num_actions, head_hidden) if dueling else hk.nets.MLP([head_hidden, num_actions], name="head")
    )

  @property
  def num_actions(self) -> int:
    return self._num_actions

  def initial_state(self, batch_size: int | None) -> RecurrentState:
    return self._core.initial_state(batch_size)

  def _embed(self, observation, prev_action, prev_reward) -> jax.Array:
    features = self._torso(observation)
    action = jax.nn.one_hot(prev_action, self._num_actions, dtype=features.dtype)
    reward = jnp.tanh(jnp.asarray(prev_reward, features.dtype))[..., None]
    return jnp.concatenate([features, action, reward], axis=-1)

  def __call__(
    self, observation, prev_action, prev_reward, is_first, state: RecurrentState
  ) -> tuple[jax.Array, RecurrentState]:
    """One step: [B, ...] inputs -> (q [B, A], next state)."""
    x = self._embed(observation, prev_action, prev_reward)
    h, state = self._core((x, jnp.asarray(is_first, bool)), state)
    return self._head(h), state

  def unroll(
    self, observation, prev_action, prev_reward, is_first, state: RecurrentState
  ) -> tuple[jax.Array, RecurrentState]:
    """[B, T, ...] inputs -> (q [B, T, A], final state); torso and head are applied to all B*T at once."""
    b, t = prev_action.shape[:2]
    flat = lambda x: jnp.reshape(x, (b * t,) + tuple(x.shape[2:]))  # noqa: E731
    x = self._embed(flat(observation), flat(prev_action), flat(prev_reward))
    x = jnp.reshape(x, (b, t, -1)).swapaxes(0, 1)  # time-major for the LSTM
    reset = jnp.asarray(is_first, bool).swapaxes(0, 1)
    h, state = hk.dynamic_unroll(self._core, (x, reset), state, time_major=True)
    q = self._head(jnp.reshape(h.swapaxes(0, 1), (b * t, -1)))
    return jnp.reshape(q, (b, t, self._num_actions)), state


def r2d2_network(
  num_actions: int,
  *,
  torso: str = "nature",
  lstm_size: int = R2D2_LSTM_SIZE,
  head_hidden: int = R2D2_HEAD_HIDDEN,
  name: str = "r2d2_network",
) -> RecurrentQNetwork:
  """The canonical R2D2 network ('nature' torso) or its IMPALA-ResNet variant ('impala')."""
  if torso == "nature":
    make = NatureDQNTorso
  elif torso == "impala":
    make = ImpalaTorso
  else:
    raise ConfigError(f"r2d2_network: torso must be 'nature' or 'impala', found {torso!r}")
  return RecurrentQNetwork(num_actions, make, lstm_size=lstm_size, head_hidden=head_hidden, name=name)


def mlp_lstm_network(
  num_actions: int,
  *,
  hidden_sizes: Sequence[int] = MLP_LSTM_HIDDEN_SIZES,
  lstm_size: int = MLP_LSTM_SIZE,
  head_hidden: int | None = None,
  dueling: bool = True,
  name: str = "mlp_lstm_network",
) -> RecurrentQNetwork:
  """Vector observations: the bsuite MLP torso, an LSTM and a dueling head (hidden = lstm_size)."""
  return RecurrentQNetwork(
    num_actions,
    lambda: BsuiteMLP(hidden_sizes),
    lstm_size=lstm_size,
    head_hidden=head_hidden or lstm_size,
    dueling=dueling,
    name=name,
  )


def network_factory(kind: str, num_actions: int, **kwargs) -> Callable[[], RecurrentQNetwork]:
  """kind: 'r2d2' (kwargs of r2d2_network) or 'mlp_lstm' (kwargs of mlp_lstm_network)."""
  if kind == "r2d2":
    return lambda: r2d2_network(num_actions, **kwargs)
  if kind == "mlp_lstm":
    return lambda: mlp_lstm_network(num_actions, **kwargs)
  raise ConfigError(f"recurrent network kind must be 'r2d2' or 'mlp_lstm', found {kind!r}")


# ------------------------------------------------------------------------------------------------
# Transformed functions.


class RecurrentNetworks(NamedTuple):
  """Pure functions of a recurrent Q-network (haiku-transformed, no rng in apply).

  init(key) -> params
  unroll(params, observation, prev_action, prev_reward, is_first, state) -> (q [B, T, A], state)
  step(params, observation, prev_action, prev_reward, is_first, state) -> (q [B, A], state)
  initial_state(batch_size) -> state (zeros; needs no params)
  """

  init: Callable[..., Any]
  unroll: Callable[..., tuple[jax.Array, RecurrentState]]
  step: Callable[..., tuple[jax.Array, RecurrentState]]
  initial_state: Callable[[int], RecurrentState]
  num_actions: int
  observation_shape: tuple[int, ...]
  observation_dtype: np.dtype
  head: Any = None  # the rbve.agents.heads.RecurrentCore it was built for (None: built directly)


def make_recurrent_networks(
  make_network: Callable[[], RecurrentQNetwork],
  num_actions: int,
  observation_shape: Sequence[int],
  observation_dtype: Any = np.float32,
) -> RecurrentNetworks:
  """Transforms `make_network` (e.g. network_factory('r2d2', 15)) into `RecurrentNetworks`."""
  observation_shape = tuple(int(d) for d in observation_shape)
  observation_dtype = np.dtype(observation_dtype)

  def unroll_fn(observation, prev_action, prev_reward, is_first, state):
    return make_network().unroll(observation, prev_action, prev_reward, is_first, state)

  def step_fn(observation, prev_action, prev_reward, is_first, state):
    return make_network()(observation, prev_action, prev_reward, is_first, state)

  def initial_state_fn(batch_size):
    return make_network().initial_state(batch_size)

  unroll_t = hk.without_apply_rng(hk.transform(unroll_fn))
  step_t = hk.without_apply_rng(hk.transform(step_fn))
  state_t = hk.without_apply_rng(hk.transform(initial_state_fn))

  def initial_state(batch_size: int) -> RecurrentState:
    return state_t.apply({}, batch_size)

  def init(key) -> hk.Params:
    obs = jnp.zeros((1, 1) + observation_shape, observation_dtype)
    zeros_i = jnp.zeros((1, 1), jnp.int32)
    return unroll_t.init(key, obs, zeros_i, jnp.zeros((1, 1), jnp.float32), jnp.ones((1, 1), bool), initial_state(1))

  return RecurrentNetworks(
    init, unroll_t.apply, step_t.apply, initial_state, int(num_actions), observation_shape, observation_dtype
  )


def unroll_sequences(
  networks: RecurrentNetworks, params: hk.Params, batch: Any, state: RecurrentState | None = None, burn_in: int = 0
) -> tuple[jax.Array, RecurrentState]:
  """Unrolls over a `Sequences` batch from `state` (default: zeros). -> (q [B, T, A], final state).

  burn_in > 0 (static): the first `burn_in` steps are unrolled first and the state they leave has its
  gradient stopped (R2D2's burn-in); their q values are returned too (gradients reach the parameters
  through them, but not across the burn-in boundary).
  """
  if state is None:
    state = networks.initial_state(batch.prev_action.shape[0])
  inputs = (batch.observation, batch.prev_action, batch.prev_reward, batch.is_first)
  if burn_in <= 0:
    return networks.unroll(params, *inputs, state)
  head = [x[:, :burn_in] for x in inputs]
  tail = [x[:, burn_in:] for x in inputs]
  q_head, state = networks.unroll(params, *head, state)
  state = jax.lax.stop_gradient(state)
  q_tail, state = networks.unroll(params, *tail, state)
  return jnp.concatenate([q_head, q_tail], axis=1), state
