"""RL Unplugged control suite: the TFDS `rlu_control_suite` data (and datasets of its schema).

Schema (tensorflow_datasets.rl_unplugged.rlu_control_suite, v1.0.0), one RLDS episode per record:
  steps:    observation {key: float32 [size_k]} (ZLIB-encoded tensors), action float32 [action_size],
            reward float32, discount float32, is_first / is_last / is_terminal bool
  episode:  episode_id int64, timestamp int64
Configs: cartpole_swingup, cheetah_run, finger_turn_hard, fish_swim, humanoid_run, manipulator_insert_ball,
manipulator_insert_peg, walker_stand, walker_walk (`RLU_CONFIGS`). The files live in
gs://rl_unplugged/tensorflow_datasets (data_dir) or any local copy; `rbve dataset control` writes datasets
of the same schema from dm-control episodes (rbve.datasets.control_generation).

The RLU layer over the generic reader, transforms and TransitionStore:
  * sources: a config name ('cartpole_swingup', or 'cartpole/swingup') or TFDS name
    ('rlu_control_suite/cartpole_swingup') read under data_dir (a local directory or a bucket path), or a
    TFDS directory (local or gs://...);
  * the observation dict is flattened to one float32 vector per step in sorted key order
    (rbve.environments.observation_keys; `store.options['observation_keys']` records it), as the
    control-suite environments do, so a policy trained here runs in `control/<domain>/<task>`;
  * float actions are kept bit for bit: the transforms run on each step's position in place of its
    action, and the float32 action vectors are gathered at the positions they return (a_t and a_{t+m});
  * the transition fields of the discrete loaders: reward and discount n-step targets, next action (with
    next_action_valid), return-to-go, episode return, frame stacking, subsampling a seeded fraction of the
    episodes (before decoding) or of the transitions; in memory (`load_rlu_control`) and streamed from
    disk (`stream_rlu_control`, save_state / restore_state as the other streams).
The data's reward and discount are those of TFDS' realignment (RSA -> SAR; docs/control.md): step t holds
the reward and discount that follow a_t, the final step holds 0 reward (and discount 0 after a terminal
step, 1 otherwise), i.e. the RLDS alignment the transforms expect. The suite's episodes end by the time
limit (truncated, discount 1), so the final transition bootstraps.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import numpy as np

from rbve.datasets import transforms
from rbve.datasets.iterators import ShuffleBufferIterator
from rbve.datasets.rlds_reader import (
  Episodes,
  check_features,
  episode_dataset,
  iter_episodes,
  open_source,
  select_episodes,
  tf_module,
  tfds_module,
  validate_episodes,
)
from rbve.datasets.store import ObservationSpec, TransitionStore, stacked_shape
from rbve.datasets.tensorflow_import import as_written
from rbve.environments.control_envs import RLU_CONFIGS
from rbve.environments.observation_keys import flatten_observation
from rbve.errors import ConfigError, DatasetError, RbveError
from rbve.types import Transitions, transition_dtypes

TFDS_NAME = "rlu_control_suite"
TFDS_VERSION = "1.0.0"
EPISODE_FIELDS = ("episode_id", "timestamp")
# What the transforms check and read besides the observation dict and the float action.
_SCALAR_STEPS = ("reward", "discount", "is_last", "is_terminal")
_FIELDS = Transitions._fields


# ---------------------------------------------------------------------------------------------- schema


def rlu_control_features(observation_sizes: Mapping[str, int], action_size: int) -> dict[str, Any]:
  """The tfds features of the rlu_control_suite schema, as `write_rlds` takes them.

  The same connectors as `RluControlSuite.get_features_dict` (ZLIB float32 vectors per observation key,
  a float32 [action_size] action, float32 reward and discount, int64 episode_id and timestamp).
  """

  tfds = tfds_module()
  observation = tfds.features.FeaturesDict(
    {
      k: tfds.features.Tensor(shape=(int(v),), dtype=np.float32, encoding=tfds.features.Encoding.ZLIB)
      for k, v in observation_sizes.items()
    }
  )
  scalar = lambda dtype: tfds.features.Tensor(shape=(), dtype=dtype)  # what TFDS makes of `np.float32`
  return dict(
    observation=observation,
    action=tfds.features.Tensor(shape=(int(action_size),), dtype=np.float32),
    reward=scalar(np.float32),
    discount=scalar(np.float32),
    episode_metadata={"episode_id": scalar(np.int64), "timestamp": scalar(np.int64)},
  )


class Schema(NamedTuple):
  """What `check_schema` found: the observation keys (flattening order), sizes and the action size."""

  observation_keys: tuple[str, ...]
  observation_sizes: dict[str, int]
  action_size: int

  @property
  def observation_size(self) -> int:
    return int(sum(self.observation_sizes.values()))


def check_schema(opened) -> Schema:
  """Checks the declared features against the rlu_control_suite schema before anything is read."""
  name = opened.name
  steps = opened.step_features
  for field in ("observation", "action"):
    if field not in steps.keys():
      raise DatasetError(
        f"{name}: step field {field!r} is missing; found {sorted(steps.keys())}. Expected "
        f"the rlu_control_suite schema (docs/control.md)"
      )
  check_features(opened, required=_SCALAR_STEPS)
  observation = steps["observation"]
  if hasattr(observation, "keys"):
    sizes = {}
    for key in sorted(observation.keys()):
      feature = observation[key]
      shape = tuple(getattr(feature, "shape", ()) or ()) if not hasattr(feature, "keys") else None
      dtype = getattr(feature, "np_dtype", None)
      if shape is None or len(shape) > 1 or np.dtype(dtype).kind not in "biuf":
        raise DatasetError(
          f"{name}: observation entry {key!r} has shape {shape} and dtype {dtype}; expected a "
          f"float vector (the rlu_control_suite schema). Fix: store one vector per key"
        )
      sizes[key] = int(np.prod(shape))
  else:
    shape = tuple(getattr(observation, "shape", ()) or ())
    if len(shape) != 1:
      raise DatasetError(
        f"{name}: step field 'observation' has shape {shape}; expected a dict of float vectors (or one vector)"
      )
    sizes = {"observation": int(shape[0])}
  action = steps["action"]
  shape = tuple(getattr(action, "shape", ()) or ())
  dtype = np.dtype(getattr(action, "np_dtype", np.int64))
  if len(shape) != 1 or dtype.kind != "f":
    raise DatasetError(
      f"{name}: step field 'action' has shape {shape} and dtype {dtype}; expected a float "
      f"vector [action_size] (continuous actions). Fix: for discrete actions use the 'rlds' "
      f"loader"
    )
  return Schema(tuple(sizes), sizes, int(shape[0]))


# --------------------------------------------------------------------------------------------- sources


def resolve_source(source: str | os.PathLike) -> str:
  """A directory or bucket path as it is; 'cartpole_swingup' or 'cartpole/swingup' ->
  'rlu_control_suite/cartpole_swingup'; another TFDS name ('rlu_control_suite/walker_walk:1.0.0') as is."""
  text = os.fspath(source)
  if "://" in text or Path(text).expanduser().exists() or not isinstance(source, str):
    return text
  head, sep, rest = text.partition("/")
  if sep and (head == TFDS_NAME or head.startswith("rlu_")):
    return text
  config = text.replace("/", "_")
  if config not in RLU_CONFIGS and text.startswith(("/", ".", "~")):
    return text  # a path that does not exist: open_source says so
  return f"{TFDS_NAME}/{config}"


def _open(source, data_dir, split):
  return open_source(resolve_source(source), data_dir=data_dir, split=split)


def _flat_episode(name: str, index: int, ep: dict[str, Any], schema: Schema) -> tuple[dict, np.ndarray]:
  """(episode with a flat float32 observation and no action, its float32 actions [L, A])."""
  steps = dict(ep["steps"])
  observation = steps["observation"]
  if isinstance(observation, Mapping):
    observation = flatten_observation(observation, f"{name}: episode {index}")
  steps["observation"] = np.asarray(observation, np.float32).reshape(len(steps["reward"]), -1)
  actions = np.asarray(steps.pop("action"))
  if actions.shape[1:] != (schema.action_size,):
    raise DatasetError(
      f"{name}: episode {index} has actions of shape {actions.shape[1:]}; expected ({schema.action_size},)"
    )
  ep = {k: v for k, v in ep.items() if k != "steps"}
  ep["steps"] = steps
  return ep, actions


def _indexed(episodes: Episodes) -> Episodes:
  """`episodes` with each step's action replaced by its position (int64), after validation."""
  steps = dict(episodes.steps)
  steps["action"] = np.arange(len(steps["reward"]), dtype=np.int64)
  return Episodes(
    episodes.source, steps, episodes.offsets, episodes.episode_fields, episodes.episode_ids, episodes.metadata
  )


