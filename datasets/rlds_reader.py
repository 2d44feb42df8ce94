"""Reading RLDS episode datasets into whole-episode arrays.

A source is a TFDS directory (as written by `write_rlds`, or any directory `tfds.builder_from_directory`
reads, local or `gs://...`) or a registered TFDS name such as 'rlu_atari/Pong_run_1' (with `data_dir`).
Each episode's steps are decoded as one tensor per field (a whole-sequence decoder for the RLDS 'steps'
feature), never step by step; all episodes are concatenated into `Episodes`: one array per step field
plus episode offsets.
Every transform in `transforms.py` works on that concatenation with vectorised index arithmetic.

Bad input raises one `rbve.errors.DatasetError` naming the dataset, the episode or field, what was
expected, what was found and how to fix it.
"""

from __future__ import annotations

import dataclasses
import os
import re
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from rbve.datasets import episode_cache
from rbve.datasets.rlds_writer import read_metadata
from rbve.datasets.tensorflow_import import as_written, tf_module, tfds_module
from rbve.errors import ConfigError, DatasetError

# Step fields the transition transforms need (is_first is optional: episode starts come from offsets).
REQUIRED_STEP_FIELDS = ("observation", "action", "reward", "discount", "is_last", "is_terminal")
STANDARD_STEP_FIELDS = REQUIRED_STEP_FIELDS + ("is_first",)
_FIX_WRITE = "write it with rbve.datasets.write_rlds (see its docstring for the RLDS layout)"


@dataclasses.dataclass(frozen=True)
class Episodes:
  """Episodes concatenated along one step axis.

  steps[f][offsets[e]:offsets[e+1]] are the steps of episode e (RLDS alignment: step t holds s_t, a_t and
  the r_t, d_t that follow a_t; the final step holds the last observation with is_last=True).
  episode_ids[e] is the episode's position in the source split (read order), used in messages and for
  seeded subsampling, so a chunk of episodes (streaming) keeps the ids it has in the whole dataset.
  """

  source: str
  steps: dict[str, np.ndarray]
  offsets: np.ndarray  # int64 [E + 1]
  episode_fields: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # [E] each
  episode_ids: np.ndarray | None = None  # int64 [E]; arange(E) when None
  metadata: dict[str, Any] = dataclasses.field(default_factory=dict)

  def __post_init__(self):
    offsets = np.asarray(self.offsets, np.int64)
    object.__setattr__(self, "offsets", offsets)
    ids = np.arange(len(offsets) - 1) if self.episode_ids is None else self.episode_ids
    object.__setattr__(self, "episode_ids", np.asarray(ids, np.int64))

  @property
  def num_episodes(self) -> int:
    return len(self.offsets) - 1

  @property
  def lengths(self) -> np.ndarray:
    """Steps per episode (including the final observation step)."""
    return np.diff(self.offsets)

  @property
  def num_transitions(self) -> int:
    return int(np.maximum(self.lengths - 1, 0).sum())

  def episode(self, e: int) -> dict[str, Any]:
    """Episode e in the layout `write_rlds` takes."""
    lo, hi = self.offsets[e], self.offsets[e + 1]
    out: dict[str, Any] = {k: v[e] for k, v in self.episode_fields.items()}
    out["steps"] = {k: _slice_steps(v, lo, hi) for k, v in self.steps.items()}
    return out

  def describe(self, e: int) -> str:
    return f"{self.source}: episode {int(self.episode_ids[e])} ({int(self.lengths[e])} steps)"

  @classmethod
  def concatenate(
    cls,
    source: str,
    episodes: Sequence[Mapping[str, Any]],
    episode_ids: Sequence[int] | None = None,
    metadata: Mapping[str, Any] | None = None,
  ) -> "Episodes":
    """Concatenates episode dicts ({'steps': {field: [L, ...]}, <episode field>: scalar})."""
    if not episodes:
      raise DatasetError(f"{source}: has no episodes (expected at least one); check the split or fraction")
    keys = list(episodes[0]["steps"].keys())
    flat = [k for k in keys if not isinstance(episodes[0]["steps"][k], Mapping)]  # dicts: observation dicts
    lengths = [len(np.asarray(ep["steps"][flat[0]])) for ep in episodes] if flat else [0] * len(episodes)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    steps = {k: _concatenate_steps([ep["steps"][k] for ep in episodes]) for k in keys}
    ep_keys = [k for k in episodes[0] if k != "steps"]
    fields = {k: np.asarray([ep[k] for ep in episodes]) for k in ep_keys}
    return cls(
      source, steps, offsets, fields, None if episode_ids is None else np.asarray(episode_ids), dict(metadata or {})
    )


