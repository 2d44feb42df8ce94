"""Minari datasets (Farama's successor of D4RL) as TransitionStores, for the 'minari' loader.

A source is a dataset id in the local Minari store ('cartpole/random-v0', found under
$MINARI_DATASETS_PATH or ~/.minari/datasets) or a path: the dataset's directory (holding data/) or its
data/ directory itself. Both storage backends (HDF5, Arrow) are read through minari's own reader.

Minari episode e holds T+1 observations and T actions, rewards, terminations and truncations. It
becomes the RLDS layout the transforms read (rbve.datasets.rlds_reader.Episodes):

  observation_t = observations[t] (t = 0..T), action_t = actions[t], reward_t = rewards[t] (float32),
  discount_t = 0 if terminations[t] else 1 (t < T); the final step T holds observations[T] with
  action 0, reward 0, the last discount repeated, is_last, and is_terminal = terminations[T-1].

An episode that ends by truncation (or neither flag, when collection stopped) is a time-limit end:
discount 1, not terminal. Discrete actions (gymnasium Discrete(n), start 0) give num_actions = n;
continuous ones (a 1-D Box) are kept bit for bit as float32 [T, A] (action, next_action) with
num_actions 0, as the 'rlu_control' loader keeps them (the transforms run on step positions, which
index the float actions afterwards); options hold action_size, action_minimum, action_maximum.
The store's metadata keeps Minari's dataset id, its env_spec and eval_env_spec (gymnasium JSON) for
the evaluation environment. Bad input raises DatasetError naming the dataset, episode and fix.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from rbve.datasets import transforms
from rbve.datasets.rlds_reader import Episodes, select_episodes, validate_episodes
from rbve.datasets.store import ObservationSpec, TransitionStore, canonical_dtype
from rbve.errors import ConfigError, DatasetError

_FIX_INSTALL = 'Fix: pip install "minari[hdf5]" (the `minari` extra of rbve)'


def _minari():
  try:
    import minari  # an optional dependency (the `minari` extra), only for this loader
  except ImportError as e:
    raise ConfigError(f"loader 'minari' needs the minari package ({e}). {_FIX_INSTALL}") from None
  return minari


def open_dataset(source: str | os.PathLike):
  """The MinariDataset of an id in the local store or of a path (dataset directory or its data/)."""
  minari = _minari()
  path = Path(os.path.expanduser(str(source)))
  if path.exists():
    data = path / "data" if (path / "data").is_dir() else path
    if not (data / "metadata.json").exists():
      raise DatasetError(
        f"{source}: not a Minari dataset; expected {data / 'metadata.json'} (a dataset "
        f"directory holding data/, or data/ itself). Fix: pass a path that "
        f"minari.DataCollector.create_dataset wrote, or a dataset id"
      )
    try:
      return minari.MinariDataset(str(data))
    except Exception as e:  # minari raises several types for unreadable files
      raise DatasetError(
        f"{source}: Minari cannot read this dataset ({type(e).__name__}: {e}). Fix: "
        f"recreate it or check the files under {data}"
      ) from None
  local = sorted(minari.list_local_datasets())
  if str(source) not in local:
    raise DatasetError(
      f"{source}: no such path and no dataset with this id in the local Minari store "
      f"({os.environ.get('MINARI_DATASETS_PATH', '~/.minari/datasets')}); local ids: "
      f"{local[:20] or 'none'}. Fix: pass a dataset path, set MINARI_DATASETS_PATH, or "
      f"`minari download {source}`"
    )
  return minari.load_dataset(str(source))


def action_space_of(dataset, name: str) -> tuple[int, int]:
  """(num_actions, 0) for Discrete(n), (0, action_size) for a 1-D float Box (DatasetError otherwise)."""
  return _action_space(dataset, name)


def episode_steps(name: str, ep, action_size: int = 0) -> dict[str, Any]:
  """One Minari episode in the RLDS layout the loaders read (float actions as vectors)."""
  return _episode(name, ep, action_size)


def _action_space(dataset, name: str) -> tuple[int, int]:
  """(num_actions, 0) for Discrete(n), (0, action_size) for a 1-D float Box."""
  space = dataset.action_space
  kind = type(space).__name__
  if kind == "Discrete":
    if int(getattr(space, "start", 0)) != 0:
      raise DatasetError(
        f"{name}: action space {space} starts at {space.start}; expected Discrete(n) "
        f"starting at 0. Fix: shift the actions when collecting"
      )
    return int(space.n), 0
  if kind == "Box" and len(space.shape) == 1 and np.dtype(space.dtype).kind == "f":
    return 0, int(space.shape[0])
  raise DatasetError(
    f"{name}: action space {space}; expected gymnasium Discrete(n) or a 1-D float Box. "
    f"Fix: use a dataset with such actions"
  )


def _episode(name: str, ep, action_size: int = 0) -> dict[str, Any]:
  """One Minari EpisodeData in the RLDS layout (see the module docstring); action_size > 0: float
  actions [T + 1, A] (the final step's padding a row of zeros)."""
  where = f"{name}: episode {int(ep.id)}"
  obs, actions = ep.observations, np.asarray(ep.actions)
  if isinstance(obs, dict):
    raise DatasetError(
      f"{where}: dict observations are not read by the 'minari' loader; expected an "
      f"array observation (gymnasium Box). Fix: flatten them when collecting"
    )
  obs = np.asarray(obs)
  t = len(actions)
  term = np.asarray(ep.terminations, bool).reshape(-1)
  trunc = np.asarray(ep.truncations, bool).reshape(-1)
  rewards = np.asarray(ep.rewards, np.float64).reshape(-1)
  if len(obs) != t + 1 or len(rewards) != t or len(term) != t or len(trunc) != t:
    raise DatasetError(
      f"{where}: {len(obs)} observations, {t} actions, {len(rewards)} rewards, "
      f"{len(term)} terminations, {len(trunc)} truncations; expected T+1 observations "
      f"and T of the others. Fix: recreate the dataset with minari.DataCollector"
    )
  early = np.flatnonzero((term | trunc)[:-1])
  if early.size:
    raise DatasetError(
      f"{where}: ends (terminated or truncated) at step {int(early[0])} of {t}; expected "
      f"an end on the last step only. Fix: split the episode there"
    )
  if action_size:
    if actions.shape[1:] != (action_size,):
      raise DatasetError(
        f"{where}: actions of shape {actions.shape}; expected ({t}, {action_size}). Fix: "
        f"recreate the dataset with minari.DataCollector"
      )
    padded = np.concatenate([actions.astype(np.float32), np.zeros((1, action_size), np.float32)])
  elif actions.ndim != 1 or actions.dtype.kind not in "iu":
    raise DatasetError(
      f"{where}: actions of shape {actions.shape}, dtype {actions.dtype}; expected one "
      f"integer action per step. Fix: use a dataset with discrete actions"
    )
  else:
    padded = np.concatenate([actions.astype(np.int64), [0]])
  terminal = bool(term[-1]) if t else False
  discount = np.where(term, 0.0, 1.0).astype(np.float32)
  last = np.arange(t + 1) == t
  return {
    "steps": {
      "observation": obs,
      "action": padded,
      "reward": np.concatenate([rewards.astype(np.float32), [0.0]]).astype(np.float32),
      "discount": np.concatenate([discount, [discount[-1] if t else 1.0]]).astype(np.float32),
      "is_first": np.arange(t + 1) == 0,
      "is_last": last,
      "is_terminal": last & terminal,
    },
    "episode_return": np.float32(rewards.sum()),
    "truncated": bool(trunc[-1]) if t else False,
  }


def read_minari_episodes(
  source: str | os.PathLike, *, fraction: float = 1.0, seed: int = 0
) -> tuple[Episodes, np.ndarray | None]:
  """(validated `Episodes` of the (seeded fraction of the) episodes, None) for discrete actions; for
  continuous ones (Episodes whose action is the step position, the float32 actions [N, A])."""
  dataset = open_dataset(source)
  name = str(getattr(dataset.spec, "dataset_id", None) or source)
  num_actions, action_size = _action_space(dataset, name)
  indices = np.asarray(dataset.episode_indices, np.int64)
  if indices.size == 0:
    raise DatasetError(f"{name}: has no episodes; expected at least one. Fix: collect some episodes")
  selection = select_episodes(len(indices), fraction, seed)
  chosen = indices if selection is None else indices[selection]
  episodes = [_episode(name, ep, action_size) for ep in dataset.iterate_episodes(episode_indices=chosen.tolist())]
  metadata: dict[str, Any] = {"minari_dataset_id": name, "format": "minari"}
  if action_size:
    space = dataset.action_space
    metadata.update(
      action_size=action_size,
      action_minimum=np.asarray(space.low, np.float64).tolist(),
      action_maximum=np.asarray(space.high, np.float64).tolist(),
    )
  else:
    metadata["num_actions"] = num_actions
  storage_meta = dict(dataset.storage.metadata)
  for key in ("env_spec", "eval_env_spec", "algorithm_name", "minari_version"):
    if storage_meta.get(key) is not None:
      metadata[key] = storage_meta[key]
  out = Episodes.concatenate(name, episodes, episode_ids=chosen.tolist(), metadata=metadata)
  float_actions = None
  if action_size:
    float_actions = out.steps["action"]
    steps = dict(out.steps, action=np.arange(len(float_actions), dtype=np.int64))
    out = Episodes(out.source, steps, out.offsets, out.episode_fields, out.episode_ids, out.metadata)
  validate_episodes(out)
  return out, float_actions


def load_minari(
  source: str | os.PathLike,
  *,
  discount: float = 0.99,
  n_step: int = 1,
  frame_stack: int = 1,
  fraction: float = 1.0,
  subsample: str = "episodes",
  seed: int = 0,
  data_dir: str | os.PathLike | None = None,
  split: str = "train",
) -> TransitionStore:
  """A Minari dataset (id or path) as a TransitionStore (n-step, frame stacking, subsampling as `load_store`).

  data_dir, when given, is the Minari store to look ids up in (MINARI_DATASETS_PATH); Minari datasets
  have one split, so `split` must be 'train'.
  """
  settings = transforms.TransitionSettings(discount, n_step, frame_stack, fraction, subsample, seed).checked()
  if split != "train":
    raise ConfigError(f"loader 'minari': split={split!r}; a Minari dataset has one split, 'train'")
  if data_dir is not None:
    os.environ["MINARI_DATASETS_PATH"] = str(data_dir)
  episodes, float_actions = read_minari_episodes(source, fraction=settings.episode_fraction, seed=seed)
  store = TransitionStore.from_episodes(episodes, settings, num_actions=0 if float_actions is not None else None)
  if len(store) == 0:
    raise DatasetError(
      f"{episodes.source}: has no transitions (episodes of one step, or fraction={fraction} "
      f"kept none); expected at least one. Fix: use a larger dataset or fraction"
    )
  if float_actions is not None:
    store = dataclasses.replace(store, action=float_actions[store.action], next_action=float_actions[store.next_action])
    store.options.update(
      action_size=episodes.metadata["action_size"],
      action_minimum=episodes.metadata["action_minimum"],
      action_maximum=episodes.metadata["action_maximum"],
    )
  return store


def stream_minari(source, batch_size: int, **unused: Any):
  raise ConfigError(f"loader 'minari' ({source}): reads the dataset into memory only; train without --streaming")


def observation_spec(
  source: str | os.PathLike, *, frame_stack: int = 1, data_dir=None, **unused: Any
) -> ObservationSpec:
  """The (stacked) observation's shape and dtype from the dataset's observation space."""
  if data_dir is not None:
    os.environ["MINARI_DATASETS_PATH"] = str(data_dir)
  space = open_dataset(source).observation_space
  shape = tuple(getattr(space, "shape", None) or ())
  if not shape:
    raise DatasetError(f"{source}: observation space {space} has no array shape; expected a Box")
  stacked = shape[:-1] + (frame_stack * shape[-1],)
  return ObservationSpec(stacked, canonical_dtype(np.dtype(space.dtype)))


def eval_env_spec(store: TransitionStore) -> dict[str, Any] | None:
  """The gymnasium EnvSpec (as a dict) Minari recorded for evaluation, else its env_spec, else None."""
  text = store.metadata.get("eval_env_spec") or store.metadata.get("env_spec")
  return json.loads(text) if isinstance(text, str) else None


def evaluation_task(source: str | os.PathLike, data_dir: str | os.PathLike | None = None) -> str:
  """'gym/<id>': the evaluation task of a Minari dataset, from the eval_env_spec (else env_spec) it
  records (rbve.environments.gymnasium_env plays it)."""
  if data_dir is not None:
    os.environ["MINARI_DATASETS_PATH"] = str(data_dir)
  meta = dict(open_dataset(source).storage.metadata)
  for key in ("eval_env_spec", "env_spec"):
    text = meta.get(key)
    if isinstance(text, str):
      env_id = json.loads(text).get("id")
      if env_id:
        return f"gym/{env_id}"
  raise DatasetError(
    f"{source}: the dataset records no environment (eval_env_spec / env_spec); expected "
    f"one to evaluate in. Fix: pass --task gym/<id> (or another task) explicitly"
  )


def dataset_path(source: str | os.PathLike, data_dir: str | os.PathLike | None = None) -> str:
  """The data/ directory of a Minari dataset given by id (looked up in the local store) or by path."""
  if data_dir is not None:
    os.environ["MINARI_DATASETS_PATH"] = str(data_dir)
  return str(open_dataset(source).spec.data_path)
