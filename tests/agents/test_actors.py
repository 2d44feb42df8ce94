"""The evaluator actor on hand-made trajectories and on the real bsuite catch environment."""

from __future__ import annotations

import dm_env
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from dm_env import specs

from rbve.agents import actors
from rbve.environments import bsuite_envs

GAMMA = 0.99
ROWS, COLUMNS = 10, 5


class ScriptedEnvironment(dm_env.Environment):
  """One episode with the given rewards (terminal at the end), observation = step index."""

  def __init__(self, rewards):
    self._rewards = list(rewards)
    self._t = 0

  def reset(self):
    self._t = 0
    return dm_env.restart(np.float32(0))

  def step(self, action):
    del action
    r = self._rewards[self._t]
    self._t += 1
    obs = np.float32(self._t)
    if self._t == len(self._rewards):
      return dm_env.termination(r, obs)
    return dm_env.transition(r, obs)

  def observation_spec(self):
    return specs.Array((), np.float32)

  def action_spec(self):
    return specs.DiscreteArray(3)


def catch_factory(seed: int):
  return bsuite_envs.make_environment("catch", seed=seed)


def constant_q_policy(q: float, action: int = 1):
  def policy(params, key, observation):
    del params, key, observation
    return jnp.int32(action), jnp.float32(q)

  return policy


def test_discounted_returns_and_overestimation_by_hand():
  returns = actors.discounted_returns
  np.testing.assert_allclose(returns(np.array([0.0, 0.0, 1.0]), 0.5), [0.25, 0.5, 1.0])
  np.testing.assert_allclose(returns(np.array([1.0, 2.0, 3.0]), 0.5), [2.75, 3.5, 3.0])
  # max(Q - G, 0)^2 = [0.5^2, 0, 1^2] -> mean 1.25 / 3
  q, g = np.array([1.0, 2.0, 0.0]), np.array([0.5, 3.0, -1.0])
  assert actors.overestimation_error(q, g) == pytest.approx(1.25 / 3)


def test_scripted_episode_matches_hand_computation():
  # rewards 1, 2, 3 with gamma 0.5: G = [2.75, 3.5, 3]; Q = 3 everywhere.
  actor = actors.EvaluatorActor(constant_q_policy(3.0), ScriptedEnvironment([1.0, 2.0, 3.0]), discount=0.5)
  result = actor.run_episodes(None, 2, seed=0)
  np.testing.assert_array_equal(result.episode_returns, [6.0, 6.0])
  np.testing.assert_array_equal(result.episode_lengths, [3, 3])
  np.testing.assert_allclose(result.realised_returns, [2.75, 3.5, 3.0] * 2)
  np.testing.assert_allclose(result.predicted_q, [3.0] * 6)
  np.testing.assert_array_equal(result.step_episode, [0, 0, 0, 1, 1, 1])
  assert result.mean_return == 6.0
  # max(3 - G, 0)^2 = [0.0625, 0, 0] per episode
  assert result.overestimation_error == pytest.approx(0.0625 / 3)
  assert result.value_error == pytest.approx(((3 - 2.75) + (3 - 3.5) + 0.0) / 3)
  assert result.summary()["overestimation_error"] == pytest.approx(0.0625 / 3)


def ball_columns(seed: int, episodes: int) -> np.ndarray:
  """The ball's column in each episode of catch built by make_environment(seed=seed)."""
  rng = np.random.RandomState(bsuite_envs.derived_seed(seed, bsuite_envs.ENV_STREAM))
  return np.array([rng.randint(COLUMNS) for _ in range(episodes)])