def _concatenate_steps(values: Sequence[Any]) -> Any:
  """One step field of several episodes concatenated; a dict field (an observation dict) per entry."""
  if isinstance(values[0], Mapping):
    return {k: _concatenate_steps([v[k] for v in values]) for k in values[0]}
  return np.concatenate([np.asarray(v) for v in values])


def _slice_steps(value: Any, lo: int, hi: int) -> Any:
  return {k: _slice_steps(v, lo, hi) for k, v in value.items()} if isinstance(value, Mapping) else value[lo:hi]


# --------------------------------------------------------------------------------------------- sources


@dataclasses.dataclass(frozen=True)
class OpenedSource:
  builder: Any  # tfds.core.DatasetBuilder
  name: str  # how messages name the dataset
  metadata: dict[str, Any]
  split: str

  @property
  def step_features(self):
    return self.builder.info.features["steps"]

  @property
  def num_episodes(self) -> int:
    return int(self.builder.info.splits[self.split].num_examples)


def _first_line(e: Exception) -> str:
  return f"{type(e).__name__}: {_message_line(e)}"


def _looks_like_path(s: str) -> bool:
  return s.startswith(("/", "./", "../", "~")) or s in (".", "..") or s.endswith(("/", os.sep))


def _find_info_dir(path: Path) -> Path:
  if (path / "dataset_info.json").exists():
    return path
  # hidden folders are skipped: write_rlds writes into `.<name>.tmp-<nonce>` and renames it when complete,
  # so a writer killed mid-way leaves a hidden folder that is never taken for a dataset
  found = sorted(
    p.parent
    for p in path.glob("**/dataset_info.json")
    if len(p.relative_to(path).parts) <= 4 and not any(part.startswith(".") for part in p.relative_to(path).parts[:-1])
  )
  if len(found) == 1:
    return found[0]
  if not found:
    raise DatasetError(
      f"{path}: is not a TFDS dataset directory: expected a dataset_info.json in it (or in one folder "
      f"below), found none. Fix: pass the directory write_rlds wrote, or a TFDS name with data_dir="
    )
  listing = ", ".join(str(p) for p in found[:5])
  more = ", ..." if len(found) > 5 else ""
  raise DatasetError(
    f"{path}: holds {len(found)} TFDS datasets ({listing}{more}); expected one. Fix: pass one of those directories"
  )


def open_source(
  source: str | os.PathLike, *, data_dir: str | os.PathLike | None = None, split: str | None = "train"
) -> OpenedSource:
  """Resolves a TFDS directory or a registered TFDS name to a builder, with clear errors.

  split=None opens 'train' if the dataset has it, else its first split in sorted order.
  """
  tfds = tfds_module()
  from tensorflow_datasets.core.registered import DatasetNotFoundError

  text = os.fspath(source)
  path = Path(text).expanduser()
  metadata: dict[str, Any] = {}
  if "://" in text:  # remote directory (gs://, s3://...)
    name = text
    try:
      builder = tfds.builder_from_directory(text)
    except Exception as e:  # noqa: BLE001 - any tfds/gfile failure becomes one clear error
      raise DatasetError(
        f"{text}: cannot open it as a TFDS directory ({_first_line(e)}). Fix: check the path and access"
      ) from None
  elif path.exists():
    info_dir = _find_info_dir(path)
    name = str(path)
    try:
      builder = tfds.builder_from_directory(str(info_dir))
    except Exception as e:  # noqa: BLE001
      raise DatasetError(
        f"{path}: {info_dir / 'dataset_info.json'} (or features.json beside it) cannot be "
        f"read by tfds ({_first_line(e)}). Fix: fetch the dataset's metadata files again "
        f"(or rewrite the dataset), then run `rbve dataset verify {path}`"
      ) from e

    metadata = read_metadata(info_dir)
  elif _looks_like_path(text) or not isinstance(source, str):  # a Path object is always a path
    raise DatasetError(
      f"{text}: path does not exist (expected a TFDS directory written by write_rlds). "
      f"Fix: check the path, or generate the dataset first"
    )
  else:
    name = f"TFDS dataset {text!r}" + (f" (data_dir={os.fspath(data_dir)})" if data_dir else "")
    try:
      builder = tfds.builder(text, data_dir=None if data_dir is None else os.fspath(data_dir))
    except DatasetNotFoundError:
      raise DatasetError(
        f"{text!r}: no such directory and no registered TFDS dataset of that name"
        f"{f' in data_dir={os.fspath(data_dir)}' if data_dir else ''}. Expected a TFDS directory or a "
        f"name like 'rlu_atari/Pong_run_1'. Fix: check the spelling, the path, or pass data_dir="
      ) from None
    except Exception as e:  # noqa: BLE001 - e.g. an unknown config of a known dataset
      raise DatasetError(
        f"{name}: tfds cannot make a builder for it ({_first_line(e)}). "
        f"Fix: check the name/config (e.g. 'rlu_atari/Pong_run_1')"
      ) from None
    if builder.data_dir and Path(builder.data_dir).exists():
      metadata = read_metadata(builder.data_dir)
  if "steps" not in builder.info.features:
    raise DatasetError(
      f"{name}: has no 'steps' feature, so it is not an RLDS dataset; found features "
      f"{sorted(builder.info.features.keys())}. Fix: {_FIX_WRITE}"
    )
  if split is None:
    names = sorted(builder.info.splits.keys())
    split = "train" if "train" in names or not names else names[0]
  if split not in builder.info.splits and split.split("[")[0] not in builder.info.splits:
    if not builder.info.splits and not _is_prepared(builder):
      raise DatasetError(_not_prepared(name, data_dir))
    raise DatasetError(
      f"{name}: has no split {split!r}; found splits {sorted(builder.info.splits.keys())}. "
      f"Fix: pass split= one of those"
    )
  return OpenedSource(builder, name, metadata, split)


