"""RL Unplugged Atari: the TFDS `rlu_atari`, `rlu_atari_checkpoints`, `rlu_atari_checkpoints_ordered` data.

The RLU-specific layer over the generic reader (rlds_reader), transforms and TransitionStore:
  * name resolution: a game and run give the TFDS name '<variant>/<Game>_run_<run>' (read with data_dir,
    a cloud path such as gs://... or a local directory), or the source is a TFDS directory;
  * the checkpoint variants keep one split per 1M-step checkpoint ('checkpoint_00', ...); `rlu_atari`
    keeps them all in 'train' with the episode field `checkpoint_id`;
  * 4-frame stacks of the single 84x84x1 frames, built within episodes (the first frame repeated at an
    episode start), n-step targets, frames kept uint8 and stored once (int32 indices per transition);
  * subsampling by a fraction of the episodes, of the transitions or of the checkpoints, or by an explicit
    list of checkpoints; the episodes below or above the mean episode return (figure 10's bins);
  * `stream_rlu_atari`: batches streamed from disk for data far larger than memory (a run is 50M
    transitions, about 356 GB in memory).

RAM of the in-memory path (`ram_bytes_per_transition`): about 7.1 GB per million transitions once loaded
(the 7,056-byte frame dominates; stacking adds only indices), about twice that while loading.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import Any, NamedTuple, Sequence

import numpy as np

from rbve.datasets import transforms
from rbve.datasets.iterators import StreamPart, stream_parts, stream_spec
from rbve.datasets.rlds_reader import (
  Episodes,
  _find_info_dir,
  check_features,
  iter_episodes,
  open_source,
  select_episodes,
  tfds_module,
  validate_episodes,
)
from rbve.datasets.store import TransitionStore
from rbve.environments import atari_envs
from rbve.errors import ConfigError, DatasetError

VARIANTS: tuple[str, ...] = ("rlu_atari", "rlu_atari_checkpoints", "rlu_atari_checkpoints_ordered")
CHECKPOINT_VARIANTS = VARIANTS[1:]
# Carnival, Gravitar and StarGunner have 49 checkpoints (TFDS atari_utils._SHORT_GAMES), the others 50.
_SHORT_GAMES = ("Carnival", "Gravitar", "StarGunner")
FRAME_SHAPE = (84, 84, 1)
SUBSAMPLE = ("episodes", "transitions", "checkpoints")
# Figure 10's split of a dataset by episode return: episodes below / above the dataset's mean return.
RETURN_BINS = ("below_mean", "above_mean")


def num_checkpoints(game: str) -> int:
  return 49 if atari_envs.canonical_game(game) in _SHORT_GAMES else 50


def config_name(game: str, run: int = 1) -> str:
  """'pong', 1 -> 'Pong_run_1'."""
  if int(run) != run or not 1 <= int(run) <= 5:
    raise ConfigError(f"RLU Atari run: expected 1..5, found {run!r}")
  return f"{atari_envs.canonical_game(game)}_run_{int(run)}"


def tfds_name(game: str, run: int = 1, variant: str = "rlu_atari", version: str | None = None) -> str:
  """'rlu_atari/Pong_run_1' (optionally ':<version>'), the TFDS name of one game and run."""
  _check_variant(variant)
  return f"{variant}/{config_name(game, run)}" + (f":{version}" if version else "")


def checkpoint_split(checkpoint: int) -> str:
  return f"checkpoint_{int(checkpoint):02d}"


def _check_variant(variant: str) -> None:
  if variant not in VARIANTS:
    raise ConfigError(f"RLU Atari dataset: expected one of {list(VARIANTS)}, found {variant!r}")


def parse_config(config: str) -> tuple[str, int]:
  """'Pong_run_1' -> ('Pong', 1)."""
  game, sep, run = config.rpartition("_run_")
  if not sep or not run.isdigit():
    raise ConfigError(f"RLU Atari config {config!r}: expected '<Game>_run_<1..5>' (e.g. Pong_run_1)")
  return atari_envs.canonical_game(game), int(run)


# ---------------------------------------------------------------------------------------------- sources


class RLUSource(NamedTuple):
  """A resolved RLU Atari source: what `rlds_reader.open_source` takes, and what it is."""

  source: str  # TFDS directory or TFDS name
  data_dir: str | None
  variant: str | None  # None when a directory's dataset_info names another dataset
  game: str | None
  run: int | None


def resolve_source(
  source: str | os.PathLike, *, run: int = 1, variant: str = "rlu_atari", data_dir: str | os.PathLike | None = None
) -> RLUSource:
  """Resolves a game name ('pong'), a TFDS name ('rlu_atari/Pong_run_1') or a TFDS directory.

  A game name with data_dir gives '<variant>/<Game>_run_<run>' read under data_dir. A directory is read
  as it is (a data_dir root holding one dataset, a config folder or the version folder all work).
  """
  text = os.fspath(source)
  ddir = None if data_dir is None else os.fspath(data_dir)
  if "://" in text or Path(text).expanduser().exists():
    return RLUSource(text, None, None, None, None)
  head, sep, config = text.partition("/")
  if sep:
    if head not in VARIANTS:
      raise ConfigError(
        f"{text!r}: expected '<variant>/<Game>_run_<run>' with a variant in "
        f"{list(VARIANTS)}, a game name or an existing directory"
      )
    game, run_ = parse_config(config.split(":")[0])
    return RLUSource(text, ddir, head, game, run_)
  _check_variant(variant)
  game = atari_envs.canonical_game(text)
  return RLUSource(tfds_name(game, run, variant), ddir, variant, game, int(run))


def _open(src: RLUSource, split: str):

  return open_source(src.source, data_dir=src.data_dir, split=split)


def _split_names(src: RLUSource) -> list[str]:
  """Split names of a source, when it has no 'train' split (a checkpoint variant)."""

  tfds = tfds_module()
  text = src.source
  try:
    if "://" in text:
      builder = tfds.builder_from_directory(text)
    elif Path(text).expanduser().exists():
      builder = tfds.builder_from_directory(str(_find_info_dir(Path(text).expanduser())))
    else:
      builder = tfds.builder(text, data_dir=src.data_dir)
  except DatasetError:
    raise
  except Exception as e:  # noqa: BLE001 - any tfds/gfile failure reading the metadata becomes one error
    raise DatasetError(
      f"{text}: its dataset_info.json cannot be read ({type(e).__name__}: "
      f"{str(e).splitlines()[0] if str(e) else ''}). Fix: fetch the dataset's metadata "
      f"files again, then run `rbve dataset verify {text}`"
    ) from e
  return sorted(builder.info.splits.keys())


def _describe(src: RLUSource):
  """(variant, game, split names, an opened split) of a source, from its dataset_info."""

  try:
    opened = open_source(src.source, data_dir=src.data_dir, split="train")
  except DatasetError as e:
    if "has no split" not in str(e):
      raise
    splits = _split_names(src)
    opened = open_source(src.source, data_dir=src.data_dir, split=splits[0])
  info = opened.builder.info
  variant = src.variant or (info.name if info.name in VARIANTS else None)
  game = src.game
  if game is None:
    try:
      game = parse_config(info.config_name or "")[0]
    except ConfigError:
      game = opened.metadata.get("game")
  return variant, game, sorted(info.splits.keys()), opened


# ------------------------------------------------------------------------------------------- selection


def select_checkpoints(
  available: Sequence[int], *, fraction: float = 1.0, checkpoints: Sequence[int] | None = None, seed: int = 0
) -> list[int]:
  """Explicit `checkpoints` (checked against `available`), else a seeded uniform round(fraction * C)."""
  available = sorted(int(c) for c in available)
  if checkpoints is not None:
    missing = sorted(set(int(c) for c in checkpoints) - set(available))
    if missing:
      raise DatasetError(f"checkpoints {missing} are not in the dataset; it holds checkpoints {available}")
    return sorted(set(int(c) for c in checkpoints))
  if not 0.0 < fraction <= 1.0:
    raise ConfigError(f"fraction={fraction}: expected 0 < fraction <= 1 (a percentage p is fraction p/100)")
  if fraction >= 1.0:
    return available
  k = max(1, int(round(fraction * len(available))))
  rng = np.random.default_rng(np.random.SeedSequence([int(seed), 31]))
  return sorted(available[i] for i in rng.choice(len(available), size=k, replace=False))


@dataclasses.dataclass(frozen=True)
class Plan:
  """What to read: per split, the episode positions to keep (None: all), and the global id offsets."""

  source: RLUSource
  variant: str | None
  game: str | None
  splits: tuple[str, ...]
  selections: tuple[np.ndarray | None, ...]
  id_offsets: tuple[int, ...]  # episode id = offset of its split + position in the split
  checkpoints: tuple[int, ...] | None
  fraction: float  # what remains for the generic transforms (transitions / single-split episodes)
  subsample: str
  return_bin: str | None = None
  mean_return: float | None = None  # the mean episode return the bin was cut at


# What to do when an episode field the selection reads is missing.
_FIELD_FIXES = {"checkpoint_id": "subsample by episodes instead", "episode_return": "pass return_bin=None"}


def _episode_fields(opened, fields: Sequence[str]) -> dict[str, np.ndarray]:
  """The given episode fields of every episode of a split, in position order: one pass over the split
  that decodes one scalar step field and no frames."""

  for field in fields:
    if field not in opened.builder.info.features:
      raise DatasetError(
        f"{opened.name}: has no episode field {field!r}; expected the RLU schema "
        f"(episode_id, episode_return, checkpoint_id). Fix: {_FIELD_FIXES[field]}"
      )
  out = {field: np.zeros(opened.num_episodes, np.float64) for field in fields}
  for index, ep in iter_episodes(opened, step_fields=("is_last",), episode_fields=tuple(fields)):
    for field in fields:
      out[field][index] = float(ep[field])
  return out


def return_bin_selection(
  returns: Sequence[np.ndarray], pools: Sequence[np.ndarray], which: str
) -> tuple[list[np.ndarray], float]:
  """The positions of `pools` (per split) whose episode return is below / above the mean return of all
  of them: figure 10's two bins ('below_mean': R < mean, 'above_mean': R > mean; an episode exactly at
  the mean is in neither). Returns (selections, mean)."""
  if which not in RETURN_BINS:
    raise ConfigError(f"return_bin={which!r}: expected one of {list(RETURN_BINS)} or None")
  kept = [np.asarray(r)[p] for r, p in zip(returns, pools)]
  if not sum(len(k) for k in kept):
    raise DatasetError("the selection holds no episodes to split by return; expected at least one")
  mean = float(np.mean(np.concatenate(kept)))
  side = np.less if which == "below_mean" else np.greater
  return [np.asarray(p)[side(k, mean)] for p, k in zip(pools, kept)], mean


def plan(
  source: str | os.PathLike,
  *,
  run: int = 1,
  variant: str = "rlu_atari",
  data_dir: str | os.PathLike | None = None,
  fraction: float = 1.0,
  subsample: str = "episodes",
  checkpoints: Sequence[int] | None = None,
  seed: int = 0,
  split: str | None = None,
  return_bin: str | None = None,
) -> Plan:
  """Resolves the source and decides which splits and episodes are read: checkpoints, then the
  return bin (cut at the mean return of the episodes the checkpoints keep), then a fraction."""

  if subsample not in SUBSAMPLE:
    raise ConfigError(f"subsample={subsample!r}: expected one of {list(SUBSAMPLE)}")
  if not 0.0 < fraction <= 1.0:
    raise ConfigError(f"fraction={fraction}: expected 0 < fraction <= 1 (a percentage p is fraction p/100)")
  if return_bin is not None and return_bin not in RETURN_BINS:
    raise ConfigError(f"return_bin={return_bin!r}: expected one of {list(RETURN_BINS)} or None")
  src = resolve_source(source, run=run, variant=variant, data_dir=data_dir)
  variant_, game, all_splits, first = _describe(src)
  by_checkpoint = subsample == "checkpoints" or checkpoints is not None
  ckpt_splits = sorted(s for s in all_splits if s.startswith("checkpoint_"))
  if split is not None:
    splits = [split]
  elif ckpt_splits and "train" not in all_splits:
    splits = ckpt_splits
  else:
    splits = ["train"]
  infos = first.builder.info.splits
  try:
    sizes = {s: int(infos[s].num_examples) for s in splits}  # also 'train[:10%]'-style slices
  except (KeyError, ValueError):
    raise DatasetError(
      f"{first.name}: has no split {split!r}; found splits {sorted(infos.keys())}. "
      f"Fix: pass split= one of those, or none"
    ) from None
  counts = [sizes[s] for s in splits]
  offsets = tuple(int(x) for x in np.concatenate([[0], np.cumsum(counts)])[:-1])
  chosen: list[int] | None = None
  selections: list[np.ndarray | None] = [None] * len(splits)
  cfrac = fraction if subsample == "checkpoints" else 1.0
  by_split = by_checkpoint and all(s.startswith("checkpoint_") for s in splits)
  if by_split:  # a checkpoint variant: a checkpoint is a split, chosen without reading
    available = [int(s.split("_")[1]) for s in splits]
    chosen = select_checkpoints(available, fraction=cfrac, checkpoints=checkpoints, seed=seed)
    keep = [i for i, s in enumerate(splits) if int(s.split("_")[1]) in chosen]
    splits = [splits[i] for i in keep]
    offsets = tuple(offsets[i] for i in keep)
    selections = [None] * len(splits)
  # the episode fields the rest of the selection needs, read in one pass per split
  needed = (["checkpoint_id"] if by_checkpoint and not by_split else []) + (
    ["episode_return"] if return_bin is not None else []
  )
  fields = [_episode_fields(first if first.split == s else _open(src, s), needed) if needed else {} for s in splits]
  if by_checkpoint and not by_split:
    ids = [f["checkpoint_id"].astype(np.int64) for f in fields]
    available = sorted(set(np.concatenate(ids).tolist()))
    chosen = select_checkpoints(available, fraction=cfrac, checkpoints=checkpoints, seed=seed)
    selections = [np.flatnonzero(np.isin(i, chosen)) for i in ids]
  mean_return = None
  if return_bin is not None:
    pools = [np.arange(sizes[s]) if sel is None else sel for s, sel in zip(splits, selections)]
    selections, mean_return = return_bin_selection([f["episode_return"] for f in fields], pools, return_bin)
  remaining = 1.0 if subsample == "checkpoints" else fraction
  if subsample == "episodes" and remaining < 1.0:
    # a seeded fraction of the episodes of each split (of those kept by a checkpoint choice)
    new = []
    for i, s in enumerate(splits):
      pool = np.arange(sizes[s]) if selections[i] is None else selections[i]
      pick = select_episodes(len(pool), remaining, seed + i)
      new.append(pool if pick is None else pool[pick])
    selections = new
    remaining = 1.0
  return Plan(
    src,
    variant_,
    game,
    tuple(splits),
    tuple(selections),
    offsets,
    None if chosen is None else tuple(chosen),
    remaining,
    "transitions" if subsample == "transitions" else "episodes",
    return_bin,
    mean_return,
  )


# -------------------------------------------------------------------------------------------- in memory


def read_rlu_episodes(p: Plan):
  """The planned episodes as one rlds_reader.Episodes (ids unique across splits)."""

  eps, ids, metadata, name = [], [], {}, p.source.source
  for split, selection, offset in zip(p.splits, p.selections, p.id_offsets):
    opened = _open(p.source, split)
    check_features(opened)
    metadata = metadata or opened.metadata
    name = opened.name
    for index, ep in iter_episodes(opened, selection=selection):
      eps.append(ep)
      ids.append(offset + index)
  if not eps:
    raise DatasetError(
      f"{name}: the selection (splits {list(p.splits)}, checkpoints {p.checkpoints}) "
      f"holds no episodes; expected at least one. Fix: pass a larger fraction or other "
      f"checkpoints"
    )
  episodes = Episodes.concatenate(name, eps, ids, metadata)
  validate_episodes(episodes)
  return episodes


def _num_actions(p: Plan, metadata: dict) -> int | None:
  if "num_actions" in metadata:
    return int(metadata["num_actions"])
  if p.game is not None:  # RLU data indexes the game's minimal action set (Dopamine)
    return atari_envs.num_actions(p.game, "minimal")
  return None


def load_rlu_atari(
  source: str | os.PathLike,
  *,
  run: int = 1,
  variant: str = "rlu_atari",
  data_dir: str | os.PathLike | None = None,
  discount: float = 0.99,
  n_step: int = 1,
  frame_stack: int = 4,
  fraction: float = 1.0,
  subsample: str = "episodes",
  checkpoints: Sequence[int] | None = None,
  seed: int = 0,
  split: str | None = None,
  return_bin: str | None = None,
):
  """An RLU Atari game/run (or directory) as a TransitionStore (uint8 frames stored once).

  Args:
    source: game name ('pong', 'MsPacman'), TFDS name ('rlu_atari_checkpoints/Pong_run_2') or directory.
    run, variant, data_dir: which TFDS dataset a game name means and where its files are
      (e.g. data_dir='gs://rl_unplugged/tensorflow_datasets', or a local directory).
    discount, n_step, frame_stack: see rbve.datasets.transforms (frame_stack 4: [84, 84, 4] observations).
    fraction, subsample: keep a seeded fraction of the 'episodes', 'transitions' or 'checkpoints'.
    checkpoints: read only these checkpoint ids (splits of the checkpoint variants, or the
      `checkpoint_id` field of rlu_atari); combines with a fraction of episodes or transitions.
    split: one split to read (default: 'train', or every checkpoint split of the checkpoint variants).
    return_bin: 'below_mean' / 'above_mean': only the episodes whose return (the `episode_return`
      field, clipped rewards) is below / above the mean over the episodes the checkpoints keep
      (figure 10); applied before `fraction`.

  Returns:
    rbve.datasets.TransitionStore; `len(store)` transitions, `ram_bytes_per_transition()` each.
  """

  p = plan(
    source,
    run=run,
    variant=variant,
    data_dir=data_dir,
    fraction=fraction,
    subsample=subsample,
    checkpoints=checkpoints,
    seed=seed,
    split=split,
    return_bin=return_bin,
  )
  episodes = read_rlu_episodes(p)
  settings = transforms.TransitionSettings(discount, n_step, frame_stack, p.fraction, p.subsample, seed)
  store = TransitionStore.from_episodes(episodes, settings, num_actions=_num_actions(p, episodes.metadata))
  if len(store) == 0:
    raise DatasetError(
      f"{episodes.source}: the selection has no transitions; expected at least one. Fix: pass a larger fraction"
    )
  store.options.update(
    variant=p.variant,
    game=p.game,
    splits=list(p.splits),
    checkpoints=None if p.checkpoints is None else list(p.checkpoints),
    requested_fraction=fraction,
    requested_subsample=subsample,
    return_bin=p.return_bin,
    mean_return=p.mean_return,
  )
  return store


# -------------------------------------------------------------------------------------------- streaming


def stream_rlu_atari(
  source: str | os.PathLike,
  batch_size: int,
  *,
  run: int = 1,
  variant: str = "rlu_atari",
  data_dir: str | os.PathLike | None = None,
  discount: float = 0.99,
  n_step: int = 1,
  frame_stack: int = 4,
  fraction: float = 1.0,
  subsample: str = "episodes",
  checkpoints: Sequence[int] | None = None,
  seed: int = 0,
  split: str | None = None,
  shuffle_buffer: int = 20_000,
  prefetch: int = 4,
  repeat: bool = True,
  drop_remainder: bool = True,
  return_bin: str | None = None,
):
  """Batches of Transitions streamed from disk (same structure and dtypes as DeviceStore.sample).

  Same selection as `load_rlu_atari`; several checkpoint splits are read as one seeded mixture of their
  episodes (`iterators.stream_parts`), and the stream's position can be saved and restored
  (`save_state` / `restore_state`) as for one split. Memory holds the shuffle buffer of stacked
  transitions (shuffle_buffer x 56,448 bytes for the uint8 84x84x4 observation and next observation:
  1.1 GB at the default 20,000) and a few decoded episodes.
  One pass (repeat=False, drop_remainder=False) yields the transitions of `load_rlu_atari` in another order.
  """

  transforms.check_options(discount, n_step, frame_stack, fraction, "episodes")
  if batch_size < 1:
    raise ConfigError(f"batch_size={batch_size}: expected >= 1")
  p = plan(
    source,
    run=run,
    variant=variant,
    data_dir=data_dir,
    fraction=fraction,
    subsample=subsample,
    checkpoints=checkpoints,
    seed=seed,
    split=split,
    return_bin=return_bin,
  )
  parts = [
    StreamPart(_open(p.source, s), selection, offset)
    for s, selection, offset in zip(p.splits, p.selections, p.id_offsets)
  ]
  if all(part.selection is not None and not len(part.selection) for part in parts):
    raise DatasetError(
      f"{parts[0].opened.name}: the selection (splits {list(p.splits)}, checkpoints "
      f"{p.checkpoints}) holds no episodes; expected at least one. Fix: pass a larger "
      f"fraction or other checkpoints"
    )
  return stream_parts(
    parts,
    batch_size,
    shuffle_buffer=shuffle_buffer,
    prefetch=prefetch,
    seed=seed,
    repeat=repeat,
    drop_remainder=drop_remainder,
    settings=transforms.TransitionSettings(discount, n_step, frame_stack, p.fraction, p.subsample, seed),
  )


def observation_spec(
  source: str | os.PathLike,
  *,
  run: int = 1,
  variant: str = "rlu_atari",
  data_dir: str | os.PathLike | None = None,
  split: str | None = None,
  frame_stack: int = 4,
  **unused: Any,
):
  """The observation spec of `stream_rlu_atari` with these arguments, from the dataset's features
  alone (no episode is read; the selection arguments in `unused` do not change it)."""

  src = resolve_source(source, run=run, variant=variant, data_dir=data_dir)
  first = _describe(src)[3]
  return stream_spec(first if split is None else _open(src, split), frame_stack)


def ram_bytes_per_transition(
  frame_stack: int = 4,
  *,
  mean_episode_length: float = math.inf,
  frame_shape: tuple[int, ...] = FRAME_SHAPE,
  loading: bool = False,
) -> float:
  """Host RAM per transition of the in-memory path (`load_rlu_atari` -> TransitionStore).

    frames          prod(frame_shape) uint8 bytes per step; (L + 1) / L steps per transition (the final
                    observation of each episode of L transitions)
    indices         obs_index + next_obs_index: 2 * frame_stack * 4 bytes (int32)
    scalars         action, reward, discount, next_action, return_to_go, episode_return,
                    episode_index, step_index: 8 * 4 bytes; next_action_valid: 1 byte

  With `loading`, the peak while reading: the decoded episodes and their concatenation (2 x frames) plus
  the per-step fields read (action int64, reward, discount, 3 bools: 19 bytes) and the int64/float64
  temporaries of the transforms (2 * frame_stack * 8 + 6 * 8 bytes).
  DeviceStore (GPU memory) holds frames, indices, 6 of the scalars and the flag: frames + 8 * frame_stack + 25
  bytes.
  """
  frame = float(np.prod(frame_shape))
  per_step = 1.0 + (1.0 / mean_episode_length if mean_episode_length != math.inf else 0.0)
  steady = frame * per_step + 2 * frame_stack * 4 + 8 * 4 + 1
  if not loading:
    return steady
  return steady + frame * per_step + 19 * per_step + 2 * frame_stack * 8 + 6 * 8


def ram_gb_per_million(frame_stack: int = 4, **kwargs: Any) -> float:
  """ram_bytes_per_transition x 1e6 / 1e9 (about 7.1 with the defaults)."""
  return ram_bytes_per_transition(frame_stack, **kwargs) * 1e6 / 1e9
