"""RL Unplugged DeepMind Lab datasets (TFDS `rlu_dmlab_*`) as sequences for recurrent agents.

Names (as the TFDS builders define them, tensorflow_datasets/rl_unplugged/rlu_dmlab_*): one TFDS
dataset per level, one config per recorded run,
  rlu_dmlab_seekavoid_arena01/{training_0, training_1, training_2,
                               snapshot_0_eps_0.0, snapshot_1_eps_0.0, snapshot_0_eps_0.01,
                               snapshot_1_eps_0.01, snapshot_0_eps_0.25, snapshot_1_eps_0.25}
  rlu_dmlab_explore_object_rewards_few/training_{0,1,2}        (episodes of 1351 steps)
  rlu_dmlab_explore_object_rewards_many/training_{0,1,2}       (1801)
  rlu_dmlab_rooms_select_nonmatching_object/training_{0,1,2}   (181)
  rlu_dmlab_rooms_watermaze/training_{0,1,2}                   (1801)
seekavoid_arena_01 episodes have 301 steps. The paper's table 3 also lists an epsilon = 0.1 snapshot;
TFDS publishes only 0, 0.01 and 0.25. TFDS version 1.2.0 (RGB pixels; 1.1.0 stored BGR and is
flipped here; 1.0.0 lacks is_last and is refused).

Schema (per step): observation {pixels uint8 [72, 96, 3] (PNG), last_action int64, last_reward
float32}, action int64, reward float32, discount float32, is_first / is_last / is_terminal; per
episode: episode_id int64, episode_return float32. Actions index the 15-action R2D2 set
(rbve.environments.dmlab_env.ACTION_SET). Episodes end by time limit: is_terminal is False and discounts are
1, so every backup bootstraps from the final observation.

The loader opens `<data_dir>/<name>/<config>/<version>` directly when it exists (a local copy of
gs://rl_unplugged/tensorflow_datasets, or files written by `write_rlu_dmlab_schema`); `data_dir` may
itself be a gs:// path; otherwise it asks TFDS for the registered builder in data_dir. Pixels become
the sequences' observations; prev_action / prev_reward are the dataset's last_action / last_reward
(`previous_inputs='dataset'`, what the recording agent saw) or the shifted action / reward
(`'shift'`, zeros at s_0).
"""

from __future__ import annotations

import dataclasses
import os
import re
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

import numpy as np

from rbve.datasets import rlds_reader, sequences
from rbve.datasets.rlds_writer import write_rlds
from rbve.errors import ConfigError, DatasetError

PIXELS_SHAPE = (72, 96, 3)
NUM_ACTIONS = 15
TFDS_VERSION = "1.2.0"
TRAINING = tuple(f"training_{i}" for i in range(3))
SNAPSHOT_EPSILONS = (0.0, 0.01, 0.25)
SNAPSHOTS = tuple(f"snapshot_{i}_eps_{e}" for e in SNAPSHOT_EPSILONS for i in range(2))


@dataclasses.dataclass(frozen=True)
class Level:
  name: str  # the DeepMind Lab level
  tfds_name: str
  episode_length: int  # steps per episode (observations)
  datasets: tuple[str, ...]


LEVELS: dict[str, Level] = {
  lv.name: lv
  for lv in (
    Level("seekavoid_arena_01", "rlu_dmlab_seekavoid_arena01", 301, TRAINING + SNAPSHOTS),
    Level("explore_object_rewards_few", "rlu_dmlab_explore_object_rewards_few", 1351, TRAINING),
    Level("explore_object_rewards_many", "rlu_dmlab_explore_object_rewards_many", 1801, TRAINING),
    Level("rooms_select_nonmatching_object", "rlu_dmlab_rooms_select_nonmatching_object", 181, TRAINING),
    Level("rooms_watermaze", "rlu_dmlab_rooms_watermaze", 1801, TRAINING),
  )
}