def _is_prepared(builder) -> bool:
  try:
    return bool(builder.is_prepared())
  except Exception:  # noqa: BLE001 - read-only builders
    return True


def _not_prepared(name: str, data_dir) -> str:
  where = os.fspath(data_dir) if data_dir else None
  return (
    f"{name}: is registered but its files are not in data_dir={where} "
    f"(expected prepared TFDS files there). Fix: pass data_dir= where they are (for RL Unplugged "
    f"'gs://rl_unplugged/tensorflow_datasets') or run tfds.builder(name).download_and_prepare()"
  )


# ---------------------------------------------------------------------------------------------- checks


def _feature_spec(feature) -> tuple[tuple, np.dtype | None]:
  shape = tuple(getattr(feature, "shape", ()) or ())
  dtype = getattr(feature, "np_dtype", None)
  return shape, (None if dtype is None else np.dtype(dtype))


def check_features(
  opened: OpenedSource, required: Sequence[str] = REQUIRED_STEP_FIELDS, *, float_actions: bool = False
) -> None:
  """Checks the declared step features before anything is read: presence, dtypes, ranks (with
  float_actions, an action may also be a float vector per step: the control suite's, Minari's Box)."""
  steps = opened.step_features
  found = sorted(steps.keys())
  for field in required:
    if field not in steps.keys():
      raise DatasetError(
        f"{opened.name}: step field {field!r} is missing: expected the RLDS step fields "
        f"{list(REQUIRED_STEP_FIELDS)}, found {found}. Fix: {_FIX_WRITE} (pass {field}= or add it "
        f"to the steps)"
      )
  for field in steps.keys():
    feature = steps[field]
    if field not in STANDARD_STEP_FIELDS or (field in ("observation", "action") and field not in required):
      continue  # not read (e.g. `rbve dataset stats` reads neither observations nor actions)
    if hasattr(feature, "keys"):  # a FeaturesDict (its shape and np_dtype are dicts)
      if field == "observation":  # a dict observation: numeric entries, flattened by the store
        for key in feature.keys():
          if not hasattr(feature[key], "keys"):  # nested dicts are checked as data, when flattened
            _check_observation_entry(opened.name, key, *_feature_spec(feature[key]))
        continue
      raise DatasetError(
        f"{opened.name}: step field {field!r} is a dict of features "
        f"{sorted(feature.keys())}; "
        f"expected one tensor. Fix: store a single array (flatten the dict)"
      )
    shape, dtype = _feature_spec(feature)
    _check_spec(opened.name, field, shape, dtype, float_actions=float_actions)


def _check_observation_entry(name: str, key: str, shape: tuple, dtype: np.dtype | None) -> None:
  if isinstance(shape, dict) or isinstance(dtype, dict) or (dtype is not None and dtype.kind not in "biuf"):
    raise DatasetError(
      f"{name}: observation entry {key!r} is not a numeric tensor (shape {shape}, dtype "
      f"{dtype}); expected numbers. Fix: store numeric observation entries"
    )