def read_control_episodes(opened, schema: Schema, selection: np.ndarray | None = None) -> tuple[Episodes, np.ndarray]:
  """(Episodes with flat observations and action = step position, the float32 actions [N, A])."""
  eps, ids, actions = [], [], []
  for index, ep in iter_episodes(opened, selection=selection):
    ep, act = _flat_episode(opened.name, index, ep, schema)
    eps.append(ep)
    actions.append(act)
    ids.append(index)
  if not eps:
    raise DatasetError(
      f"{opened.name}: the selection holds no episodes; expected at least one. Fix: pass a larger fraction"
    )
  episodes = Episodes.concatenate(opened.name, eps, ids, opened.metadata)
  episodes = _indexed(episodes)
  validate_episodes(episodes)
  return episodes, np.concatenate(actions).astype(np.float32, copy=False)


def _with_float_actions(store: TransitionStore, actions: np.ndarray) -> TransitionStore:
  """The store with actions[position] in place of each step position (docs/decisions/0098)."""
  return dataclasses.replace(store, action=actions[store.action], next_action=actions[store.next_action])


def _action_bounds(metadata: Mapping[str, Any]) -> tuple[list | None, list | None]:
  return metadata.get("action_minimum"), metadata.get("action_maximum")


# -------------------------------------------------------------------------------------------- in memory


