"""A partially observable testbed that runs here (its datasets: rbve.datasets.memory_generation).

Environment: bsuite's memory chain (`bsuite.environments.memory_chain.MemoryChain`, the environment of
the `memory_len` experiment) with memory length L and `num_bits` context bits. An observation is the
vector [time left, query, context bits] (float32): the context (+-1 per bit) is visible only on the
first two observations, the query (which bit to recall) only on the observation before the decision,
and only the decision's action is rewarded: +1 if it equals the queried context bit, -1 otherwise
(every other reward is 0). An episode has L + 1 actions; the decision is action L (0-indexed). A policy
without memory scores 0 in expectation at the decision; one that remembers the context scores +1, so
the task separates recurrent from feed-forward agents as DeepMind Lab's memory levels do.

Datasets (the paper's appendix C.2 snapshot data: a fully trained agent run with epsilon-greedy noise
epsilon in {0, 0.01, 0.1, 0.25}, every interaction recorded): here the agent is a scripted optimal
policy with memory, which plays action 0 until the decision and then the remembered, queried bit.
With probability epsilon each action is replaced by a uniformly random one (which may coincide with the
policy's). epsilon = 0 gives one episode per context, as the paper notes of its deterministic
snapshot; larger epsilon widens the coverage of actions and histories. Episodes are RLDS (TFDS format):
  steps:    observation [num_bits + 2] float32, action (executed) int64, reward, discount float32,
            is_first / is_last / is_terminal, policy_action (the policy's choice) int64
  episode:  episode_id int64, episode_return float32
  metadata: task 'memory_chain', memory_length, num_bits, epsilon, seed, episodes, policy, num_actions...
The noise-free environment (no epsilon: the policy acts alone) is the evaluation environment.
"""

from __future__ import annotations

from typing import Any

import dm_env
import numpy as np
from dm_env import specs

from rbve.errors import ConfigError

TASK = "memory_chain"
EPSILONS: tuple[float, ...] = (0.0, 0.01, 0.1, 0.25)  # the seekavoid snapshot noise levels
DEFAULT_MEMORY_LENGTH = 10
DEFAULT_NUM_BITS = 1
DEFAULT_EPISODES = 1000
NUM_ACTIONS = 2

ENV_STREAM = 0
POLICY_STREAM = 1


def _seed(seed: int, stream: int) -> int:
  return int(np.random.SeedSequence([int(seed), int(stream)]).generate_state(1)[0])


def check_settings(memory_length: int, num_bits: int) -> tuple[int, int]:
  if int(memory_length) != memory_length or memory_length < 2:
    raise ConfigError(
      f"memory_length={memory_length}: expected an integer >= 2 (at 1 the context is "
      "still visible at the decision, so no memory is needed)"
    )
  if int(num_bits) != num_bits or num_bits < 1:
    raise ConfigError(f"num_bits={num_bits}: expected an integer >= 1")
  return int(memory_length), int(num_bits)


class MemoryEnvironment(dm_env.Environment):
  """bsuite's MemoryChain with flat float32 observations [num_bits + 2]."""

  def __init__(self, memory_length: int = DEFAULT_MEMORY_LENGTH, num_bits: int = DEFAULT_NUM_BITS, seed: int = 0):
    from bsuite.environments import memory_chain

    self.memory_length, self.num_bits = check_settings(memory_length, num_bits)
    self._env = memory_chain.MemoryChain(self.memory_length, self.num_bits, seed=_seed(seed, ENV_STREAM))

  def _flat(self, ts: dm_env.TimeStep) -> dm_env.TimeStep:
    return ts._replace(observation=np.asarray(ts.observation, np.float32).reshape(-1))

  def reset(self) -> dm_env.TimeStep:
    return self._flat(self._env.reset())

  def step(self, action: Any) -> dm_env.TimeStep:
    return self._flat(self._env.step(int(action)))

  def observation_spec(self) -> specs.Array:
    return specs.Array((self.num_bits + 2,), np.float32, "observation")

  def action_spec(self) -> specs.DiscreteArray:
    return specs.DiscreteArray(NUM_ACTIONS, name="action")

  @property
  def episode_length(self) -> int:
    """Actions per episode (L + 1); steps in an RLDS episode are one more."""
    return self.memory_length + 1


def make_environment(
  memory_length: int = DEFAULT_MEMORY_LENGTH, num_bits: int = DEFAULT_NUM_BITS, seed: int = 0
) -> MemoryEnvironment:
  """The noise-free memory chain (the evaluation environment)."""
  return MemoryEnvironment(memory_length, num_bits, seed)


class ScriptedMemoryPolicy:
  """The optimal policy with memory: remembers the context, plays 0, then the queried bit at step L.

  `reset()` at each episode start, then `step(observation) -> action` once per action.
  """

  def __init__(self, memory_length: int, num_bits: int = DEFAULT_NUM_BITS):
    self.memory_length, self.num_bits = check_settings(memory_length, num_bits)
    self._t = 0
    self._context = np.zeros(self.num_bits, np.int64)

  def reset(self) -> None:
    self._t = 0

  def step(self, observation: np.ndarray) -> int:
    observation = np.asarray(observation).reshape(-1)
    if self._t == 0:
      self._context = (observation[2:] > 0).astype(np.int64)
    t, self._t = self._t, self._t + 1
    if t == self.memory_length:
      return int(self._context[int(round(float(observation[1])))])
    return 0