def _check_spec(
  name: str, field: str, shape: tuple, dtype: np.dtype | None, where: str = "step field", *, float_actions: bool = False
) -> None:
  """Raises if one step field's per-step shape or dtype does not fit the RLDS transforms (float_actions:
  an action may be a float vector [D])."""
  if dtype is None:
    return
  kind = dtype.kind
  if field == "action" and float_actions and kind == "f":
    if len(shape) != 1:
      raise DatasetError(
        f"{name}: {where} 'action' has per-step shape {shape}; expected a scalar (discrete) or a float vector "
        f"[D] (float actions). Fix: store one action (vector) per step"
      )
    return
  if field == "observation":
    if len(shape) < 1:
      raise DatasetError(
        f"{name}: {where} 'observation' has rank 0 (shape {shape}); expected rank >= 1 "
        f"(a vector or an image, frames are stacked on the last axis). Fix: store "
        f"observations as arrays of shape (1,) or more"
      )
    if kind not in "biuf":
      raise DatasetError(
        f"{name}: {where} 'observation' has dtype {dtype}; expected a numeric dtype. Fix: store numeric observations"
      )
    return
  if len(shape) != 0:
    raise DatasetError(
      f"{name}: {where} {field!r} has per-step shape {shape}; expected a scalar per step. "
      f"Fix: store one {field} value per step"
    )
  if field == "action" and kind not in "iu":
    raise DatasetError(
      f"{name}: {where} 'action' has dtype {dtype}; expected an integer (discrete actions "
      f"index the Q-values). Fix: store actions as int64 (write_rlds(..., action=np.int64))"
    )
  if field in ("reward", "discount") and kind not in "biuf":
    raise DatasetError(f"{name}: {where} {field!r} has dtype {dtype}; expected a float. Fix: store float32")
  if field in ("is_first", "is_last", "is_terminal") and kind != "b":
    raise DatasetError(f"{name}: {where} {field!r} has dtype {dtype}; expected bool. Fix: store booleans")


def validate_episodes(
  episodes: Episodes, required: Sequence[str] = REQUIRED_STEP_FIELDS, *, float_actions: bool = False
) -> None:
  """Vectorised checks of the data itself; raises one DatasetError for the first problem found
  (float_actions: float action vectors are accepted, finite on every step an action was taken)."""
  src = episodes.source
  for field in required:
    if field not in episodes.steps:
      raise DatasetError(f"{src}: step field {field!r} is missing; found {sorted(episodes.steps)}. Fix: {_FIX_WRITE}")
  for field in STANDARD_STEP_FIELDS:
    if field in episodes.steps:
      arr = episodes.steps[field]
      if isinstance(arr, Mapping) and field == "observation":
        for key, value in arr.items():
          value = np.asarray(value)
          _check_observation_entry(src, key, value.shape[1:], value.dtype)
        continue
      _check_spec(src, field, arr.shape[1:], arr.dtype, float_actions=float_actions)
  lengths = episodes.lengths
  empty = np.flatnonzero(lengths == 0)
  if empty.size:
    raise DatasetError(
      f"{episodes.describe(empty[0])}: the episode is empty; expected at least one step "
      f"(the final observation, is_last=True){_more(empty)}. Fix: drop empty episodes "
      f"before writing"
    )
  starts, last = episodes.offsets[:-1], episodes.offsets[1:] - 1
  is_last = episodes.steps["is_last"].astype(bool)
  last_count = np.add.reduceat(is_last.astype(np.int64), starts)
  bad = np.flatnonzero(~is_last[last] | (last_count != 1))
  if bad.size:
    e = bad[0]
    where = np.flatnonzero(is_last[starts[e] : last[e] + 1]).tolist()
    found = "no step with is_last=True" if not where else f"is_last=True at steps {where}"
    raise DatasetError(
      f"{episodes.describe(e)}: expected exactly one is_last=True, on its final step "
      f"{int(lengths[e]) - 1}; found {found}{_more(bad)}. Fix: end every episode with one "
      f"final step (the last observation) marked is_last"
    )
  if "is_terminal" in episodes.steps:
    early = episodes.steps["is_terminal"].astype(bool) & ~is_last
    if early.any():
      i = int(np.flatnonzero(early)[0])
      e = int(np.searchsorted(episodes.offsets, i, side="right") - 1)
      raise DatasetError(
        f"{episodes.describe(e)}: is_terminal=True at step {i - starts[e]}, which is not "
        f"its final step; expected is_terminal only on the is_last step. Fix: split the "
        f"episode there"
      )
  mid = np.ones(len(is_last), bool)
  mid[last] = False  # the final step's action/reward/discount are padding
  _check_observations(episodes, starts)
  _check_actions(episodes, mid, starts)
  fields = [("reward", None, None), ("discount", 0.0, 1.0)]
  action = episodes.steps.get("action")
  if isinstance(action, np.ndarray) and action.dtype.kind == "f":
    fields.append(("action", None, None))
  for field, lo, hi in fields:
    if field not in episodes.steps:
      continue
    values = episodes.steps[field].astype(np.float64)
    if values.ndim > 1:  # a float action vector per step: finite in every dimension
      values = np.where(np.isfinite(values).all(axis=tuple(range(1, values.ndim))), 0.0, np.nan)
    bad_value = mid & ~np.isfinite(values)
    if lo is not None:
      bad_value |= mid & np.isfinite(values) & ((values < lo) | (values > hi))
    if bad_value.any():
      idx = np.flatnonzero(bad_value)
      i = int(idx[0])
      e = int(np.searchsorted(episodes.offsets, i, side="right") - 1)
      expected = "a finite value" if lo is None else f"a value in [{lo}, {hi}]"
      raise DatasetError(
        f"{episodes.describe(e)}: {field} at step {i - starts[e]} is {values[i]}; expected "
        f"{expected} ({idx.size} bad step(s) in all). Fix: clean or drop those episodes"
      )


