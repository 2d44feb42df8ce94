"""`verify_dataset`: read every record of every split of an RLDS dataset and say whether it is sound.

For each shard file of each split: the file exists and opens, every TFRecord's checksums hold, the
record count equals the shard length in dataset_info.json, every record decodes, and its episodes keep
the RLDS rules the loader enforces (`rlds_reader.validate_episodes`: required fields, one final is_last,
is_terminal only there, finite rewards, discounts in [0, 1]). For the dataset: dataset_info.json and the
metadata beside it can be read, the declared step features fit (`check_features`), each split's
num_examples equals the sum of its shard lengths, and the episode count in rbve_metadata.json (if any)
equals the episodes found. A shard is read one chunk of episodes at a time, so memory holds a chunk.

Every layout the loaders read is accepted: vector, image and dict observations (the control suite's dict
of vectors, DMLab's nested pixels), discrete actions and float action vectors, the RL Unplugged Atari,
DMLab and control-suite schemas, and Minari datasets (a dataset directory or an id in the local Minari
store: every episode read through the minari loader's conversion and checked by the same rules).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import numpy as np

from rbve.datasets import minari_loader, rlds_reader
from rbve.datasets.rlds_reader import REQUIRED_STEP_FIELDS, Episodes, Shard
from rbve.datasets.rlds_writer import METADATA_FILE
from rbve.datasets.tensorflow_import import as_written
from rbve.errors import DatasetError

_CHUNK = 16  # episodes validated at a time


@dataclasses.dataclass(frozen=True)
class ShardReport:
  """One shard: how many records it holds and the first problem found in it (None: sound)."""

  path: str
  split: str
  first_episode: int
  expected: int  # records dataset_info.json gives it
  records: int  # whole records read
  problem: str | None = None

  @property
  def ok(self) -> bool:
    return self.problem is None


@dataclasses.dataclass(frozen=True)
class VerifyReport:
  """The whole dataset: its shards and the problems that belong to no one shard."""

  source: str
  splits: tuple[str, ...]
  shards: tuple[ShardReport, ...]
  problems: tuple[str, ...]

  @property
  def ok(self) -> bool:
    return not self.problems and all(s.ok for s in self.shards)

  @property
  def episodes(self) -> int:
    return sum(s.records for s in self.shards)

  @property
  def bad_shards(self) -> list[ShardReport]:
    return [s for s in self.shards if not s.ok]

  def format(self) -> str:
    lines = [f"dataset: {self.source}"]
    for split in self.splits:
      shards = [s for s in self.shards if s.split == split]
      lines.append(
        f"split {split!r}: {len(shards)} shard(s), {sum(s.expected for s in shards)} episode(s) "
        f"in dataset_info.json, {sum(s.records for s in shards)} read"
      )
      for s in shards:
        span = f"episodes {s.first_episode}-{s.first_episode + s.expected - 1}"
        state = "ok " if s.ok else "BAD"
        lines.append(
          f"  {state} {os.path.basename(s.path)}  {span} ({s.records}/{s.expected} records)"
          + ("" if s.ok else f": {s.problem}")
        )
    for problem in self.problems:
      lines.append(f"problem: {problem}")
    if self.ok:
      lines.append(f"sound: {self.episodes} episode(s) in {len(self.shards)} shard(s)")
    else:
      bad = self.bad_shards
      what = [f"{len(bad)} bad shard(s)"] if bad else []
      what += [f"{len(self.problems)} dataset problem(s)"] if self.problems else []
      fix = "fetch the bad shards again (or rewrite the dataset)" if bad else "fix or fetch the files named"
      lines.append(f"NOT sound: {', '.join(what)}. Fix: {fix}, then verify again")
    return "\n".join(lines)


def verify_dataset(path: str | os.PathLike, *, data_dir: str | os.PathLike | None = None) -> VerifyReport:
  """Reads every record of every split of the dataset at `path` (or a TFDS name with data_dir), or every
  episode of a Minari dataset (its directory or its id in the local store)."""
  source = os.fspath(path)
  if _is_minari(source):
    return _verify_minari(source)
  try:
    opened = rlds_reader.open_source(path, data_dir=data_dir, split=None)
  except DatasetError as e:
    if _minari_id(source):
      return _verify_minari(source)
    return VerifyReport(source, (), (), (str(e),))
  problems: list[str] = []
  required = REQUIRED_STEP_FIELDS
  try:
    rlds_reader.check_features(opened, float_actions=True)
  except DatasetError as e:
    if _nested_observation(opened):  # e.g. rlu_dmlab's observation dict: checked by its own loader
      required = tuple(f for f in REQUIRED_STEP_FIELDS if f != "observation")
    else:
      problems.append(str(e))
  splits = tuple(sorted(opened.builder.info.splits.keys()))
  reports: list[ShardReport] = []
  for split in splits:
    info = opened.builder.info.splits[split]
    shards = rlds_reader.split_shards(opened, split)
    declared = int(info.num_examples)
    if declared != sum(s.num_records for s in shards):
      problems.append(
        f"dataset_info.json: split {split!r} has num_examples {declared} but its shard "
        f"lengths add up to {sum(s.num_records for s in shards)}"
      )
    split_opened = dataclasses.replace(opened, split=split)
    for shard in shards:
      reports.append(_verify_shard(split_opened, shard, required))
  declared = sum(int(opened.builder.info.splits[split].num_examples) for split in splits)
  meta_dir = Path(rlds_reader.dataset_path(opened))
  try:
    metadata = opened.metadata
    if "episodes" in metadata and int(metadata["episodes"]) != declared:
      problems.append(
        f"{meta_dir / METADATA_FILE}: says {int(metadata['episodes'])} episodes; dataset_info.json gives {declared}"
      )
  except (TypeError, ValueError) as e:
    problems.append(f"{meta_dir / METADATA_FILE}: 'episodes' is not a count ({e})")
  return VerifyReport(opened.name, splits, tuple(reports), tuple(problems))


def _is_minari(source: str) -> bool:
  """A Minari dataset directory (or its data/): metadata.json beside main_data, no dataset_info.json."""
  path = Path(os.path.expanduser(source))
  data = path / "data" if (path / "data").is_dir() else path
  return (data / "metadata.json").is_file() and not (path / "dataset_info.json").exists()


def _minari_id(source: str) -> bool:
  """An id in the local Minari store (False when minari is not installed)."""
  try:
    import minari  # lazy: the optional `minari` extra
  except ImportError:
    return False
  return source in set(minari.list_local_datasets())


def _verify_minari(source: str) -> VerifyReport:
  """Every episode of a Minari dataset through minari_loader's conversion and validate_episodes."""
  try:
    dataset = minari_loader.open_dataset(source)
    name = str(getattr(dataset.spec, "dataset_id", None) or source)
    num_actions, action_size = minari_loader.action_space_of(dataset, name)
  except DatasetError as e:
    return VerifyReport(source, (), (), (str(e),))
  indices = [int(i) for i in dataset.episode_indices]
  data_file = str(getattr(dataset.spec, "data_path", source))
  read, chunk, problem = 0, [], None
  metadata = {"num_actions": num_actions} if not action_size else {}
  try:
    for ep in dataset.iterate_episodes(episode_indices=indices):
      chunk.append(minari_loader.episode_steps(name, ep, action_size))
      if len(chunk) == _CHUNK:
        rlds_reader.validate_episodes(Episodes.concatenate(name, chunk, metadata=metadata), float_actions=True)
        read, chunk = read + len(chunk), []
    if chunk:
      rlds_reader.validate_episodes(Episodes.concatenate(name, chunk, metadata=metadata), float_actions=True)
      read += len(chunk)
  except DatasetError as e:
    problem = str(e)
  except Exception as e:  # noqa: BLE001 - h5py / minari read errors of damaged files
    problem = f"{name}: an episode cannot be read ({type(e).__name__}: {e}). Fix: recreate or fetch the dataset again"
  shard = ShardReport(data_file, "train", 0, len(indices), read, problem)
  return VerifyReport(name, ("train",), (shard,), ())


