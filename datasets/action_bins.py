"""Float actions binned per dimension: the grid, the nearest bin, the binning error (pure functions).

For a decoupled discretised Q head (Seyde et al., 2023) each of the A action dimensions d takes one of K
values, evenly spaced over the action spec's bounds:
    v[d, j] = min_d + j * (max_d - min_d) / (K - 1),   j = 0..K-1        (`bin_values`, [A, K])
A float action a maps to its nearest bin per dimension (ties to the lower index):
    i_d(a) = argmin_j |a_d - v[d, j]|                                      (`nearest_bins`, int32 [..., A])
and back to floats by v[d, i_d]                                          (`bin_actions`).
The binning error of a dataset is e = a - v[., i(a)] per dimension; |e_d| <= (max_d - min_d) / (2 (K - 1))
for actions inside the bounds (`binning_error`). Every function takes `xp` (numpy or jax.numpy) and works
on any leading batch shape.
"""

from __future__ import annotations

import os
from typing import Any, Sequence

import numpy as np

from rbve.datasets.rlds_reader import open_source, read_episodes
from rbve.environments import control_envs
from rbve.errors import ConfigError, RbveError

REPORTED_BINS: tuple[int, ...] = (3, 5)  # the K that `rbve dataset stats` reports for float actions


def bin_values(minimum: Any, maximum: Any, k: int, xp: Any = np) -> Any:
  """[A, K] evenly spaced values per dimension from `minimum` to `maximum` (both included), float32."""
  if int(k) != k or k < 2:
    raise ConfigError(f"bins per dimension: expected an integer >= 2, found {k!r}")
  lo = xp.asarray(minimum, xp.float32).reshape(-1)
  hi = xp.asarray(maximum, xp.float32).reshape(-1)
  if lo.shape != hi.shape:
    raise ConfigError(f"action bounds: minimum {lo.shape} and maximum {hi.shape} differ in shape")
  fractions = xp.arange(int(k), dtype=xp.float32) / xp.float32(int(k) - 1)
  return lo[:, None] + fractions[None, :] * (hi - lo)[:, None]


def nearest_bins(actions: Any, values: Any, xp: Any = np) -> Any:
  """int32 [..., A]: per dimension the index of the nearest of `values` [A, K] (the lower on ties)."""
  actions = xp.asarray(actions, xp.float32)
  distance = xp.abs(actions[..., None] - values)  # [..., A, K]
  return xp.argmin(distance, axis=-1).astype(xp.int32)


def bin_actions(indices: Any, values: Any, xp: Any = np) -> Any:
  """float32 [..., A]: v[d, indices[..., d]]."""
  indices = xp.asarray(indices)
  a, k = values.shape
  flat = indices.reshape(-1, a)
  out = xp.take_along_axis(values[None, :, :], flat[:, :, None], axis=-1)[..., 0]
  return out.reshape(indices.shape)


def binning_error(actions: Any, values: Any, xp: Any = np) -> dict[str, Any]:
  """The error e = a - bin_actions(nearest_bins(a)) of actions [N, A]: per-dimension mean |e| and
  max |e|, and over all entries the mean |e|, the RMS error and the max |e|."""
  actions = xp.asarray(actions, xp.float32).reshape(-1, values.shape[0])
  e = actions - bin_actions(nearest_bins(actions, values, xp), values, xp)
  absolute = xp.abs(e)
  return {
    "mean_abs_per_dim": absolute.mean(axis=0),
    "max_abs_per_dim": absolute.max(axis=0),
    "mean_abs": absolute.mean(),
    "rms": xp.sqrt(xp.mean(e * e)),
    "max_abs": absolute.max(),
  }


def action_bounds(
  source: str | os.PathLike, metadata: dict, actions: np.ndarray, config: str | None = None
) -> tuple[np.ndarray, np.ndarray, str]:
  """(minimum, maximum, where they came from): the dataset's metadata (rbve's own data), else the
  control-suite task of the TFDS config (when dm_control is installed), else the actions' own range."""
  if metadata.get("action_minimum") is not None and metadata.get("action_maximum") is not None:
    return (
      np.asarray(metadata["action_minimum"], np.float32),
      np.asarray(metadata["action_maximum"], np.float32),
      "metadata",
    )
  if config:
    try:
      spec = control_envs.make_environment(config).action_spec()
      return spec.minimum, spec.maximum, f"the action spec of control task {config}"
    except RbveError:  # not a suite task, or dm_control missing
      pass
  return actions.min(axis=0), actions.max(axis=0), "the actions' own range"


def dataset_binning(
  source: str | os.PathLike,
  *,
  data_dir: str | os.PathLike | None = None,
  split: str = "train",
  bins: Sequence[int] = REPORTED_BINS,
) -> dict[str, Any] | None:
  """The binning error of a dataset's float actions for each K in `bins` (None for discrete actions).

  Reads only the action and is_last fields; the final step of each episode (padding) is left out.
  """
  opened = open_source(source, data_dir=data_dir, split=split)
  feature = opened.step_features["action"] if "action" in opened.step_features.keys() else None
  dtype = getattr(feature, "np_dtype", None)
  if feature is None or hasattr(feature, "keys") or dtype is None or np.dtype(dtype).kind != "f":
    return None
  episodes = read_episodes(
    source,
    data_dir=data_dir,
    split=split,
    step_fields=("action", "is_last"),
    episode_fields=(),
    required=("is_last",),
    validate=False,
  )
  actions = np.asarray(episodes.steps["action"], np.float32)
  actions = actions.reshape(len(actions), -1)[~episodes.steps["is_last"].astype(bool)]
  if not len(actions):
    return None
  minimum, maximum, where = action_bounds(
    source,
    episodes.metadata,
    actions,
    getattr(opened.builder.info, "config_name", None) or episodes.metadata.get("config"),
  )
  out: dict[str, Any] = {
    "action_size": int(actions.shape[1]),
    "minimum": np.asarray(minimum).tolist(),
    "maximum": np.asarray(maximum).tolist(),
    "bounds_from": where,
    "bins": {},
  }
  for k in bins:
    err = binning_error(actions, bin_values(minimum, maximum, k))
    out["bins"][str(int(k))] = {
      "mean_abs": float(err["mean_abs"]),
      "rms": float(err["rms"]),
      "max_abs": float(err["max_abs"]),
      "mean_abs_per_dim": [float(x) for x in err["mean_abs_per_dim"]],
    }
  return out