def _check_observations(episodes: Episodes, starts: np.ndarray) -> None:
  """Float observations must be finite on every step (the final observation included)."""
  obs = episodes.steps.get("observation")
  if obs is None or not isinstance(obs, np.ndarray) or obs.dtype.kind != "f":
    return
  bad = ~np.isfinite(obs.reshape(len(obs), -1)).all(axis=1)
  if bad.any():
    i = int(np.flatnonzero(bad)[0])
    e = int(np.searchsorted(episodes.offsets, i, side="right") - 1)
    raise DatasetError(
      f"{episodes.describe(e)}: observation at step {i - starts[e]} holds "
      f"{'NaN' if np.isnan(obs[i]).any() else 'inf'}; expected finite values "
      f"({int(bad.sum())} bad step(s) in all). Fix: clean or drop those episodes"
    )


def _check_actions(episodes: Episodes, mid: np.ndarray, starts: np.ndarray) -> None:
  """Actions taken (final-step padding aside) must index the action set: 0 <= a < num_actions, the
  upper bound when the dataset's metadata gives num_actions."""
  action = episodes.steps.get("action")
  if action is None or not isinstance(action, np.ndarray) or action.dtype.kind not in "iu":
    return
  n = episodes.metadata.get("num_actions")
  bad = mid & (action < 0)
  if n is not None:
    bad |= mid & (action >= int(n))
  if bad.any():
    i = int(np.flatnonzero(bad)[0])
    e = int(np.searchsorted(episodes.offsets, i, side="right") - 1)
    allowed = f"0..{int(n) - 1} (num_actions={int(n)} in the dataset's metadata)" if n is not None else ">= 0"
    raise DatasetError(
      f"{episodes.describe(e)}: action at step {i - starts[e]} is {int(action[i])}; "
      f"expected an action in {allowed} ({int(bad.sum())} bad step(s) in all). Fix: "
      f"clean or drop those episodes, or correct num_actions in the metadata"
    )


def _more(bad: np.ndarray) -> str:
  return f" ({bad.size} such episodes in all)" if bad.size > 1 else ""


# -------------------------------------------------------------------------------------- storage faults


@dataclasses.dataclass(frozen=True)
class Shard:
  """One file of a split: its path, the split, the position of its first episode in the split and the
  number of records dataset_info.json says it holds."""

  path: str
  split: str
  first_episode: int
  num_records: int

  @property
  def name(self) -> str:
    return os.path.basename(self.path)

  def episodes(self) -> str:
    last = self.first_episode + self.num_records - 1
    return f"episodes {self.first_episode}-{last}" if self.num_records != 1 else f"episode {last}"


def split_shards(opened: OpenedSource, split: str | None = None) -> list[Shard]:
  """The shard files of a whole split (a slice such as 'train[:10]' lists its whole split), in file order."""
  base = (split or opened.split).split("[")[0]
  shards, first = [], 0
  for fi in opened.builder.info.splits[base].file_instructions:
    count = int(fi.examples_in_shard)
    shards.append(Shard(os.fspath(fi.filename), base, first, count))
    first += count
  return shards


