"""Batch sources: a device-resident store sampled inside jit, and a streaming tf.data iterator.

Both yield `Transitions` with the same structure and dtypes: observation (stored dtype, frames stacked
on the last axis), action/next_action int32, reward/discount/return_to_go/episode_return float32,
next_action_valid bool.
"""

from __future__ import annotations

import functools
import json
import mmap
import os
import re
import zipfile
from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np

from rbve.datasets import transforms
from rbve.datasets.rlds_reader import (
  Episodes,
  check_features,
  episode_dataset,
  open_source,
  read_failure,
  select_episodes,
  tf_module,
  validate_episodes,
)
from rbve.datasets.store import ObservationSpec, TransitionStore, canonical_dtype, stack_frames, stacked_shape
from rbve.datasets.tensorflow_import import as_written
from rbve.errors import CheckpointError, ConfigError, DatasetError, RbveError
from rbve.types import Transitions, transition_dtypes


class DeviceStore(NamedTuple):
  """A TransitionStore as a pytree of jax arrays; `sample` is pure, jit- and vmap-safe.

  Pass the store as an argument of the jitted function (not a closure constant) so its arrays are not
  baked into the compiled program.
  """

  frames: Any  # [F, *frame_shape]
  obs_index: Any  # int32 [T, k]
  next_obs_index: Any  # int32 [T, k]
  action: Any
  reward: Any
  discount: Any
  next_action: Any
  return_to_go: Any
  episode_return: Any
  next_action_valid: Any

  @property
  def size(self) -> int:
    return int(self.action.shape[0])

  def __len__(self) -> int:  # number of transitions, as for Transitions
    return self.size

  @property
  def observation_spec(self) -> ObservationSpec:
    return ObservationSpec(
      stacked_shape(tuple(self.frames.shape[1:]), int(self.obs_index.shape[1])), np.dtype(self.frames.dtype)
    )

  def gather(self, index) -> Transitions:
    """Transitions at `index` [B]; frames stacked by a gather inside the traced computation."""
    import jax.numpy as jnp

    return Transitions(
      observation=stack_frames(jnp.take(self.frames, self.obs_index[index], axis=0), jnp),
      action=self.action[index],
      reward=self.reward[index],
      discount=self.discount[index],
      next_observation=stack_frames(jnp.take(self.frames, self.next_obs_index[index], axis=0), jnp),
      next_action=self.next_action[index],
      return_to_go=self.return_to_go[index],
      episode_return=self.episode_return[index],
      next_action_valid=self.next_action_valid[index],
    )

  def sample(self, key, batch_size: int) -> Transitions:
    """`batch_size` transitions drawn uniformly with replacement; the same key gives the same batch."""
    import jax

    index = jax.random.randint(key, (batch_size,), 0, self.size)
    return self.gather(index)


# typing.NamedTuple's _make checks len() against the field count; keep _replace working with __len__.
DeviceStore._make = classmethod(lambda cls, items: tuple.__new__(cls, items))  # type: ignore[assignment]


def device_store(store: TransitionStore, device: Any = None) -> DeviceStore:
  """Copies a TransitionStore's batch fields to `device` (default: JAX's first device)."""
  import jax

  host = DeviceStore(
    store.frames,
    store.obs_index,
    store.next_obs_index,
    store.action,
    store.reward,
    store.discount,
    store.next_action,
    store.return_to_go,
    store.episode_return,
    store.next_action_valid,
  )
  return jax.device_put(host, device)


# --------------------------------------------------------------------------------------------- streaming


_FIELDS = Transitions._fields
_EMPTY_CHUNK_LIMIT = 10_000  # a repeated stream that never yields a transition is an error, not a hang
_ERROR_KEYS = re.compile(rb"error_message|status_msg")
_STREAM_STEPS = ("observation", "action", "reward", "discount", "is_last", "is_terminal")


