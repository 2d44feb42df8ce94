"""The JAX bsuite environments step for step against bsuite's own (rbve's evaluation environments)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rbve.environments import bsuite_envs
from rbve.environments import jax_bsuite as jb

# float32 here, float64 in bsuite: the largest observation difference over the episodes below is about
# 2e-5 (cartpole, ~120 steps) and 3e-6 (mountain_car, 1000 steps); catch is exact.
OBS_ATOL = {"catch": 0.0, "cartpole": 1e-4, "mountain_car": 1e-4}


def _compiled(env):
  return jax.jit(env.reset_to), jax.jit(env.step)


def _play(task, seed, episodes, choose):
  """Plays `episodes` episodes of the bsuite environment of `seed` and of the JAX one from the same
  initial states with the same actions, comparing every timestep. Returns the episode lengths."""
  env = jb.make_environment(task)
  reset_to, step = _compiled(env)
  ref = bsuite_envs.make_environment(task, seed=seed)
  initial = jb.bsuite_initial_states(task, seed, episodes)
  assert initial.shape == (episodes, *env.initial_shape)
  rng = np.random.default_rng(1000 + seed)
  lengths = []
  for e in range(episodes):
    ts = ref.reset()
    state, jts = reset_to(initial[e])
    np.testing.assert_allclose(np.asarray(jts.observation), ts.observation, rtol=0, atol=OBS_ATOL[task])
    assert int(jts.step_type) == jb.FIRST and ts.first()
    n = 0
    while not ts.last():
      a = choose(rng, ts.observation)
      ts = ref.step(a)
      state, jts = step(state, jnp.int32(a))
      n += 1
      obs = np.asarray(jts.observation)
      assert obs.dtype == np.float32 and obs.shape == ts.observation.shape == env.observation_shape
      np.testing.assert_allclose(
        obs, ts.observation, rtol=0, atol=OBS_ATOL[task], err_msg=f"{task} seed {seed} episode {e} step {n}"
      )
      assert float(jts.reward) == ts.reward, (task, seed, e, n)
      assert float(jts.discount) == ts.discount, (task, seed, e, n)
      assert bool(jts.last()) == ts.last(), (task, seed, e, n)
      assert n <= env.max_episode_steps
    lengths.append(n)
  return lengths


def _random(rng, obs):
  del obs
  return int(rng.integers(3))


@pytest.mark.parametrize("task", jb.ENVIRONMENTS)
def test_random_actions_match_bsuite(task):
  lengths = []
  for seed in (0, 1, 7):
    lengths += _play(task, seed, 3, _random)
  if task == "catch":
    assert lengths == [9] * 9
  if task == "mountain_car":  # random actions never reach the goal: every episode hits the limit
    assert lengths == [1000] * 9
  if task == "cartpole":
    assert len(set(lengths)) > 3  # the pole falls at different times


def test_catch_initial_states_are_bsuites():
  # The ball column of the first observation of each episode of bsuite's environment of seed 5.
  ref = bsuite_envs.make_environment("catch", seed=5)
  columns = [int(np.argmax(ref.reset().observation[:5])) for _ in range(20)]
  np.testing.assert_array_equal(jb.bsuite_initial_states("catch", 5, 20), columns)
  assert len(set(columns)) > 1


def test_mountain_car_goal_matches_bsuite():
  # Pushing with the velocity reaches the goal in about 120 steps: the goal end, not the time limit.
  def push(rng, obs):
    del rng
    return 2 if obs[1] >= 0 else 0

  lengths = _play("mountain_car", 3, 2, push)
  assert all(100 < n < 200 for n in lengths), lengths


def test_cartpole_time_limit_step_for_step():
  """A balancing controller keeps bsuite's pole up to the time limit (1001 steps). The pole is
  unstable, so float32 and float64 trajectories under one action sequence part after a few hundred
  steps; here every JAX step starts from bsuite's state (rounded to float32) and must give bsuite's
  next observation, reward, discount and end, the time-limit end included."""
  from bsuite.environments import cartpole

  env = jb.make_environment("cartpole")
  step = jax.jit(env.step)
  ref = cartpole.Cartpole(seed=bsuite_envs.derived_seed(3, bsuite_envs.ENV_STREAM))
  ts = ref.reset()
  n = 0
  while not ts.last():
    s = ref._state  # bsuite's float64 state: the only way to start both from the same state
    theta = (s.theta + np.pi) % (2 * np.pi) - np.pi
    u = theta + 0.3 * s.theta_dot + 0.05 * s.x + 0.15 * s.x_dot
    a = 2 if u > 0.01 else (0 if u < -0.01 else 1)
    state = jb.CartpoleState(*(jnp.float32(v) for v in (s.x, s.x_dot, s.theta, s.theta_dot)), jnp.int32(n))
    ts = ref.step(a)
    _, jts = step(state, jnp.int32(a))
    n += 1
    np.testing.assert_allclose(
      np.asarray(jts.observation), ts.observation.reshape(-1), rtol=0, atol=1e-5, err_msg=f"step {n}"
    )
    assert (float(jts.reward), float(jts.discount), bool(jts.last())) == (ts.reward, ts.discount, ts.last()), n
  assert n == jb.CARTPOLE_MAX_STEPS == 1001 == env.max_episode_steps
  assert ts.reward == 1.0  # the episode ended at the time limit, not by a fall
  assert float(jts.observation[5]) == np.float32(ref._state.time_elapsed / 10.0)


@pytest.mark.parametrize("task", jb.ENVIRONMENTS)
def test_jit_and_vmap(task):
  """reset(key) draws bsuite's initial-state distribution; vmapped steps equal one-by-one steps."""
  env = jb.make_environment(task)
  keys = jax.random.split(jax.random.PRNGKey(0), 64)
  initial = jax.vmap(env.sample_initial)(keys)
  assert initial.shape == (64, *env.initial_shape) and initial.dtype == env.initial_dtype
  if task == "catch":
    assert set(np.asarray(initial).tolist()) == {0, 1, 2, 3, 4}
  elif task == "cartpole":
    assert np.all(np.abs(np.asarray(initial)) <= 0.05) and np.std(np.asarray(initial)) > 0.01
  else:
    assert np.all((np.asarray(initial) >= -0.6) & (np.asarray(initial) <= -0.4))
  states, ts = jax.jit(jax.vmap(env.reset))(keys)
  assert ts.observation.shape == (64, *env.observation_shape)
  assert np.all(np.asarray(ts.step_type) == jb.FIRST)
  actions = jnp.arange(64, dtype=jnp.int32) % 3
  batched_states, batched = jax.jit(jax.vmap(env.step))(states, actions)
  _, one = jax.jit(env.step)(jax.tree.map(lambda x: x[5], states), actions[5])
  # Equal up to float32 rounding (XLA vectorises the batched sin/cos and divisions differently).
  np.testing.assert_allclose(np.asarray(batched.observation[5]), np.asarray(one.observation), rtol=1e-6, atol=1e-7)
  assert float(batched.reward[5]) == float(one.reward)
  assert jax.tree.structure(batched_states) == jax.tree.structure(states)