def probe_shard(shard: Shard) -> tuple[int, str | None]:
  """Reads one shard's records (no decoding): (records read, the problem found or None if sound).

  The TFRecord checksums catch overwritten bytes; a short count against dataset_info.json catches a
  truncated file.
  """
  tf = tf_module()
  try:
    if not tf.io.gfile.exists(shard.path):
      return 0, "the file is missing"
  except (tf.errors.OpError, OSError) as e:
    return 0, f"it cannot be opened ({_first_line(e)})"
  count = 0
  try:
    for _ in tf.data.TFRecordDataset(shard.path):
      count += 1
  except (tf.errors.OpError, OSError) as e:
    return count, f"{_tf_reason(e)} ({_first_line(e).rstrip('.')})"
  if count != shard.num_records:
    return count, (
      f"it holds {count} record(s), dataset_info.json says {shard.num_records} "
      f"(the file is truncated or from another copy of the dataset)"
    )
  return count, None


def _tf_reason(e: Exception) -> str:
  name = type(e).__name__
  if name == "DataLossError" and "truncated" in str(e):
    return "the file is truncated (its last record is cut short)"
  return {
    "DataLossError": "a record is corrupt",
    "PermissionDeniedError": "permission denied",
    "NotFoundError": "the file is missing",
    "OutOfRangeError": "the file ends early (truncated)",
    "UnavailableError": "the storage became unavailable",
    "DeadlineExceededError": "a read timed out",
  }.get(name, "reading failed")


def dataset_path(opened: OpenedSource) -> str:
  """The directory `rbve dataset verify` takes for this source."""
  data_dir = getattr(opened.builder, "data_dir", None)
  return os.fspath(data_dir) if data_dir else opened.name


def verify_hint(opened: OpenedSource) -> str:
  return f"run `rbve dataset verify {dataset_path(opened)}`"


def read_failure(sources: Sequence[OpenedSource], error: Exception, *, after: int | None = None) -> DatasetError:
  """The DatasetError for a storage fault met while reading `sources` (one, or the splits of a stream).

  The shard is the file the error names; otherwise the shards are read one by one (only on this error
  path), starting with the one holding episode `after + 1` (the episode after the last one read), until
  one is missing, unreadable, corrupt or short. The message names the dataset, the shard, the episode
  where known, and what to do.
  """
  found = _first_line(error).rstrip(".")
  shards = [shard for opened in sources for shard in split_shards(opened)]
  owner = {}
  for opened in sources:
    for shard in split_shards(opened):
      owner[shard.path] = opened
  text = str(error)
  named = [shard for shard in shards if shard.path in text or shard.name in text]
  if named:
    order = named[:1] + [s for s in shards if s is not named[0]]
  elif after is not None and len(sources) == 1:
    start = next((i for i, s in enumerate(shards) if s.first_episode + s.num_records > after + 1), 0)
    order = shards[start:] + shards[:start]
  else:
    order = shards
  for shard in _probe_order(order):
    count, problem = probe_shard(shard)
    if problem is None:
      continue
    opened = owner[shard.path]
    where = f" (split {shard.split!r})" if len(sources) > 1 or shard.split != "train" else ""
    at = ""
    if 0 < count < shard.num_records or "corrupt" in problem:
      episode = shard.first_episode + count
      last = shard.first_episode + shard.num_records - 1
      at = (
        f"; episode {episode} (record {count} of the shard) is the first that cannot be read"
        if episode < last
        else f"; episode {episode} (its last record) cannot be read"
      )
    stopped = "" if found in problem else f" Reading stopped with {found}."
    return DatasetError(
      f"{opened.name}{where}: shard {shard.path} ({shard.episodes()}) is unreadable: {problem}{at}."
      f"{stopped} Fix: fetch that shard again (or rewrite the dataset), then {verify_hint(opened)}"
    )
  if named:
    opened = owner[named[0].path]
    return DatasetError(
      f"{opened.name}: reading shard {named[0].path} ({named[0].episodes()}) failed with {found}; the "
      f"shard reads back whole now, so the fault was transient (a remote or network read). Fix: retry; "
      f"if it recurs, fetch that shard again and {verify_hint(opened)}"
    )
  opened = sources[0]
  return DatasetError(
    f"{opened.name}: reading failed with {found}; every shard reads back whole now, so the fault was "
    f"transient (a remote or network read) or in decoding a record. Fix: retry; if it recurs, "
    f"{verify_hint(opened)}"
  )


def _probe_order(shards: list[Shard]) -> list[Shard]:
  """`shards` with the missing ones first (a cheap look at every file before any is read whole)."""
  tf = tf_module()

  def missing(shard: Shard) -> bool:
    try:
      return not tf.io.gfile.exists(shard.path)
    except (tf.errors.OpError, OSError):
      return True

  gone = [s for s in shards if missing(s)]
  return gone + [s for s in shards if s not in gone]


