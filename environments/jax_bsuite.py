"""catch, cartpole and mountain_car as pure JAX functions (jit- and vmap-safe), bsuite's '/0' dynamics.

  env = make_environment('cartpole')
  state, timestep = env.reset(key)                 # initial state drawn with jax.random
  state, timestep = env.reset_to(initial)          # an explicit initial state (below)
  state, timestep = env.step(state, action)        # action: int32 scalar in [0, env.num_actions)

`timestep` is a `TimeStep(step_type, reward, discount, observation)`: step_type 0 first, 1 mid, 2 last
(dm_env's values), reward float32 (0 on the first timestep), discount float32 (1, and 0 on the last
timestep: bsuite 0.3.6 ends every episode, time limits included, with a termination), observation the
float32 vector rbve's evaluation environment gives (`rbve.environments.bsuite_envs`: bsuite's
observation flattened row-major to float32): catch 50 (the 10 x 5 board), cartpole 6
(x / 3, x_dot / 3, sin theta, cos theta, theta_dot, time_elapsed / 10), mountain_car 3
(position, velocity, t / 1000). Stepping a state after its last timestep goes on with the dynamics
(no auto-reset, unlike bsuite): callers mask finished episodes.

Initial states. bsuite draws them from a numpy RandomState at every reset; a JAX key cannot reproduce
that stream, so the initial state is an explicit argument: `reset_to(initial)` with
  catch         int32 []      the ball's column, U{0..4}
  cartpole      float32 [4]   (x, x_dot, theta, theta_dot), each U(-0.05, 0.05)
  mountain_car  float32 []    the position, U(-0.6, -0.4)
`bsuite_initial_states(task, seed, n)` returns the initial states of the first n episodes of
`bsuite_envs.make_environment(task, seed=seed)` (the same RandomState calls bsuite makes), so both
play the same episodes; `reset(key)` = `reset_to(env.sample_initial(key))` draws from the same
distributions with jax.random. See docs/decisions/0090-jax-bsuite-environments.md.

Precision: catch is exact. cartpole and mountain_car run in float32 where bsuite runs float64; the
elapsed-time observation and cartpole's time limit come from bsuite's own float64 accumulation of
0.01 (a table), so episode lengths at the time limit are exact. Tests check observations against
bsuite within 1e-4 absolute over whole random-action episodes, rewards, discounts and ends exactly.
"""

from __future__ import annotations

import dataclasses
import threading
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rbve.environments import bsuite_envs

FIRST, MID, LAST = 0, 1, 2  # dm_env.StepType values


class TimeStep(NamedTuple):
  """One timestep (arrays; batched under vmap)."""

  step_type: jax.Array  # int32: FIRST, MID or LAST
  reward: jax.Array  # float32
  discount: jax.Array  # float32
  observation: jax.Array  # float32 [obs_size]

  def first(self) -> jax.Array:
    return self.step_type == FIRST

  def last(self) -> jax.Array:
    return self.step_type == LAST


@dataclasses.dataclass(frozen=True)
class JaxEnvironment:
  """A pure environment: reset_to(initial) / step(state, action) and what describes them."""

  name: str
  num_actions: int
  observation_shape: tuple[int, ...]
  max_episode_steps: int  # the most steps an episode can take (its time limit)
  initial_shape: tuple[int, ...]
  initial_dtype: Any
  sample_initial: Callable[[jax.Array], jax.Array]  # key -> initial state (bsuite's distribution)
  reset_to: Callable[[jax.Array], tuple[Any, TimeStep]]
  step: Callable[[Any, jax.Array], tuple[Any, TimeStep]]

  def reset(self, key: jax.Array) -> tuple[Any, TimeStep]:
    """reset_to(sample_initial(key))."""
    return self.reset_to(self.sample_initial(key))


def _first(observation: jax.Array) -> TimeStep:
  return TimeStep(jnp.int32(FIRST), jnp.float32(0.0), jnp.float32(1.0), observation)


