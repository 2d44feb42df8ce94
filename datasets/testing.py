"""Small hand-made RLDS datasets on disk, for tests of rbve and of code built on it (written with
rbve.datasets.write_rlds): `from rbve.datasets import testing`.

Episodes follow the RLDS alignment: `make_episode(rewards=[r0, r1, r2])` has 3 transitions and 4 steps;
step t holds s_t, a_t, r_t, d_t; the final step holds s_3 with is_last=True and zero padding in its
action/reward/discount. Default observations encode (episode, step): obs[t] = base + t in every entry,
so a test can tell exactly which frame it got.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from rbve.datasets.rlds_writer import write_rlds


def make_episode(
  rewards: Sequence[float],
  *,
  terminal: bool,
  actions: Sequence[int] | None = None,
  discounts: Sequence[float] | None = None,
  base: float = 0.0,
  obs_shape: tuple = (2,),
  obs_dtype: Any = np.float32,
  final_action: int = 0,
  observations: np.ndarray | None = None,
  step_extras: Mapping[str, Sequence] | None = None,
  **episode_fields: Any,
) -> dict[str, Any]:
  """One episode dict for write_rlds with len(rewards) transitions.

  Args:
    rewards: r_0..r_{T-1} (the final step's reward is padded with 0).
    terminal: is_terminal on the final step (False: truncated, e.g. a time limit).
    actions: a_0..a_{T-1} (default t % 3); the final step stores `final_action` (RLDS padding).
    discounts: d_0..d_{T-1} (default 1, and 0 for the last transition of a terminal episode).
    base, obs_shape, obs_dtype: default observation s_t = full(obs_shape, base + t).
    observations: [T+1, ...] explicit observations instead.
    step_extras: extra per-step fields of length T+1.
    episode_fields: scalar episode fields (e.g. episode_id=3).
  """
  t_count = len(rewards)
  n = t_count + 1
  if observations is None:
    values = base + np.arange(n, dtype=np.float64)
    observations = np.broadcast_to(values.reshape((n,) + (1,) * len(obs_shape)), (n,) + tuple(obs_shape))
  acts = [t % 3 for t in range(t_count)] if actions is None else list(actions)
  if discounts is None:
    discounts = [1.0] * t_count
    if terminal and t_count:
      discounts[-1] = 0.0
  steps = {
    "observation": np.asarray(observations, obs_dtype),
    "action": np.asarray(acts + [final_action], np.int64),
    "reward": np.asarray(list(rewards) + [0.0], np.float32),
    "discount": np.asarray(list(discounts) + [0.0], np.float32),
    "is_first": np.arange(n) == 0,
    "is_last": np.arange(n) == n - 1,
    "is_terminal": (np.arange(n) == n - 1) & terminal,
  }
  for k, v in (step_extras or {}).items():
    steps[k] = np.asarray(v)
  return {"steps": steps, **episode_fields}


def write_episodes(
  path: str | Path,
  episodes: Sequence[Mapping[str, Any]],
  *,
  observation: Any = None,
  action: Any = np.int64,
  reward: Any = np.float32,
  discount: Any = np.float32,
  drop: Sequence[str] = (),
  metadata: Mapping[str, Any] | None = None,
  **kwargs: Any,
) -> Path:
  """write_rlds with specs inferred from the first episode; `drop` removes step fields (bad-input tests).

  The observation spec defaults to (shape, dtype) of the first episode's observations; step and episode
  metadata specs are inferred from the extra fields' dtypes (and shapes).
  """
  first = episodes[0]["steps"]
  if observation is None and "observation" in first:
    obs = np.asarray(first["observation"])
    observation = (obs.shape[1:], obs.dtype) if obs.ndim > 1 else obs.dtype
  standard = ("observation", "action", "reward", "discount", "is_first", "is_last", "is_terminal")
  step_metadata = {k: _spec(v) for k, v in first.items() if k not in standard and k not in drop}
  episode_metadata = {k: _spec(v) for k, v in episodes[0].items() if k != "steps"}
  specs = {"observation": observation, "action": action, "reward": reward, "discount": discount}
  for k in drop:
    if k in specs:
      specs[k] = None
  cleaned = [{**ep, "steps": {k: v for k, v in ep["steps"].items() if k not in drop}} for ep in episodes]
  kwargs.setdefault("overwrite", True)
  return write_rlds(
    path, cleaned, step_metadata=step_metadata, episode_metadata=episode_metadata, metadata=metadata, **specs, **kwargs
  )


def _spec(value: Any):
  arr = np.asarray(value)
  return (arr.shape[1:], arr.dtype) if arr.ndim > 1 else arr.dtype


def standard_episodes() -> list[dict[str, Any]]:
  """Three hand-made episodes: terminal (4 transitions), truncated (3), terminal with one transition.

  episode 0: rewards 1, 2, 3, 4, actions 0, 1, 2, 0, terminal, observations 0..4
  episode 1: rewards 10, 20, 30, actions 1, 1, 2, truncated, final stored action 2, observations 100..103
  episode 2: reward 5, action 2, terminal, observations 200..201
  """
  return [
    make_episode([1, 2, 3, 4], actions=[0, 1, 2, 0], terminal=True, base=0.0, episode_id=0),
    make_episode([10, 20, 30], actions=[1, 1, 2], terminal=False, base=100.0, final_action=2, episode_id=1),
    make_episode([5], actions=[2], terminal=True, base=200.0, episode_id=2),
  ]


def write_standard(path: str | Path, **kwargs: Any) -> Path:
  """The `standard_episodes` dataset at `path`, with metadata {'task': 'hand', 'num_actions': 3}."""
  kwargs.setdefault("metadata", {"task": "hand", "num_actions": 3})
  return write_episodes(path, standard_episodes(), **kwargs)


def random_episodes(
  num_episodes: int,
  *,
  seed: int = 0,
  min_len: int = 1,
  max_len: int = 30,
  obs_shape: tuple = (3,),
  obs_dtype: Any = np.float32,
  num_actions: int = 3,
  truncated_fraction: float = 0.3,
) -> list[dict[str, Any]]:
  """Episodes of random lengths, rewards and actions; observation values encode (episode, step)."""
  rng = np.random.default_rng(seed)
  out = []
  for e in range(num_episodes):
    t = int(rng.integers(min_len, max_len + 1))
    out.append(
      make_episode(
        rng.normal(size=t).round(2).tolist(),
        actions=rng.integers(0, num_actions, size=t).tolist(),
        terminal=bool(rng.random() >= truncated_fraction),
        base=1000.0 * e,
        obs_shape=obs_shape,
        obs_dtype=obs_dtype,
        final_action=int(rng.integers(0, num_actions)),
        episode_id=e,
      )
    )
  return out