def load_rlu_control(
  source: str | os.PathLike,
  *,
  data_dir: str | os.PathLike | None = None,
  discount: float = 0.99,
  n_step: int = 1,
  frame_stack: int = 1,
  fraction: float = 1.0,
  subsample: str = "episodes",
  seed: int = 0,
  split: str = "train",
) -> TransitionStore:
  """An rlu_control_suite task (or a directory of its schema) as a TransitionStore with float actions.

  Args:
    source: config name ('cartpole_swingup'), TFDS name ('rlu_control_suite/walker_walk') or a directory.
    data_dir: where a name's TFDS files are (e.g. 'gs://rl_unplugged/tensorflow_datasets' or a local copy).
    discount, n_step, frame_stack: see rbve.datasets.transforms.
    fraction, subsample: a seeded fraction of the 'episodes' (chosen before decoding) or 'transitions'.

  Returns:
    TransitionStore: observation float32 [D * frame_stack] (keys in `options['observation_keys']`),
    action / next_action float32 [T, action_size] exactly as stored; num_actions 0 (continuous).
  """
  settings = transforms.TransitionSettings(discount, n_step, frame_stack, fraction, subsample, seed).checked()
  opened = _open(source, data_dir, split)
  schema = check_schema(opened)
  selection = select_episodes(opened.num_episodes, settings.episode_fraction, seed)
  episodes, actions = read_control_episodes(opened, schema, selection)
  store = TransitionStore.from_episodes(episodes, settings, num_actions=0)
  if len(store) == 0:
    raise DatasetError(
      f"{opened.name}: the selection has no transitions; expected at least one. Fix: pass a larger fraction"
    )
  store = _with_float_actions(store, actions)
  minimum, maximum = _action_bounds(episodes.metadata)
  store.options.update(
    observation_keys=list(schema.observation_keys),
    observation_sizes=dict(schema.observation_sizes),
    action_size=schema.action_size,
    action_minimum=minimum,
    action_maximum=maximum,
  )
  return store


# -------------------------------------------------------------------------------------------- streaming