def _next(observation: jax.Array, reward: jax.Array, last: jax.Array) -> TimeStep:
  step_type = jnp.where(last, LAST, MID).astype(jnp.int32)
  discount = jnp.where(last, 0.0, 1.0).astype(jnp.float32)
  return TimeStep(step_type, jnp.asarray(reward, jnp.float32), discount, observation)


# --- catch (bsuite.environments.catch, rows 10, columns 5) -----------------------------------------

CATCH_ROWS, CATCH_COLUMNS = 10, 5


class CatchState(NamedTuple):
  ball_x: jax.Array  # int32
  ball_y: jax.Array  # int32
  paddle_x: jax.Array  # int32


def _catch_observation(s: CatchState) -> jax.Array:
  board = jnp.zeros((CATCH_ROWS * CATCH_COLUMNS,), jnp.float32)
  board = board.at[s.ball_y * CATCH_COLUMNS + s.ball_x].set(1.0)
  return board.at[(CATCH_ROWS - 1) * CATCH_COLUMNS + s.paddle_x].set(1.0)


def _catch_reset_to(ball_x: jax.Array) -> tuple[CatchState, TimeStep]:
  s = CatchState(jnp.asarray(ball_x, jnp.int32), jnp.int32(0), jnp.int32(CATCH_COLUMNS // 2))
  return s, _first(_catch_observation(s))


def _catch_step(s: CatchState, action: jax.Array) -> tuple[CatchState, TimeStep]:
  """paddle_x <- clip(paddle_x + a - 1, 0, 4); ball_y <- ball_y + 1; at the bottom row r = +-1."""
  paddle_x = jnp.clip(s.paddle_x + jnp.asarray(action, jnp.int32) - 1, 0, CATCH_COLUMNS - 1)
  s = CatchState(s.ball_x, s.ball_y + 1, paddle_x)
  last = s.ball_y == CATCH_ROWS - 1
  reward = jnp.where(last, jnp.where(s.paddle_x == s.ball_x, 1.0, -1.0), 0.0)
  return s, _next(_catch_observation(s), reward, last)


def _catch_sample(key: jax.Array) -> jax.Array:
  return jax.random.randint(key, (), 0, CATCH_COLUMNS, dtype=jnp.int32)


# --- cartpole (bsuite.environments.cartpole defaults) ---------------------------------------------

CARTPOLE_TIMESCALE = 0.01
CARTPOLE_MAX_TIME = 10.0
CARTPOLE_X_THRESHOLD = 3.0
CARTPOLE_HEIGHT_THRESHOLD = 0.8
CARTPOLE_INIT_RANGE = 0.05
_MASS_CART, _MASS_POLE, _LENGTH, _FORCE_MAG, _GRAVITY = 1.0, 0.1, 0.5, 10.0, 9.8


def _cartpole_time_table() -> tuple[np.ndarray, int]:
  """bsuite's float64 time_elapsed after t steps (0, 0.01, 0.02, ... accumulated), as the float32
  observation time_elapsed / max_time, and the first t with time_elapsed > max_time (1001)."""
  elapsed = [0.0]
  while not elapsed[-1] > CARTPOLE_MAX_TIME:
    elapsed.append(elapsed[-1] + CARTPOLE_TIMESCALE)
  table = (np.asarray(elapsed, np.float64) / CARTPOLE_MAX_TIME).astype(np.float32)
  return table, len(elapsed) - 1


CARTPOLE_TIME_OBS, CARTPOLE_MAX_STEPS = _cartpole_time_table()


class CartpoleState(NamedTuple):
  x: jax.Array  # float32
  x_dot: jax.Array
  theta: jax.Array
  theta_dot: jax.Array
  t: jax.Array  # int32 steps taken (time_elapsed = bsuite's accumulation of t timescales)


def _cartpole_observation(s: CartpoleState) -> jax.Array:
  time_obs = jnp.asarray(CARTPOLE_TIME_OBS)[jnp.minimum(s.t, CARTPOLE_MAX_STEPS)]
  return jnp.stack(
    [
      s.x / CARTPOLE_X_THRESHOLD,
      s.x_dot / CARTPOLE_X_THRESHOLD,
      jnp.sin(s.theta),
      jnp.cos(s.theta),
      s.theta_dot,
      time_obs,
    ]
  ).astype(jnp.float32)


def _cartpole_reset_to(initial: jax.Array) -> tuple[CartpoleState, TimeStep]:
  v = jnp.asarray(initial, jnp.float32)
  s = CartpoleState(v[0], v[1], v[2], v[3], jnp.int32(0))
  return s, _first(_cartpole_observation(s))


def _cartpole_step(s: CartpoleState, action: jax.Array) -> tuple[CartpoleState, TimeStep]:
  """bsuite's step_cartpole (Euler, timescale 0.01); r = 1 while cos theta > 0.8 and |x| < 3, which
  also ends the episode when it fails, as does time_elapsed > 10."""
  force = (jnp.asarray(action, jnp.float32) - 1.0) * _FORCE_MAG
  cos, sin = jnp.cos(s.theta), jnp.sin(s.theta)
  pl = _MASS_POLE * _LENGTH
  m_total = _MASS_CART + _MASS_POLE
  temp = (force + pl * s.theta_dot**2 * sin) / m_total
  theta_acc = (_GRAVITY * sin - cos * temp) / (_LENGTH * (4 / 3 - _MASS_POLE * cos**2 / m_total))
  x_acc = temp - pl * theta_acc * cos / m_total
  dt = CARTPOLE_TIMESCALE
  s = CartpoleState(
    x=s.x + dt * s.x_dot,
    x_dot=s.x_dot + dt * x_acc,
    theta=jnp.remainder(s.theta + dt * s.theta_dot, 2 * np.pi).astype(jnp.float32),
    theta_dot=s.theta_dot + dt * theta_acc,
    t=s.t + 1,
  )
  is_reward = (jnp.cos(s.theta) > CARTPOLE_HEIGHT_THRESHOLD) & (jnp.abs(s.x) < CARTPOLE_X_THRESHOLD)
  last = (s.t >= CARTPOLE_MAX_STEPS) | ~is_reward
  return s, _next(_cartpole_observation(s), jnp.where(is_reward, 1.0, 0.0), last)


def _cartpole_sample(key: jax.Array) -> jax.Array:
  return jax.random.uniform(key, (4,), jnp.float32, -CARTPOLE_INIT_RANGE, CARTPOLE_INIT_RANGE)


# --- mountain_car (bsuite.environments.mountain_car, max_steps 1000) -------------------------------

MC_MAX_STEPS = 1000
_MC_MIN_POS, _MC_MAX_POS, _MC_MAX_SPEED, _MC_GOAL = -1.2, 0.6, 0.07, 0.5
_MC_FORCE, _MC_GRAVITY = 0.001, 0.0025


class MountainCarState(NamedTuple):
  position: jax.Array  # float32
  velocity: jax.Array  # float32
  t: jax.Array  # int32


def _mc_observation(s: MountainCarState) -> jax.Array:
  return jnp.stack([s.position, s.velocity, s.t.astype(jnp.float32) / MC_MAX_STEPS]).astype(jnp.float32)


def _mc_reset_to(position: jax.Array) -> tuple[MountainCarState, TimeStep]:
  s = MountainCarState(jnp.asarray(position, jnp.float32), jnp.float32(0.0), jnp.int32(0))
  return s, _first(_mc_observation(s))


def _mc_step(s: MountainCarState, action: jax.Array) -> tuple[MountainCarState, TimeStep]:
  """v <- clip(v + (a - 1) 0.001 - 0.0025 cos 3p, +-0.07); p <- clip(p + v, -1.2, 0.6) (v >= 0 at the
  left wall); r = -1; the episode ends at p >= 0.5 or after 1000 steps."""
  force = (jnp.asarray(action, jnp.float32) - 1.0) * _MC_FORCE
  velocity = s.velocity + (force + jnp.cos(3 * s.position) * -_MC_GRAVITY)
  velocity = jnp.clip(velocity, -_MC_MAX_SPEED, _MC_MAX_SPEED)
  position = jnp.clip(s.position + velocity, _MC_MIN_POS, _MC_MAX_POS)
  velocity = jnp.where(position == jnp.float32(_MC_MIN_POS), jnp.clip(velocity, 0.0, _MC_MAX_SPEED), velocity)
  s = MountainCarState(position.astype(jnp.float32), velocity.astype(jnp.float32), s.t + 1)
  last = (s.position >= _MC_GOAL) | (s.t >= MC_MAX_STEPS)
  return s, _next(_mc_observation(s), jnp.float32(-1.0), last)


def _mc_sample(key: jax.Array) -> jax.Array:
  return jax.random.uniform(key, (), jnp.float32, -0.6, -0.4)


# --- by task name ----------------------------------------------------------------------------------

ENVIRONMENTS: dict[str, JaxEnvironment] = {
  "catch": JaxEnvironment(
    "catch",
    3,
    (CATCH_ROWS * CATCH_COLUMNS,),
    CATCH_ROWS - 1,
    (),
    jnp.int32,
    _catch_sample,
    _catch_reset_to,
    _catch_step,
  ),
  "cartpole": JaxEnvironment(
    "cartpole", 3, (6,), CARTPOLE_MAX_STEPS, (4,), jnp.float32, _cartpole_sample, _cartpole_reset_to, _cartpole_step
  ),
  "mountain_car": JaxEnvironment(
    "mountain_car", 3, (3,), MC_MAX_STEPS, (), jnp.float32, _mc_sample, _mc_reset_to, _mc_step
  ),
}


def make_environment(task: str) -> JaxEnvironment:
  """The JAX version of bsuite `task` ('/0' settings, no action noise: the evaluation environment)."""
  return ENVIRONMENTS[bsuite_envs.check_task(task)]


_RNG = threading.local()


def _reseeded(seed: int) -> np.random.RandomState:
  """This thread's RandomState, reseeded: the stream of RandomState(seed) (a reseed costs about 2 us,
  a new RandomState 90 us, the main host cost of a short in-graph evaluation)."""
  rng = getattr(_RNG, "rng", None)
  if rng is None:
    rng = _RNG.rng = np.random.RandomState()
  rng.seed(seed)
  return rng


def bsuite_initial_states(task: str, seed: int, num_episodes: int) -> np.ndarray:
  """The initial states (`reset_to`'s argument) of the first `num_episodes` episodes of
  `bsuite_envs.make_environment(task, seed=seed)`: bsuite's own RandomState calls, in its order.

  [num_episodes, *initial_shape], int32 (catch) or float32 (cartpole, mountain_car; bsuite's float64
  draws rounded).
  """
  bsuite_envs.check_task(task)
  rng = _reseeded(bsuite_envs.derived_seed(seed, bsuite_envs.ENV_STREAM))
  if task == "catch":
    return np.asarray([rng.randint(CATCH_COLUMNS) for _ in range(num_episodes)], np.int32)
  if task == "cartpole":
    r = CARTPOLE_INIT_RANGE
    draws = [[rng.uniform(low=-r, high=r) for _ in range(4)] for _ in range(num_episodes)]
    return np.asarray(draws, np.float64).reshape(num_episodes, 4).astype(np.float32)
  return np.asarray([rng.uniform(-0.6, -0.4) for _ in range(num_episodes)], np.float64).astype(np.float32)