def _message_line(e: Exception) -> str:
  """The first line of a TensorFlow error without its '{{function_node ...}}' prefix and op suffix."""
  line = str(e).splitlines()[0] if str(e) else ""
  line = re.sub(r"^\{\{function_node [^}]*\}\}\s*", "", line)
  return re.sub(r"\s*\[Op:[^\]]*\].*$", "", line)


# --------------------------------------------------------------------------------------------- reading


def select_episodes(num_episodes: int, fraction: float, seed: int) -> np.ndarray | None:
  """Seeded choice of round(fraction * E) episodes (at least one), sorted; None keeps all."""
  if not 0.0 < fraction <= 1.0:
    raise ConfigError(f"fraction={fraction}: expected 0 < fraction <= 1")
  if fraction >= 1.0:
    return None
  n = max(1, int(round(fraction * num_episodes)))
  return np.sort(np.random.default_rng(seed).permutation(num_episodes)[:n])


def episode_dataset(
  opened: OpenedSource,
  *,
  step_fields: Sequence[str] | None = None,
  episode_fields: Sequence[str] | None = None,
  selection: np.ndarray | None = None,
  shuffle_files: bool = False,
  seed: int = 0,
  parallel: int | None = None,
):
  """tf.data.Dataset of whole episodes: {'steps': {field: [L, ...]}, '_index': int64, <episode fields>}.

  The RLDS 'steps' feature is decoded as one sequence (every field at once, [L, ...] tensors, images
  decoded in one vectorised op) instead of the per-step nested dataset tfds builds by default. Step fields
  left out of `step_fields` are not decoded. `selection` (sorted episode positions) drops the other
  episodes before their steps are decoded. Reading order is file order unless shuffle_files.
  """
  tf = tf_module()
  tfds = tfds_module()
  features = opened.builder.info.features
  all_steps = list(opened.step_features.keys())
  keep = all_steps if step_fields is None else [f for f in all_steps if f in step_fields]
  keep_ep = [k for k in features.keys() if k != "steps" and (episode_fields is None or k in episode_fields)]
  skipped = {f: _skip_feature(tfds, opened.step_features[f]) for f in all_steps if f not in keep}
  read_config = tfds.ReadConfig(
    interleave_cycle_length=1, shuffle_seed=seed if shuffle_files else None, add_tfds_id=True
  )
  decoders = {"steps": _whole_steps_decoder(tfds)(skipped)}
  skip_episode = {k: tfds.decode.SkipDecoding() for k in features.keys() if k != "steps" and k not in keep_ep}
  decoders.update(skip_episode)
  ds = opened.builder.as_dataset(
    split=opened.split, shuffle_files=shuffle_files, read_config=read_config, decoders=decoders
  )
  position = _position_in_split(opened)
  ds = ds.map(as_written(lambda ep: (position(ep["tfds_id"]), ep)))
  if selection is not None:
    mask = np.zeros(opened.num_episodes, bool)
    mask[selection] = True
    mask_t = tf.constant(mask)
    ds = ds.filter(as_written(lambda i, ep: tf.gather(mask_t, i)))

  def select(i, ep):
    out = {k: ep[k] for k in keep_ep}
    out["steps"] = {f: ep["steps"][f] for f in keep}
    out["_index"] = i
    return out

  num_calls = tf.data.AUTOTUNE if parallel is None else parallel
  return ds.map(as_written(select), num_parallel_calls=num_calls, deterministic=True).prefetch(2)


def _position_in_split(opened: OpenedSource):
  """tfds_id (b'<shard file>__<record>') -> the episode's position in the split, a tf int64.

  The position is the episode's index in file order (what `read_episodes` and `select_episodes`
  count), whatever order the shards are read in: with shuffled files an enumeration of the stream
  would number the episodes differently in every epoch, and a seeded episode subset would drift.
  """
  tf = tf_module()
  instructions = opened.builder.info.splits[opened.split].file_instructions
  names = tf.constant([os.path.basename(os.fspath(fi.filename)) for fi in instructions])
  takes = np.array([fi.take for fi in instructions], np.int64)
  # position = (episodes of the instructions before this one) + record - skip
  bases = tf.constant(
    np.concatenate([[0], np.cumsum(takes)])[:-1] - np.array([fi.skip for fi in instructions], np.int64)
  )

  def position(tfds_id):
    shard = tf.strings.regex_replace(tfds_id, "__[0-9]+$", "")
    record = tf.strings.to_number(tf.strings.regex_replace(tfds_id, "^.*__", ""), tf.int64)
    which = tf.argmax(tf.cast(tf.equal(names, shard), tf.int32))
    return tf.gather(bases, which) + record

  return position