def chunk_transitions(
  source: str,
  steps: dict[str, np.ndarray],
  offsets: np.ndarray,
  episode_ids: np.ndarray,
  settings: transforms.TransitionSettings,
  *,
  metadata: dict | None = None,
) -> Transitions:
  """Transitions of a chunk of whole episodes, through the in-memory path's validation, transforms, gather."""
  episodes = Episodes(source, dict(steps), offsets, {}, episode_ids, dict(metadata or {}))
  validate_episodes(episodes)
  store = TransitionStore.from_episodes(episodes, settings, num_actions=0)
  return store.materialize()


class ShuffleBufferIterator:
  """Batches drawn from a shuffle buffer filled with chunks of transitions (numpy, vectorised per batch).

  The buffer holds up to `capacity` transitions; each batch takes `batch_size` distinct random slots and
  refills them with the next transitions of the stream (the random-replacement buffer of
  tf.data.Dataset.shuffle, done one batch at a time: tf.data's per-element unbatch/shuffle/batch cost
  about 10 us per transition here, more than reading and transforming it). When a finite stream ends,
  the rest of the buffer comes out in random order. Seeded: same seed and stream, same batches.

  `chunks` is a tf.data.Dataset of chunk dicts (its iterator can be checkpointed: `save_state` /
  `restore_state` make a resumed stream continue exactly where it stopped) or any iterator of dicts
  of numpy arrays.
  """

  def __init__(
    self,
    chunks,
    errors: list,
    spec: ObservationSpec,
    batch_size: int,
    capacity: int,
    seed: int,
    drop_remainder: bool,
    name: str = "stream",
    sources: Sequence[Any] = (),
    chunking: "Chunking | None" = None,
  ):
    tf = tf_module()
    self._chunking = chunking
    self._sources = list(sources)  # the OpenedSources read, to name the shard of a storage fault
    self._tf_iterator = iter(chunks) if isinstance(chunks, tf.data.Dataset) else None
    self._chunks = self._tf_iterator if self._tf_iterator is not None else chunks
    self._name = name
    self._empty_chunks = 0
    self._errors = errors
    self.observation_spec = spec
    self._batch = int(batch_size)
    self._capacity = max(int(capacity), self._batch)
    self._rng = np.random.default_rng(seed)
    self._drop = drop_remainder
    self._buffer: dict[str, np.ndarray] | None = None
    self._size = 0
    self._pending: list[dict[str, np.ndarray]] = []
    self._pending_rows = 0
    self._exhausted = False

  def __iter__(self) -> "ShuffleBufferIterator":
    return self

  def _pull(self) -> bool:
    tf = tf_module()
    try:
      chunk = next(self._chunks)
      if self._tf_iterator is not None:
        chunk = {f: v.numpy() for f, v in chunk.items()}
    except StopIteration:
      self._exhausted = True
      return False
    except (tf.errors.OpError, OSError) as e:
      if self._errors:
        raise self._errors[0] from None
      if self._sources:
        raise read_failure(self._sources, e) from e
      raise DatasetError(
        f"{self._name}: reading failed ({type(e).__name__}: {str(e).splitlines()[0]}). "
        "Fix: check the dataset with `rbve dataset verify PATH`"
      ) from e
    if self._errors:  # a bad episode of this chunk or of one transformed beside it (stream_parts' transform)
      raise self._errors[0]
    rows = len(chunk["action"])
    if rows:
      self._pending.append(chunk)
      self._pending_rows += rows
      self._empty_chunks = 0
    else:
      self._empty_chunks += 1
      if self._empty_chunks >= _EMPTY_CHUNK_LIMIT and not self._size:
        raise DatasetError(
          f"{self._name}: {self._empty_chunks} chunks of episodes in a row gave no "
          f"transitions (one-step episodes, or a tiny fraction); expected transitions. "
          f"Fix: check the dataset (rbve dataset stats) or raise fraction"
        )
    return True

  def _take(self, n: int) -> dict[str, np.ndarray] | None:
    """Up to n next transitions of the stream (None if it has ended)."""
    while self._pending_rows < n and not self._exhausted:
      self._pull()
    if not self._pending_rows:
      return None
    parts, got = [], 0
    while self._pending and got < n:
      chunk = self._pending[0]
      rows = len(chunk["action"])
      k = min(rows, n - got)
      parts.append({f: v[:k] for f, v in chunk.items()})
      if k == rows:
        self._pending.pop(0)
      else:
        self._pending[0] = {f: v[k:] for f, v in chunk.items()}
      got += k
    self._pending_rows -= got
    if len(parts) == 1:
      return parts[0]
    return {f: np.concatenate([p[f] for p in parts]) for f in parts[0]}

  def _fill(self) -> None:
    new = self._take(self._capacity - self._size)
    if new is None:
      return
    if self._buffer is None:
      self._buffer = {f: np.empty((self._capacity,) + v.shape[1:], v.dtype) for f, v in new.items()}
    n = len(new["action"])
    for f, v in new.items():
      self._buffer[f][self._size : self._size + n] = v
    self._size += n

  def __next__(self) -> Transitions:
    if self._size < self._capacity and not self._exhausted:
      self._fill()
    size = self._size
    b = min(self._batch, size)
    if b == 0 or (self._drop and b < self._batch):
      raise StopIteration
    slots = self._rng.choice(size, b, replace=False)
    out = {f: v[slots] for f, v in self._buffer.items()}
    new = None if self._exhausted and not self._pending_rows else self._take(b)
    m = 0 if new is None else len(new["action"])
    if m:
      for f, v in new.items():
        self._buffer[f][slots[:m]] = v
    if m < b:  # the stream ended: close the holes with the buffer's last transitions
      holes = slots[m:]
      remaining = size - (b - m)
      tail = np.arange(remaining, size)
      movers = tail[~np.isin(tail, holes)]
      targets = np.sort(holes[holes < remaining])
      for v in self._buffer.values():
        v[targets] = v[movers]
      self._size = remaining
    return Transitions(**out)

  # -- checkpointing ------------------------------------------------------------------------------

  def save_state(self, directory: str | os.PathLike) -> None:
    """Writes the stream's position into `directory` (created): the tf.data iterator's checkpoint,
    the shuffle buffer's transitions and the chunks read ahead (`buffer.npz`), the random generator
    (`state.json`). The buffer dominates: capacity x one stacked transition."""
    if self._tf_iterator is None:
      raise ConfigError(
        f"{self._name}: this stream reads a plain iterator, whose position cannot be "
        "saved; build it from a tf.data.Dataset (streaming_iterator does)"
      )
    tf = tf_module()
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tf.train.Checkpoint(iterator=self._tf_iterator).write(str(directory / "tf_data"))
    if _holds_read_error(directory):
      self._raise_pending_error()
    arrays = {}
    if self._buffer is not None:
      arrays.update({f"buffer/{f}": v[: self._size] for f, v in self._buffer.items()})
    if self._pending:
      arrays.update({f"pending/{f}": np.concatenate([c[f] for c in self._pending]) for f in self._pending[0]})
    np.savez(directory / "buffer.npz", **arrays)
    state = {
      "size": self._size,
      "pending_rows": self._pending_rows,
      "exhausted": self._exhausted,
      "empty_chunks": self._empty_chunks,
      "capacity": self._capacity,
      "batch_size": self._batch,
      "rng": self._rng.bit_generator.state,
    }
    if self._chunking is not None:
      state["episodes_per_chunk"] = self._chunking.episodes
    (directory / "state.json").write_text(json.dumps(state))

  def _raise_pending_error(self) -> None:
    """Reads on until the read error that tf.data already met (and buffered ahead) is raised."""
    for _ in range(_EMPTY_CHUNK_LIMIT):
      if not self._pull():
        break
    raise DatasetError(
      f"{self._name}: the stream met a read error that did not surface; its position "
      "is not saved. Fix: check the dataset with `rbve dataset verify PATH`"
    )

  def restore_state(self, directory: str | os.PathLike) -> None:
    """Continues from a `save_state` of a stream built with the same arguments."""
    tf = tf_module()
    directory = Path(directory)
    try:
      state = json.loads((directory / "state.json").read_text())
    except (OSError, ValueError) as e:
      raise DatasetError(
        f"{directory}: no readable stream state ({e}). Fix: delete the checkpoint or start the run in a new workdir"
      ) from None
    if (state["capacity"], state["batch_size"]) != (self._capacity, self._batch):
      raise ConfigError(
        f"{directory}: saved with shuffle buffer {state['capacity']} and batch "
        f"{state['batch_size']}, this stream has {self._capacity} and {self._batch}: "
        "resume with the same settings"
      )
    self._chunk_as_saved(directory, state)
    try:
      tf.train.Checkpoint(iterator=self._tf_iterator).read(str(directory / "tf_data")).assert_consumed()
      with np.load(directory / "buffer.npz", allow_pickle=False) as data:
        saved = {k: data[k] for k in data.files}
    except (tf.errors.OpError, OSError, ValueError, AssertionError, zipfile.BadZipFile) as e:
      raise CheckpointError(
        f"{directory}: the stream's saved position cannot be read "
        f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}). Fix: "
        "delete this checkpoint (the run resumes from the one before) or start the "
        "run in a new workdir"
      ) from e
    buffer = {k.split("/", 1)[1]: v for k, v in saved.items() if k.startswith("buffer/")}
    pending = {k.split("/", 1)[1]: v for k, v in saved.items() if k.startswith("pending/")}
    self._buffer = None
    if buffer:
      self._buffer = {f: np.empty((self._capacity,) + v.shape[1:], v.dtype) for f, v in buffer.items()}
      for f, v in buffer.items():
        self._buffer[f][: len(v)] = v
    self._size = int(state["size"])
    self._pending = [pending] if pending else []
    self._pending_rows = int(state["pending_rows"])
    self._exhausted = bool(state["exhausted"])
    self._empty_chunks = int(state["empty_chunks"])
    self._rng.bit_generator.state = state["rng"]

  def _chunk_as_saved(self, directory: Path, state: dict) -> None:
    """Rebuilds the tf.data pipeline with the episodes per chunk the position was saved with (TensorFlow
    cannot restore an iterator into a pipeline batched otherwise; it crashes the process). Batches do
    not depend on the chunk size (decision 0127), so the stream continues exactly either way."""
    if self._chunking is None:
      return
    saved = int(state.get("episodes_per_chunk", self._chunking.unrecorded))
    if saved != self._chunking.episodes:
      self._chunking = self._chunking._replace(episodes=saved)
      self._tf_iterator = iter(self._chunking.build(saved))
      self._chunks = self._tf_iterator