def level(name: str) -> Level:
  """A level by its DeepMind Lab name, its TFDS name, or either without underscores' differences
  ('seekavoid_arena01', 'rlu_dmlab_seekavoid_arena01' and 'seekavoid_arena_01' are one level)."""
  key = re.sub(r"^rlu_dmlab_", "", str(name)).replace("_", "")
  for lv in LEVELS.values():
    if lv.name.replace("_", "") == key:
      return lv
  raise ConfigError(f"unknown DeepMind Lab level {name!r}: expected one of {', '.join(LEVELS)}")


def snapshot_dataset(index: int, epsilon: float) -> str:
  """The seekavoid snapshot config name, e.g. snapshot_dataset(0, 0.25) -> 'snapshot_0_eps_0.25'."""
  name = f"snapshot_{int(index)}_eps_{float(epsilon)}"
  if name not in SNAPSHOTS:
    raise ConfigError(
      f"no seekavoid snapshot dataset {name!r}: TFDS has snapshots 0 and 1 at epsilon "
      f"{', '.join(str(e) for e in SNAPSHOT_EPSILONS)} ({', '.join(SNAPSHOTS)})"
    )
  return name


def dataset_name(level_name: str, dataset: str | int = "training_0") -> str:
  """'rlu_dmlab_<level>/<config>'; an int dataset is a training run index (0 -> 'training_0')."""
  lv = level(level_name)
  config = f"training_{dataset}" if isinstance(dataset, int) else str(dataset)
  if config not in lv.datasets:
    raise ConfigError(f"{lv.tfds_name} has no dataset {config!r}; expected one of {', '.join(lv.datasets)}")
  return f"{lv.tfds_name}/{config}"


def split_source(source: str) -> tuple[Level, str]:
  """'rlu_dmlab_seekavoid_arena01/training_0' -> (Level, 'training_0')."""
  if "/" not in str(source):
    raise ConfigError(
      f"{source!r}: expected '<rlu_dmlab_level>/<dataset>', e.g. 'rlu_dmlab_seekavoid_arena01/training_0'"
    )
  name, config = str(source).split("/", 1)
  config = config.split(":")[0]
  lv = level(name)
  dataset_name(lv.name, config)  # validates the config
  return lv, config


def _version_key(v: str) -> tuple[int, ...]:
  return tuple(int(x) for x in v.split("."))


def locate(source: str, data_dir: str | os.PathLike | None = None) -> tuple[str, str]:
  """(what rlds_reader.open_source opens, its TFDS version or '') for an rlu_dmlab source."""
  lv, config = split_source(source)
  if data_dir is not None:
    root = os.fspath(data_dir)
    if "://" in root:
      return f"{root.rstrip('/')}/{lv.tfds_name}/{config}/{TFDS_VERSION}", TFDS_VERSION
    base = Path(root).expanduser() / lv.tfds_name / config
    versions = sorted(
      (p.parent.name for p in base.glob("*/dataset_info.json") if re.fullmatch(r"\d+\.\d+\.\d+", p.parent.name)),
      key=_version_key,
    )
    if versions:
      return str(base / versions[-1]), versions[-1]
  return f"{lv.tfds_name}/{config}", ""


# ---------------------------------------------------------------------------------------------- reading


def _check_schema(opened: rlds_reader.OpenedSource) -> None:
  steps = opened.step_features
  obs = steps["observation"] if "observation" in steps.keys() else None
  keys = sorted(obs.keys()) if obs is not None and hasattr(obs, "keys") else None
  if keys is None or not {"pixels", "last_action", "last_reward"} <= set(keys):
    raise DatasetError(
      f"{opened.name}: expected the rlu_dmlab step observation {{pixels, last_action, "
      f"last_reward}}, found {keys if keys is not None else obs}. Fix: pass an rlu_dmlab "
      "dataset (or files written by write_rlu_dmlab_schema)"
    )
  shape = tuple(getattr(obs["pixels"], "shape", ()))
  if shape != PIXELS_SHAPE:
    raise DatasetError(f"{opened.name}: observation/pixels has shape {shape}; expected {PIXELS_SHAPE}")
  missing = [k for k in ("action", "reward", "discount", "is_first", "is_last", "is_terminal") if k not in steps.keys()]
  if missing:
    raise DatasetError(
      f"{opened.name}: step field(s) {missing} missing; expected the rlu_dmlab schema (found {sorted(steps.keys())})"
    )