def _nested_observation(opened) -> bool:
  feature = opened.step_features["observation"] if "observation" in opened.step_features.keys() else None
  return feature is not None and hasattr(feature, "keys") and not hasattr(feature, "np_dtype")


def _verify_shard(opened, shard: Shard, required) -> ShardReport:
  records, problem = rlds_reader.probe_shard(shard)
  report = ShardReport(shard.path, shard.split, shard.first_episode, shard.num_records, records, problem)
  if problem is not None:
    return report
  try:
    _check_records(opened, shard, required)
  except DatasetError as e:
    return dataclasses.replace(report, problem=str(e))
  return report


def _check_records(opened, shard: Shard, required) -> None:
  """Decodes every record of one shard and runs `validate_episodes` on chunks of its episodes."""
  tf = rlds_reader.tf_module()
  tfds = rlds_reader.tfds_module()
  features = opened.builder.info.features
  decoders = {"steps": rlds_reader._whole_steps_decoder(tfds)({})}
  ds = tf.data.TFRecordDataset(shard.path).map(
    as_written(lambda record: features.deserialize_example(record, decoders=decoders)["steps"])
  )
  name = f"{opened.name}: shard {os.path.basename(shard.path)}"
  chunk: list[dict[str, Any]] = []
  position = shard.first_episode
  iterator = iter(tfds.as_numpy(ds))
  while True:
    try:
      steps = next(iterator)
    except StopIteration:
      break
    except (tf.errors.OpError, OSError) as e:
      raise DatasetError(f"episode {position + len(chunk)} cannot be decoded ({rlds_reader._first_line(e)})") from e
    chunk.append({"steps": steps})  # a dict observation stays a dict (validate_episodes checks its entries)
    if len(chunk) == _CHUNK:
      _validate(name, chunk, position, required)
      position += len(chunk)
      chunk = []
  if chunk:
    _validate(name, chunk, position, required)


def _validate(name: str, chunk, first: int, required) -> None:
  episodes = Episodes.concatenate(name, chunk, np.arange(first, first + len(chunk)))
  rlds_reader.validate_episodes(episodes, required, float_actions=True)
