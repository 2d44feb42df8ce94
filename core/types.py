"""The transition batch every loss and learner consumes."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Transitions(NamedTuple):
  """Transitions with a leading batch (or transition) axis; numpy or jax arrays.

  For a transition from s_t with n-step backups:
    observation      s_t (frame-stacked when frame_stack > 1), stored dtype (uint8 frames stay uint8)
    action           a_t, the dataset (executed) action
    reward           sum_{k<n} gamma^k r_{t+k}, stopping at the episode end
    discount         bootstrap factor gamma^n * prod of dataset discounts; 0 after a terminal step
    next_observation s_{t+n} (the last observation of the episode if it ends first)
    next_action      a_{t+n}, the dataset action taken in s_{t+n} (SARSA / behaviour value backups)
    return_to_go     G^B(s_t) = sum_{k>=0} gamma^k r_{t+k} to the end of the episode
    episode_return   undiscounted return of the episode s_t belongs to
    next_action_valid  bool: a SARSA backup has a target here. False only where the transition
                     bootstraps (discount > 0) from the final observation of a truncated episode, whose
                     stored action is RLDS padding, not a dataset action. None: valid everywhere (for
                     hand-built batches).
  """

  observation: np.ndarray
  action: np.ndarray
  reward: np.ndarray
  discount: np.ndarray
  next_observation: np.ndarray
  next_action: np.ndarray
  return_to_go: np.ndarray
  episode_return: np.ndarray
  next_action_valid: np.ndarray | None = None

  def __len__(self) -> int:  # number of transitions (leading axis)
    return int(np.shape(self.action)[0])


def transition_dtypes(observation_dtype) -> list:
  """The dtype of each `Transitions` field, in field order, for observations of `observation_dtype`
  (what a streaming pipeline declares for its tf.numpy_function outputs)."""
  obs = np.dtype(observation_dtype)
  return [
    obs,
    np.dtype(np.int32),
    np.dtype(np.float32),
    np.dtype(np.float32),
    obs,
    np.dtype(np.int32),
    np.dtype(np.float32),
    np.dtype(np.float32),
    np.dtype(bool),
  ]


# `__len__` counts transitions, not fields, so NamedTuple's `_make` (used by `_replace`) length check
# would fail: build from the iterable directly.
Transitions._make = classmethod(lambda cls, iterable: tuple.__new__(cls, tuple(iterable)))