def _to_episode(ep: Mapping[str, Any], previous_inputs: str, bgr: bool) -> dict[str, Any]:
  """Flattens the observation dict: observation = pixels; last_* become prev_* ('dataset') or go."""
  steps = dict(ep["steps"])
  obs = steps.pop("observation")
  steps["observation"] = obs["pixels"][..., ::-1] if bgr else obs["pixels"]
  if previous_inputs == "dataset":
    steps["prev_action"] = np.asarray(obs["last_action"])
    steps["prev_reward"] = np.asarray(obs["last_reward"], np.float32)
  out = {k: v for k, v in ep.items() if k != "steps"}
  out["steps"] = steps
  return out


def iter_rlu_dmlab_episodes(
  source: str,
  *,
  data_dir: str | os.PathLike | None = None,
  split: str = "train",
  previous_inputs: str = "dataset",
  max_episodes: int | None = None,
  shuffle_files: bool = False,
  seed: int = 0,
) -> Iterator[dict[str, Any]]:
  """Flat episode dicts (observation = pixels) of an rlu_dmlab dataset, decoded one at a time."""
  if previous_inputs not in ("dataset", "shift"):
    raise ConfigError(
      f"previous_inputs={previous_inputs!r}: expected 'dataset' (last_action / last_reward "
      "as stored) or 'shift' (the previous step's action / reward)"
    )
  target, version = locate(source, data_dir)
  if version and _version_key(version) < (1, 1, 0):
    raise DatasetError(
      f"{target}: TFDS version {version} lacks is_last; expected {TFDS_VERSION}. Fix: "
      "prepare the current version (tfds.builder(name).download_and_prepare())"
    )
  opened = rlds_reader.open_source(target, data_dir=None if version else data_dir, split=split)
  _check_schema(opened)
  bgr = bool(version) and _version_key(version) < (1, 2, 0)
  selection = None
  if max_episodes is not None:
    selection = np.arange(min(int(max_episodes), opened.num_episodes))
  for _, ep in rlds_reader.iter_episodes(opened, selection=selection, shuffle_files=shuffle_files, seed=seed):
    yield _to_episode(ep, previous_inputs, bgr)


def load_rlu_dmlab(
  source: str,
  *,
  data_dir: str | os.PathLike | None = None,
  split: str = "train",
  sequence_length: int | None = None,
  burn_in: int = 0,
  period: int | None = None,
  n_step: int = sequences.DEFAULT_N_STEP,
  discount: float = sequences.DEFAULT_DISCOUNT,
  previous_inputs: str = "dataset",
  max_episodes: int | None = None,
) -> sequences.SequenceStore:
  """An rlu_dmlab dataset ('rlu_dmlab_<level>/<dataset>', see `dataset_name`) as a SequenceStore.

  Whole episodes (the paper's offline setting, table 6: "Full episode") are padded to the level's
  episode length; pass sequence_length / burn_in for R2D2-style chunks. max_episodes bounds memory
  (a seekavoid episode is 301 x 72 x 96 x 3 bytes = 6.2 MB of pixels); use `rlu_dmlab_iterator` to stream.
  """
  lv, _ = split_source(source)
  config = sequences.SequenceConfig(
    sequence_length, burn_in, period, lv.episode_length if sequence_length is None else None, n_step, discount
  )
  eps = list(
    iter_rlu_dmlab_episodes(
      source, data_dir=data_dir, split=split, previous_inputs=previous_inputs, max_episodes=max_episodes
    )
  )
  episodes = sequences.as_episodes(eps, f"{source} (data_dir={data_dir})")
  return sequences.SequenceStore.from_episodes(episodes, config, num_actions=NUM_ACTIONS)