class Chunking(NamedTuple):
  """How a stream's tf.data pipeline batches whole episodes: `episodes` per chunk, `unrecorded` for a
  saved position that does not say (written before decision 0127), `build(k)` the pipeline for k."""

  episodes: int
  unrecorded: int
  build: Callable[[int], Any]


def _holds_read_error(directory: Path) -> bool:
  """Whether a tf.data iterator checkpoint in `directory` holds an error status.

  Prefetch and parallel map read ahead; an element they buffered may be an error (a corrupt record)
  not yet handed out. Such a checkpoint would raise that error again after the shard is fetched anew,
  so the stream raises it now instead of saving its position. Iterator checkpoints store the message
  of a non-OK status only, under keys ending in 'error_message' (prefetch, parallel map, interleave)
  or 'status_msg' (map and batch).
  """
  for f in directory.glob("tf_data*"):
    if f.stat().st_size == 0:
      continue
    with open(f, "rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as data:
      if _ERROR_KEYS.search(data):
        return True
  return False


class StreamPart(NamedTuple):
  """One split of a stream: its opened source, the episode positions it keeps (None: all) and the
  offset added to its positions to give episode ids unique across the parts."""

  opened: Any  # rlds_reader.OpenedSource
  selection: np.ndarray | None = None
  id_offset: int = 0


def streaming_iterator(
  source: str | os.PathLike,
  batch_size: int,
  *,
  shuffle_buffer: int = 10_000,
  prefetch: int = 4,
  seed: int = 0,
  repeat: bool = True,
  drop_remainder: bool = True,
  discount: float = 0.99,
  n_step: int = 1,
  frame_stack: int = 1,
  fraction: float = 1.0,
  subsample: str = "episodes",
  data_dir: str | os.PathLike | None = None,
  split: str = "train",
  shuffle_files: bool | None = None,
  episodes_per_chunk: int | None = None,
) -> ShuffleBufferIterator:
  """Batches streamed from disk without materialising the dataset.

  Pipeline (tf.data): episodes (whole-episode tensors, seeded episode subset) -> repeat -> chunks of
  `episodes_per_chunk` whole episodes (ragged batch) -> vectorised transform of each chunk
  (`chunk_transitions`, the in-memory code) -> prefetch(prefetch chunks); then a seeded shuffle buffer
  of `shuffle_buffer` transitions that draws each batch with one vectorised gather
  (`ShuffleBufferIterator`). Memory holds the shuffle buffer of stacked transitions and a few chunks.
  shuffle_files (default: when repeating) reads the shards in a seeded random order.
  episodes_per_chunk (default: `default_episodes_per_chunk`, 8-64 for frames of at most 1 KB such as
  bsuite vectors, 1 for images, whose episodes are long) trades per-call overhead against the memory of a
  materialised chunk.
  One pass (repeat=False, drop_remainder=False) yields exactly the transitions of `load_transitions`
  with the same arguments, in another order.
  """
  settings = transforms.TransitionSettings(discount, n_step, frame_stack, fraction, subsample, seed).checked()
  opened = open_source(source, data_dir=data_dir, split=split)
  selection = select_episodes(opened.num_episodes, settings.episode_fraction, seed)
  return stream_parts(
    [StreamPart(opened, selection)],
    batch_size,
    shuffle_buffer=shuffle_buffer,
    prefetch=prefetch,
    seed=seed,
    repeat=repeat,
    drop_remainder=drop_remainder,
    settings=settings,
    shuffle_files=shuffle_files,
    episodes_per_chunk=episodes_per_chunk,
  )


CHUNK_FRAME_BYTES = 8192  # frame bytes of one step summed over a chunk's episodes (decision 0127)
MAX_EPISODES_PER_CHUNK = 64


def default_episodes_per_chunk(frame_bytes: int) -> int:
  """Episodes per tf.data chunk: min(64, 8192 // frame_bytes) for frames of at most 1 KB (vectors: 8 at
  1 KB, 40 for catch's 200 B, 64 for cartpole's), 1 for larger frames (images, whose episodes are long).
  A chunk of 1,000-step episodes then holds at most 8 MB of frames; short episodes of small vectors no
  longer pay tf.data's per-chunk cost every few dozen transitions. Chunking changes no number: a chunk
  is the next episodes in the stream's order and every transform is per episode."""
  if frame_bytes > 1024:
    return 1
  return max(1, min(MAX_EPISODES_PER_CHUNK, CHUNK_FRAME_BYTES // max(1, int(frame_bytes))))


def stream_parts(
  parts: Sequence[StreamPart],
  batch_size: int,
  *,
  shuffle_buffer: int = 10_000,
  prefetch: int = 4,
  seed: int = 0,
  repeat: bool = True,
  drop_remainder: bool = True,
  settings: transforms.TransitionSettings | None = None,
  shuffle_files: bool | None = None,
  episodes_per_chunk: int | None = None,
) -> ShuffleBufferIterator:
  """`streaming_iterator` over the selected episodes of one or several splits (e.g. checkpoints), each
  chunk of episodes turned into transitions by `settings` (transforms.TransitionSettings; its seed is
  `seed`'s, which also orders the stream).

  Several parts are read as one seeded random mixture of their episodes, each part drawn with
  probability proportional to the episodes it has left at the start (so the shuffle buffer mixes the
  splits instead of holding one at a time); one epoch still reads every selected episode once, and
  the stream's position can be saved and restored as for one split. The episode-level selection is
  the caller's (`parts[i].selection`); `fraction` with subsample='transitions' applies per episode.
  """
  tf = tf_module()
  settings = transforms.settings_of(settings, {"seed": seed})
  if batch_size < 1:
    raise ConfigError(f"batch_size={batch_size}: expected >= 1")
  if not parts:
    raise ConfigError("stream_parts: expected at least one part")
  first = parts[0].opened
  shape, dtype = _observation_feature(first)
  for part in parts:
    check_features(part.opened)
    if _observation_feature(part.opened) != (shape, dtype):
      raise DatasetError(
        f"{part.opened.name}: observations {_observation_feature(part.opened)} differ "
        f"from {first.name}'s {(shape, dtype)}; expected one observation feature "
        f"across the splits streamed together"
      )
  sizes = [part.opened.num_episodes if part.selection is None else len(part.selection) for part in parts]
  if not sum(sizes):
    raise DatasetError(f"{first.name}: has no episodes; expected at least one")
  spec = stream_spec(first, settings.frame_stack)
  frame_bytes = int(np.prod([d or 1 for d in shape])) * np.dtype(dtype).itemsize
  # chunks of a saved position that does not record them: the default before decision 0127
  unrecorded = episodes_per_chunk or (8 if frame_bytes <= 1024 else 1)
  if episodes_per_chunk is None:
    episodes_per_chunk = default_episodes_per_chunk(frame_bytes)
  if episodes_per_chunk < 1:
    raise ConfigError(f"episodes_per_chunk={episodes_per_chunk}: expected >= 1")
  name = first.name
  starts = np.asarray([part.id_offset for part in parts])
  order = np.argsort(starts, kind="stable")

  def name_of(index) -> str:
    """How errors name the chunk's source: the dataset, and its split when several are streamed."""
    if len(parts) == 1 or not len(index):
      return name
    part = parts[order[max(0, np.searchsorted(starts[order], int(index[0]), side="right") - 1)]]
    return f"{part.opened.name} (split {part.opened.split!r})"

  errors: list[RbveError] = []

  out_dtypes = transition_dtypes(spec.dtype)
  obs_shape = (None,) + tuple(spec.shape)
  no_transitions = tuple(
    np.zeros((0, *spec.shape) if f in ("observation", "next_observation") else (0,), d)
    for f, d in zip(_FIELDS, out_dtypes)
  )

  def transform(index, row_splits, *arrays):
    """A chunk's transitions. A bad episode is recorded in `errors` and gives no transitions instead of
    raising: an exception raised inside TensorFlow's worker threads is formatted and logged there, and
    the consumer (ShuffleBufferIterator) raises the recorded error in its own thread instead."""
    try:
      out = chunk_transitions(
        name_of(index), dict(zip(_STREAM_STEPS, arrays)), row_splits, index, settings, metadata=first.metadata
      )
      return tuple(np.asarray(getattr(out, f)) for f in _FIELDS)
    except RbveError as e:
      errors.append(e.with_traceback(None))
      return no_transitions

  def to_transitions(chunk):
    steps = chunk["steps"]  # ragged [episodes, steps, ...]: flat values + row splits = Episodes layout
    flat = [steps[f].flat_values for f in _STREAM_STEPS]
    arrays = tf.numpy_function(
      transform,
      [chunk["_index"], steps["reward"].row_splits] + flat,
      [tf.as_dtype(d) for d in out_dtypes],
      stateful=False,
    )
    result = {}
    for field, array in zip(_FIELDS, arrays):
      array.set_shape(obs_shape if field in ("observation", "next_observation") else (None,))
      result[field] = array
    return result

  files_shuffled = repeat if shuffle_files is None else shuffle_files
  streams, weights = [], []
  for i, (part, size) in enumerate(zip(parts, sizes)):
    if not size:
      continue
    ds = episode_dataset(
      part.opened,
      step_fields=_STREAM_STEPS,
      episode_fields=(),
      selection=part.selection,
      shuffle_files=files_shuffled,
      seed=seed + i,
      parallel=2,
    )
    if part.id_offset:
      ds = ds.map(as_written(lambda ep, o=int(part.id_offset): dict(ep, _index=ep["_index"] + o)))
    if hasattr(part.opened.step_features["observation"], "keys"):  # one vector, as the store flattens it
      ds = ds.map(
        as_written(
          functools.partial(
            _flat_observation, keys=sorted(part.opened.step_features["observation"].keys()), size=shape[0], dtype=dtype
          )
        )
      )
    streams.append(ds)
    weights.append(size / sum(sizes))
  ds = (
    streams[0]
    if len(streams) == 1
    else tf.data.Dataset.sample_from_datasets(streams, weights=weights, seed=seed, stop_on_empty_dataset=False)
  )
  if repeat:
    ds = ds.repeat()  # epochs follow each other in one stream (shards reshuffled each epoch)

  def chunked(k: int):
    """The stream in chunks of k whole episodes per vectorised transform call."""
    transitions = as_written(to_transitions)
    return ds.ragged_batch(k).map(transitions, num_parallel_calls=2, deterministic=True).prefetch(prefetch)

  return ShuffleBufferIterator(
    chunked(episodes_per_chunk),
    errors,
    spec,
    batch_size,
    shuffle_buffer,
    seed,
    drop_remainder,
    name,
    sources=[part.opened for part in parts],
    chunking=Chunking(episodes_per_chunk, unrecorded, chunked),
  )


def stream_spec(opened, frame_stack: int) -> ObservationSpec:
  """The observation spec of a stream of `opened` (frames stacked `frame_stack` deep), from the
  dataset's features alone: nothing is read."""
  shape, dtype = _observation_feature(opened)
  return ObservationSpec(stacked_shape(shape, frame_stack), canonical_dtype(dtype))


def _observation_feature(opened) -> tuple[tuple[int, ...], np.dtype]:
  feature = opened.step_features["observation"]
  if hasattr(feature, "keys"):  # a dict of scalars and vectors: their concatenation in sorted key order
    size, dtypes = 0, []
    for key in sorted(feature.keys()):
      shape = getattr(feature[key], "shape", None)
      if hasattr(feature[key], "keys") or len(shape) > 1:
        raise DatasetError(
          f"{opened.name}: observation entry {key!r} is not a scalar or a vector (shape "
          f"{shape}); a dict observation streams as one vector only then. Fix: read image "
          f"dicts with the rlu_dmlab or sequences loader"
        )
      size += int(np.prod(shape))
      dtypes.append(np.dtype(feature[key].np_dtype))
    return (size,), np.result_type(*dtypes)
  return tuple(feature.shape), np.dtype(feature.np_dtype)


def _flat_observation(ep, *, keys, size, dtype):
  """An episode's observation dict as one [L, D] tensor (rbve.environments.observation_keys' order)."""
  tf = tf_module()
  steps = dict(ep["steps"])
  obs, length = steps["observation"], tf.shape(steps["reward"])[0]
  flat = tf.concat([tf.reshape(tf.cast(obs[k], dtype), [length, -1]) for k in keys], axis=1)
  steps["observation"] = tf.reshape(flat, [length, size])  # a static width: ragged_batch keeps it dense
  return dict(ep, steps=steps)
