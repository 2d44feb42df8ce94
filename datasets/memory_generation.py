"""Datasets of the memory testbed (rbve.environments.memory_envs), made the way of the seekavoid snapshots.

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
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterator

import numpy as np

import rbve
from rbve.datasets import rlds_writer
from rbve.datasets.bsuite_generation import cache_root, is_complete, remove_stale_temporaries
from rbve.environments.bsuite_envs import check_epsilon
from rbve.environments.memory_envs import (
  DEFAULT_EPISODES,
  DEFAULT_MEMORY_LENGTH,
  DEFAULT_NUM_BITS,
  NUM_ACTIONS,
  POLICY_STREAM,
  TASK,
  MemoryEnvironment,
  ScriptedMemoryPolicy,
  _seed,
  check_settings,
)
from rbve.errors import ConfigError, DatasetError


def run_episodes(
  num_episodes: int,
  *,
  epsilon: float,
  seed: int,
  memory_length: int = DEFAULT_MEMORY_LENGTH,
  num_bits: int = DEFAULT_NUM_BITS,
) -> Iterator[dict[str, Any]]:
  """Episodes of the scripted policy with epsilon-greedy noise, in the layout write_rlds takes."""
  epsilon = check_epsilon(epsilon)
  env = MemoryEnvironment(memory_length, num_bits, seed)
  policy = ScriptedMemoryPolicy(memory_length, num_bits)
  rng = np.random.default_rng(_seed(seed, POLICY_STREAM))
  for episode_id in range(int(num_episodes)):
    ts = env.reset()
    policy.reset()
    obs, actions, chosen, rewards, discounts = [ts.observation], [], [], [], []
    while not ts.last():
      a = policy.step(ts.observation)
      u, b = rng.random(), int(rng.integers(NUM_ACTIONS))  # drawn every step: streams stay aligned
      executed = b if u < epsilon else a
      ts = env.step(executed)
      obs.append(ts.observation)
      actions.append(executed)
      chosen.append(a)
      rewards.append(float(ts.reward))
      discounts.append(float(ts.discount))
    yield rlds_writer.episode_from_steps(
      obs, actions, rewards, discounts, step_extras={"policy_action": chosen}, episode_id=np.int64(episode_id)
    )


def generate_dataset(
  out: str | os.PathLike,
  *,
  epsilon: float,
  seed: int = 0,
  episodes: int = DEFAULT_EPISODES,
  memory_length: int = DEFAULT_MEMORY_LENGTH,
  num_bits: int = DEFAULT_NUM_BITS,
  overwrite: bool = False,
) -> Path:
  """Writes `episodes` episodes of the scripted policy with noise `epsilon` as RLDS at `out` (atomic)."""
  memory_length, num_bits = check_settings(memory_length, num_bits)
  if int(episodes) != episodes or episodes < 1:
    raise ConfigError(f"episodes={episodes}: expected an integer >= 1")
  out = Path(out)
  if out.exists() and not overwrite:
    raise DatasetError(f"{out}: already exists; pass overwrite=True or choose another path")
  eps = list(
    run_episodes(episodes, epsilon=epsilon, seed=seed, memory_length=memory_length, num_bits=num_bits)
  )  # small: (L + 2) x (num_bits + 2) floats per episode
  metadata = {
    "generator": "rbve.datasets.memory_generation",
    "rbve_version": rbve.__version__,
    "task": TASK,
    "environment": f"bsuite memory_chain, memory_length={memory_length}, num_bits={num_bits}",
    "memory_length": memory_length,
    "num_bits": num_bits,
    "epsilon": float(epsilon),
    "seed": int(seed),
    "policy": "scripted optimal policy with memory, epsilon-greedy",
    "episodes": int(episodes),
    "episode_steps": memory_length + 1,
    "observation_shape": [num_bits + 2],
    "num_actions": NUM_ACTIONS,
    "action_field": "executed action (policy_action holds the policy's choice)",
    "mean_return": float(np.mean([float(e["episode_return"]) for e in eps])),
    "transitions": int(episodes) * (memory_length + 1),
  }
  return rlds_writer.write_rlds(
    out,
    eps,
    observation=((num_bits + 2,), np.float32),
    action=np.int64,
    reward=np.float32,
    discount=np.float32,
    step_metadata={"policy_action": np.int64},
    episode_metadata={"episode_id": np.int64, "episode_return": np.float32},
    metadata=metadata,
    name=TASK,
    overwrite=overwrite,
  )


def dataset_relpath(epsilon: float, seed: int, memory_length: int, num_bits: int, episodes: int) -> Path:
  return (
    Path(TASK)
    / f"len{int(memory_length)}_bits{int(num_bits)}_ep{int(episodes)}"
    / f"eps{float(epsilon):g}"
    / f"seed{int(seed)}"
  )


def ensure_dataset(
  epsilon: float = 0.0,
  seed: int = 0,
  *,
  episodes: int = DEFAULT_EPISODES,
  memory_length: int = DEFAULT_MEMORY_LENGTH,
  num_bits: int = DEFAULT_NUM_BITS,
  root: str | os.PathLike | None = None,
) -> Path:
  """The dataset for these settings, generated on first use and cached below `root`
  (default: rbve.datasets.bsuite_generation.cache_root())."""
  root = Path(root) if root is not None else cache_root()
  path = root / dataset_relpath(epsilon, seed, memory_length, num_bits, episodes)
  if not is_complete(path):
    remove_stale_temporaries(path)
    try:
      generate_dataset(
        path,
        epsilon=epsilon,
        seed=seed,
        episodes=episodes,
        memory_length=memory_length,
        num_bits=num_bits,
        overwrite=path.exists(),
      )
    except (DatasetError, OSError):
      if not is_complete(path):  # another process finishing first is fine
        raise
  return path