def test_always_stay_on_catch_has_the_known_returns():
  # The paddle starts in the middle column (2) and stays: +1 iff the ball falls in column 2.
  episodes, seed, q = 40, 3, 0.5
  env = bsuite_envs.make_environment("catch", epsilon=0.0, seed=seed)
  actor = actors.EvaluatorActor(constant_q_policy(q, action=1), env, discount=GAMMA)
  result = actor.run_episodes(None, episodes, seed=0)
  expected = np.where(ball_columns(seed, episodes) == COLUMNS // 2, 1.0, -1.0)
  assert len(set(expected)) == 2  # both outcomes occur at this seed
  np.testing.assert_array_equal(result.episode_returns, expected)
  np.testing.assert_array_equal(result.episode_lengths, [ROWS - 1] * episodes)
  # The only reward comes on the last of the 9 steps: G_t = gamma^(8 - t) * r_final.
  powers = GAMMA ** np.arange(ROWS - 2, -1, -1)
  g = np.concatenate([r * powers for r in expected])
  np.testing.assert_allclose(result.realised_returns, g, rtol=1e-12)
  missed = np.concatenate([(q + powers) ** 2 if r < 0 else np.zeros(ROWS - 1) for r in expected])
  assert result.overestimation_error == pytest.approx(np.mean(missed), rel=1e-9)
  assert result.mean_return == pytest.approx(np.mean(expected))


def tracking_policy(params, key, observation):
  """Moves the paddle under the ball (the catch board flattened row-major)."""
  del params, key
  board = observation.reshape(ROWS, COLUMNS)
  ball = jnp.argmax(jnp.max(board[:-1], axis=0))
  paddle = jnp.argmax(board[-1])
  action = jnp.sign(ball - paddle) + 1  # 0 left, 1 stay, 2 right
  return action.astype(jnp.int32), jnp.float32(0.9)


def test_tracking_policy_always_catches_and_never_overestimates():
  actor = actors.EvaluatorActor(tracking_policy, catch_factory)
  result = actor.run_episodes(None, 10, seed=5)
  np.testing.assert_array_equal(result.episode_returns, np.ones(10))
  assert result.overestimation_error == 0.0  # Q = 0.9 < gamma^8 <= G_t at every step
  powers = GAMMA ** np.arange(ROWS - 2, -1, -1)
  assert result.value_error == pytest.approx(0.9 - np.mean(powers))


def test_factory_evaluations_depend_only_on_the_seed():
  factory = catch_factory
  policy = actors.random_policy(3)
  a = actors.EvaluatorActor(policy, factory).run_episodes(None, 12, seed=7)
  b = actors.EvaluatorActor(policy, factory).run_episodes(None, 12, seed=7)
  c = actors.EvaluatorActor(policy, factory).run_episodes(None, 12, seed=8)
  np.testing.assert_array_equal(a.episode_returns, b.episode_returns)
  np.testing.assert_array_equal(a.realised_returns, b.realised_returns)
  assert not np.array_equal(a.realised_returns, c.realised_returns)
  assert np.isnan(a.overestimation_error)  # the random policy reports no Q


def test_policy_keys_differ_per_step_and_episode():

  def policy(params, key, observation):
    del params, observation
    bits = jax.random.randint(key, (), 0, 2**30)
    return jnp.int32(1), bits.astype(jnp.float32)

  actor = actors.EvaluatorActor(policy, ScriptedEnvironment([0.0, 0.0, 0.0]))
  result = actor.run_episodes(None, 3, key=jax.random.PRNGKey(0))
  seen = result.predicted_q
  assert len(np.unique(seen)) == seen.size == 9
  again = actor.run_episodes(None, 3, key=jax.random.PRNGKey(0))
  np.testing.assert_array_equal(again.predicted_q, seen)


def test_random_policy_on_catch_is_around_minus_0_6():
  # A uniformly random paddle catches about one ball in five: mean return about -0.6.
  actor = actors.EvaluatorActor(actors.random_policy(3), catch_factory)
  result = actor.run_episodes(None, 200, seed=0)
  assert -0.9 < result.mean_return < -0.3


class CountingEnvironment(dm_env.Environment):
  """Episodes of varying length seeded by `seed`: episode k of this environment lasts
  1 + (7 k + seed) % 5 steps, the reward is the action taken, observation = 1000 seed + 100 k + t."""

  def __init__(self, seed: int):
    self.seed, self._k, self._t = int(seed) % 97, -1, 0

  def _obs(self):
    return np.float32(1000 * self.seed + 100 * self._k + self._t)

  def length(self, k: int) -> int:
    return 1 + (7 * k + self.seed) % 5

  def reset(self):
    self._k, self._t = self._k + 1, 0
    return dm_env.restart(self._obs())

  def step(self, action):
    self._t += 1
    if self._t == self.length(self._k):
      return dm_env.termination(float(action), self._obs())
    return dm_env.transition(float(action), self._obs())

  def observation_spec(self):
    return specs.Array((), np.float32)

  def action_spec(self):
    return specs.DiscreteArray(3)


def test_lockstep_environments_play_every_episode_in_its_slot():
  """num_envs = 3 over 8 episodes: environment i (seeded episode_seed(seed, 1 + i)) plays episodes
  i, i + 3, ...; each episode's steps and Q (here the observation) are where they belong; episode 0
  is the sequential evaluation's episode 0 (same environment seed, same keys: same actions, and the
  reward is the action)."""

  def echo_policy(params, key, observation):
    del params
    noise = jax.random.uniform(key)  # key-dependent action, to compare keys with the sequential path
    return (noise * 3).astype(jnp.int32), jnp.asarray(observation, jnp.float32)

  actor = actors.EvaluatorActor(echo_policy, CountingEnvironment)
  result = actor.run_episodes(None, 8, seed=11, num_envs=3)
  assert result.num_episodes == 8
  np.testing.assert_array_equal(result.step_episode, np.repeat(np.arange(8), result.episode_lengths))
  for e in range(8):
    env = CountingEnvironment(actors.episode_seed(11, 1 + e % 3))
    k = e // 3
    assert result.episode_lengths[e] == env.length(k)
    q = result.predicted_q[result.step_episode == e]
    np.testing.assert_array_equal(q, 1000 * env.seed + 100 * k + np.arange(env.length(k)))
  sequential = actor.run_episodes(None, 1, seed=11)
  assert sequential.episode_lengths[0] == result.episode_lengths[0]
  assert sequential.episode_returns[0] == result.episode_returns[0]
  assert len(set(result.episode_returns.tolist())) > 2  # actions vary with the keys
  again = actor.run_episodes(None, 8, seed=11, num_envs=3)
  np.testing.assert_array_equal(again.predicted_q, result.predicted_q)
  with pytest.raises(ValueError, match="needs an environment factory"):
    actors.EvaluatorActor(echo_policy, CountingEnvironment(0)).run_episodes(None, 2, num_envs=2)


def test_lockstep_catch_scores_like_the_sequential_evaluation():
  """On catch with the tracking policy both paths catch every ball; with the random policy the
  lockstep mean return is the sequential one's to within noise."""
  assert (
    actors.EvaluatorActor(tracking_policy, catch_factory)
    .run_episodes(None, 10, seed=5, num_envs=4)
    .episode_returns.tolist()
    == [1.0] * 10
  )
  random = actors.EvaluatorActor(actors.random_policy(3), catch_factory)
  lockstep = random.run_episodes(None, 300, seed=0, num_envs=16).mean_return
  assert -0.9 < lockstep < -0.3