def stream_rlu_control(
  source: str | os.PathLike,
  batch_size: int,
  *,
  data_dir: str | os.PathLike | None = None,
  discount: float = 0.99,
  n_step: int = 1,
  frame_stack: int = 1,
  fraction: float = 1.0,
  subsample: str = "episodes",
  seed: int = 0,
  split: str = "train",
  shuffle_buffer: int = 10_000,
  prefetch: int = 4,
  repeat: bool = True,
  drop_remainder: bool = True,
  shuffle_files: bool | None = None,
  episodes_per_chunk: int = 4,
) -> ShuffleBufferIterator:
  """Batches of Transitions (float actions) streamed from disk; same selection as `load_rlu_control`.

  Pipeline: whole episodes (tf.data, the seeded episode subset dropped before decoding) -> observation
  dict flattened in sorted key order (tf.concat) -> repeat -> chunks of `episodes_per_chunk` episodes ->
  the in-memory path's validation, transforms and gather per chunk -> a seeded shuffle buffer
  (`iterators.ShuffleBufferIterator`, whose position `save_state` / `restore_state` keep). One pass
  (repeat=False, drop_remainder=False) yields the transitions of `load_rlu_control`, in another order.
  """
  tf = tf_module()
  settings = transforms.TransitionSettings(discount, n_step, frame_stack, fraction, subsample, seed).checked()
  if batch_size < 1:
    raise ConfigError(f"batch_size={batch_size}: expected >= 1")
  if episodes_per_chunk < 1:
    raise ConfigError(f"episodes_per_chunk={episodes_per_chunk}: expected >= 1")
  opened = _open(source, data_dir, split)
  schema = check_schema(opened)
  selection = select_episodes(opened.num_episodes, settings.episode_fraction, seed)
  if selection is not None and not len(selection):
    raise DatasetError(f"{opened.name}: the selection holds no episodes; expected at least one")
  spec = observation_spec_of(schema, frame_stack)
  keys = list(schema.observation_keys)
  dict_observation = hasattr(opened.step_features["observation"], "keys")
  steps_read = ("observation", "action") + _SCALAR_STEPS
  errors: list[RbveError] = []

  def flat(ep):
    steps = ep["steps"]
    obs = steps["observation"]
    length = tf.shape(steps["reward"])[0]
    if dict_observation:
      obs = tf.concat([tf.reshape(tf.cast(obs[k], tf.float32), [length, -1]) for k in keys], axis=1)
    out = {f: steps[f] for f in steps_read if f != "observation"}
    out["observation"] = tf.reshape(tf.cast(obs, tf.float32), [length, schema.observation_size])
    return {"_index": ep["_index"], "steps": out}

  dtypes = transition_dtypes(np.float32)
  for field in ("action", "next_action"):
    dtypes[_FIELDS.index(field)] = np.dtype(np.float32)
  shapes = {
    "observation": (None,) + spec.shape,
    "next_observation": (None,) + spec.shape,
    "action": (None, schema.action_size),
    "next_action": (None, schema.action_size),
  }

  no_transitions = tuple(
    np.zeros((0, *[d or 0 for d in shapes.get(f, (None,))[1:]]), d) for f, d in zip(_FIELDS, dtypes)
  )

  def transform(index, row_splits, observation, action, *scalars):
    try:
      steps = dict(zip(_SCALAR_STEPS, scalars), observation=observation)
      steps["action"] = np.arange(len(observation), dtype=np.int64)
      episodes = Episodes(opened.name, steps, row_splits, {}, index, dict(opened.metadata))
      validate_episodes(episodes)
      store = TransitionStore.from_episodes(episodes, settings, num_actions=0)
      out = _with_float_actions(store, np.asarray(action, np.float32)).materialize()
      return tuple(np.asarray(getattr(out, f)) for f in _FIELDS)
    except RbveError as e:  # recorded and raised by the consumer (as rbve.datasets.iterators.stream_parts does)
      errors.append(e.with_traceback(None))
      return no_transitions

  def to_transitions(chunk):
    steps = chunk["steps"]
    flat_values = [steps[f].flat_values for f in steps_read]
    arrays = tf.numpy_function(
      transform,
      [chunk["_index"], steps["reward"].row_splits] + flat_values,
      [tf.as_dtype(d) for d in dtypes],
      stateful=False,
    )
    result = {}
    for field, array in zip(_FIELDS, arrays):
      array.set_shape(shapes.get(field, (None,)))
      result[field] = array
    return result

  files_shuffled = repeat if shuffle_files is None else shuffle_files
  ds = episode_dataset(
    opened,
    step_fields=steps_read,
    episode_fields=(),
    selection=selection,
    shuffle_files=files_shuffled,
    seed=seed,
    parallel=2,
  ).map(as_written(flat))
  if repeat:
    ds = ds.repeat()
  ds = ds.ragged_batch(episodes_per_chunk)
  ds = ds.map(as_written(to_transitions), num_parallel_calls=2, deterministic=True).prefetch(prefetch)
  return ShuffleBufferIterator(
    ds, errors, spec, batch_size, shuffle_buffer, seed, drop_remainder, opened.name, sources=[opened]
  )


def observation_spec_of(schema: Schema, frame_stack: int = 1) -> ObservationSpec:
  return ObservationSpec(stacked_shape((schema.observation_size,), frame_stack), np.dtype(np.float32))


def observation_spec(
  source: str | os.PathLike,
  *,
  data_dir: str | os.PathLike | None = None,
  split: str = "train",
  frame_stack: int = 1,
  **unused: Any,
) -> ObservationSpec:
  """The observation spec of `stream_rlu_control` from the dataset's features alone (nothing is read)."""
  return observation_spec_of(check_schema(_open(source, data_dir, split)), frame_stack)