def _skip_decoding(tfds):
  class SkipWholeSequence(tfds.decode.SkipDecoding):
    """SkipDecoding without tfds' per-step tf.map_fn over the sequence (the field is dropped anyway)."""

    def decode_batch_example(self, serialized_example):
      return serialized_example

  return SkipWholeSequence()


def _skip_feature(tfds, feature):
  """The skip decoder of one step feature: a dict of them for a FeaturesDict (an observation dict)."""
  if hasattr(feature, "keys"):
    return {k: _skip_feature(tfds, feature[k]) for k in feature.keys()}
  return _skip_decoding(tfds)


def _whole_steps_decoder(tfds):
  @tfds.decode.make_decoder()
  def whole_steps(example, feature, inner_decoders):
    # `feature` is the tfds Dataset feature of the steps; decode its serialized [L, ...] tensors as a
    # Sequence of the same inner features: one batch decode per field, no per-step dataset.
    return tfds.features.Sequence(feature.feature).decode_example(example, decoders=inner_decoders)

  return whole_steps


def iter_episodes(opened: OpenedSource, **kwargs) -> Iterator[tuple[int, dict[str, Any]]]:
  """(episode position, numpy episode dict) in reading order; see `episode_dataset` for kwargs.

  A storage fault while reading (truncated, corrupt or missing shard, permission denied, a remote read
  failing) raises one DatasetError naming the shard (see `read_failure`).
  """
  tf = tf_module()
  tfds = tfds_module()
  iterator = iter(tfds.as_numpy(episode_dataset(opened, **kwargs)))
  last = None
  while True:
    try:
      ep = next(iterator)
    except StopIteration:
      return
    except (tf.errors.OpError, OSError) as e:
      raise read_failure([opened], e, after=last) from e
    index = int(ep.pop("_index"))
    last = index
    yield index, ep


def read_episodes(
  source: str | os.PathLike,
  *,
  data_dir: str | os.PathLike | None = None,
  split: str = "train",
  step_fields: Sequence[str] | None = None,
  episode_fields: Sequence[str] | None = None,
  required: Sequence[str] = REQUIRED_STEP_FIELDS,
  fraction: float = 1.0,
  seed: int = 0,
  validate: bool = True,
) -> Episodes:
  """Reads (a seeded fraction of) the episodes of an RLDS source into one `Episodes`.

  Args:
    source: TFDS directory or registered TFDS name.
    step_fields / episode_fields: fields to keep (None: all); `required` fields are always kept.
    required: step fields that must exist (checked before reading).
    fraction, seed: keep round(fraction * E) episodes chosen with `seed` (see `select_episodes`).
    validate: run `validate_episodes` on what was read.

  A local directory read once is loaded again from its decoded copy, without TensorFlow, until any of its
  files changes (`episode_cache`).
  """
  arguments = dict(
    split=split,
    step_fields=None if step_fields is None else list(step_fields),
    episode_fields=None if episode_fields is None else list(episode_fields),
    required=list(required),
    fraction=float(fraction),
    seed=int(seed) if fraction < 1.0 else 0,  # every episode: the seed chooses nothing
    validate=bool(validate),
  )
  key = episode_cache.entry_key("episodes", source, arguments, data_dir=data_dir)
  kept = episode_cache.load_episodes(key)
  if kept is not None:
    return Episodes(str(Path(os.fspath(source)).expanduser()), **kept)
  episodes = _read_episodes(source, data_dir, split, step_fields, episode_fields, required, fraction, seed, validate)
  episode_cache.save_episodes(key, episodes)
  return episodes


def _read_episodes(source, data_dir, split, step_fields, episode_fields, required, fraction, seed, validate):
  opened = open_source(source, data_dir=data_dir, split=split)
  check_features(opened, required)
  if step_fields is not None:
    step_fields = list(dict.fromkeys(list(step_fields) + list(required)))
  selection = select_episodes(opened.num_episodes, fraction, seed)
  ids, eps = [], []
  for index, ep in iter_episodes(opened, step_fields=step_fields, episode_fields=episode_fields, selection=selection):
    ids.append(index)
    eps.append(ep)
  episodes = Episodes.concatenate(opened.name, eps, ids, opened.metadata)
  if validate:
    validate_episodes(episodes, required)
  return episodes
