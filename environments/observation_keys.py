"""Dict observations as one flat vector, in one fixed key order (the environments and the datasets').

RL Unplugged's control-suite data (and dm-control's own observations) hold an observation dict of float
vectors per step, e.g. cartpole {'position': [3], 'velocity': [2]}. rbve's networks take one vector, so
the dict is flattened by concatenating its entries, each reshaped to [L, -1], in sorted key order
(Python's `sorted` on the key strings; nested dicts flattened the same way, depth first). That is the
order of dm-tree's and tf.nest's flattening and of TFDS' FeaturesDict, so a model trained on the data
sees the entries where the RL Unplugged baselines put them (docs/control.md,
docs/decisions/0095-observation-key-order.md):

  flat[t] = concat_{k in sorted(obs)} reshape(obs[k][t], [-1])
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from rbve.errors import DatasetError


def observation_keys(observation: Mapping[str, Any], prefix: str = "") -> list[str]:
  """The leaf keys of an observation dict in flattening order ('a/b' for nested dicts)."""
  keys = []
  for key in sorted(observation):
    value = observation[key]
    if isinstance(value, Mapping):
      keys.extend(observation_keys(value, f"{prefix}{key}/"))
    else:
      keys.append(f"{prefix}{key}")
  return keys


def _leaf(observation: Mapping[str, Any], key: str) -> Any:
  for part in key.split("/"):
    observation = observation[part]
  return observation


def flat_sizes(observation: Mapping[str, Any], *, batched: bool = True) -> dict[str, int]:
  """Entries per step of each leaf, in flattening order (`batched`: leaves have a leading step axis)."""
  out = {}
  for key in observation_keys(observation):
    shape = np.shape(_leaf(observation, key))
    out[key] = int(np.prod(shape[1:] if batched else shape))
  return out


def flatten_observation(
  observation: Mapping[str, Any], source: str = "observation", *, batched: bool = True
) -> np.ndarray:
  """[L, D] (or [D] unbatched) concatenation of the leaves in `observation_keys` order.

  Leaves of rank > 1 per step (images) are refused: a flat vector of pixels beside a few scalars is not
  what a model of such data wants (rbve.datasets.rlu_dmlab reads the rlu_dmlab pixel dicts).
  """
  keys = observation_keys(observation)
  if not keys:
    raise DatasetError(f"{source}: the observation dict is empty; expected at least one entry")
  parts = []
  for key in keys:
    value = np.asarray(_leaf(observation, key))
    per_step = value.shape[1:] if batched else value.shape
    if len(per_step) > 1:
      raise DatasetError(
        f"{source}: observation entry {key!r} has per-step shape {per_step}; a dict "
        f"observation is flattened into one vector only when each entry is a scalar or a "
        f"vector. Fix: read image dicts with the rlu_dmlab or sequences loader"
      )
    if value.dtype.kind not in "biuf":
      raise DatasetError(f"{source}: observation entry {key!r} has dtype {value.dtype}; expected numbers")
    parts.append(value.reshape((value.shape[0], -1) if batched else (-1,)))
  return np.concatenate(parts, axis=-1)