def rlu_dmlab_iterator(
  source: str,
  batch_size: int,
  *,
  data_dir: str | os.PathLike | None = None,
  split: str = "train",
  sequence_length: int | None = None,
  burn_in: int = 0,
  period: int | None = None,
  n_step: int = sequences.DEFAULT_N_STEP,
  discount: float = sequences.DEFAULT_DISCOUNT,
  previous_inputs: str = "dataset",
  shuffle_buffer: int = 64,
  prefetch: int = 2,
  seed: int = 0,
  repeat: bool = True,
) -> Iterator[sequences.Sequences]:
  """Streams `Sequences` batches of an rlu_dmlab dataset (files reshuffled on every pass after the first)."""
  lv, _ = split_source(source)
  config = sequences.SequenceConfig(
    sequence_length, burn_in, period, lv.episode_length if sequence_length is None else None, n_step, discount
  )

  def episodes_of(epoch: int) -> Iterable[Mapping[str, Any]]:
    return iter_rlu_dmlab_episodes(
      source,
      data_dir=data_dir,
      split=split,
      previous_inputs=previous_inputs,
      shuffle_files=epoch > 0,
      seed=seed + epoch,
    )

  return sequences.sequence_iterator(
    episodes_of, batch_size, config=config, shuffle_buffer=shuffle_buffer, prefetch=prefetch, seed=seed, repeat=repeat
  )


# ---------------------------------------------------------------------------------------------- writing


def rlu_dmlab_features() -> dict[str, Any]:
  """The tfds features of the rlu_dmlab schema, as write_rlds takes them."""
  tfds = rlds_reader.tfds_module()
  observation = tfds.features.FeaturesDict(
    {
      "pixels": tfds.features.Image(shape=PIXELS_SHAPE, dtype=np.uint8, encoding_format="png"),
      "last_action": np.int64,
      "last_reward": np.float32,
    }
  )
  return dict(
    observation=observation,
    action=np.int64,
    reward=np.float32,
    discount=np.float32,
    episode_metadata={"episode_id": np.int64, "episode_return": np.float32},
  )


def write_rlu_dmlab_schema(
  data_dir: str | os.PathLike, source: str, episodes: Iterable[Mapping[str, Any]], *, overwrite: bool = False
) -> Path:
  """Writes episodes in the rlu_dmlab schema at <data_dir>/<name>/<config>/1.2.0 (with write_rlds).

  Each episode: {'steps': {'observation': {'pixels' [T+1, 72, 96, 3] uint8, 'last_action', 'last_reward'},
  'action', 'reward', 'discount', 'is_first', 'is_last', 'is_terminal'}, 'episode_id', 'episode_return'}.
  For tests and for converting other DeepMind Lab recordings into what `load_rlu_dmlab` reads.
  """

  lv, config = split_source(source)
  path = Path(data_dir) / lv.tfds_name / config / TFDS_VERSION
  metadata = {
    "task": lv.name,
    "dataset": config,
    "num_actions": NUM_ACTIONS,
    "schema": "rlu_dmlab (tensorflow_datasets.rl_unplugged.dmlab_dataset)",
  }
  return write_rlds(path, episodes, metadata=metadata, name=lv.tfds_name, overwrite=overwrite, **rlu_dmlab_features())


def synthetic_episode(num_steps: int, seed: int = 0, episode_id: int = 0) -> dict[str, Any]:
  """A random episode of the rlu_dmlab schema (num_steps steps, time-limit end), for tests and demos."""
  rng = np.random.default_rng(seed)
  t = int(num_steps)
  action = rng.integers(0, NUM_ACTIONS, size=t).astype(np.int64)
  reward = rng.choice([0.0, 0.0, 0.0, 1.0, -1.0], size=t).astype(np.float32)
  return {
    "steps": {
      "observation": {
        "pixels": rng.integers(0, 256, size=(t,) + PIXELS_SHAPE, dtype=np.uint8),
        "last_action": np.concatenate([[0], action[:-1]]).astype(np.int64),
        "last_reward": np.concatenate([[0.0], reward[:-1]]).astype(np.float32),
      },
      "action": action,
      "reward": reward,
      "discount": np.ones(t, np.float32),
      "is_first": np.arange(t) == 0,
      "is_last": np.arange(t) == t - 1,
      "is_terminal": np.zeros(t, bool),
    },
    "episode_id": np.int64(episode_id),
    "episode_return": np.float32(reward[:-1].sum()),
  }
