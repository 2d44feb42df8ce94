"""Dataset loaders by name: how a training run turns its dataset source into a store or a stream.

  'rlds'       any RLDS dataset (one split): `store.load_store` / `iterators.streaming_iterator`
  'rlu_atari'  RL Unplugged Atari (`rlu_atari`, `rlu_atari_checkpoints`, `..._ordered`): game and run
               names, every checkpoint split, subsampling by checkpoints, return bins
               (`rlu_atari.load_rlu_atari` / `rlu_atari.stream_rlu_atari`)
  'sequences'  any RLDS dataset as whole-episode sequences for recurrent agents (`sequences.load_sequences`
               / `sequences.sequence_iterator`; e.g. the memory testbed's datasets)
  'rlu_control' RL Unplugged control suite (`rlu_control_suite/<domain>_<task>`) and datasets of its schema
               (`rbve dataset control`): float actions (`rlu_control.load_rlu_control` / `.stream_rlu_control`)
  'rlu_dmlab'  RL Unplugged DeepMind Lab (`rlu_dmlab_<level>/<dataset>`) as sequences
               (`rlu_dmlab.load_rlu_dmlab` / `rlu_dmlab.rlu_dmlab_iterator`)
  'minari'     Minari datasets (an id in the local Minari store or a path), discrete or float actions, in memory
               (`minari_loader.load_minari`)

`BATCHES[name]` says what a loader's store holds: 'transitions' (TransitionStore) or 'sequences'
(SequenceStore, for the recurrent agents).

`ExperimentConfig.loader` names one; its `load_kwargs` are checked against the loader's `kwargs`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import numpy as np

from rbve.datasets import minari_loader, rlu_atari, rlu_control, rlu_dmlab, sequences
from rbve.datasets.iterators import stream_spec, streaming_iterator
from rbve.datasets.rlds_reader import open_source
from rbve.datasets.store import ObservationSpec, load_store
from rbve.errors import ConfigError

# Keyword arguments every loader takes besides the source (`load_store`'s), and each loader's.
COMMON_KWARGS: tuple[str, ...] = (
  "discount",
  "n_step",
  "frame_stack",
  "fraction",
  "subsample",
  "seed",
  "data_dir",
  "split",
)
SEQUENCE_KWARGS: tuple[str, ...] = ("discount", "n_step", "data_dir", "split", "sequence_length", "burn_in", "period")
_KWARGS: dict[str, tuple[str, ...]] = {
  "rlds": COMMON_KWARGS,
  "rlu_atari": COMMON_KWARGS + ("run", "variant", "checkpoints", "return_bin"),
  "sequences": SEQUENCE_KWARGS + ("fraction", "seed", "pad_to"),
  "rlu_dmlab": SEQUENCE_KWARGS + ("previous_inputs", "max_episodes", "seed"),
  "rlu_control": COMMON_KWARGS,
  "minari": COMMON_KWARGS,
}
LOADERS: tuple[str, ...] = tuple(_KWARGS)
BATCHES: dict[str, str] = {
  "rlds": "transitions",
  "rlu_atari": "transitions",
  "rlu_control": "transitions",
  "minari": "transitions",
  "sequences": "sequences",
  "rlu_dmlab": "sequences",
}


@dataclasses.dataclass(frozen=True)
class Loader:
  """load(source, **kwargs) -> TransitionStore; stream(source, batch_size, *, shuffle_buffer,
  prefetch, repeat, drop_remainder, **kwargs) -> ShuffleBufferIterator (save_state / restore_state);
  spec(source, **kwargs) -> the stream's ObservationSpec, from the dataset's features alone."""

  load: Callable[..., Any]
  stream: Callable[..., Any]
  spec: Callable[..., Any]


def _rlds_spec(source, *, frame_stack: int = 1, data_dir=None, split: str = "train", **unused: Any):

  return stream_spec(open_source(source, data_dir=data_dir, split=split), frame_stack)


def _rlds() -> Loader:

  return Loader(load_store, streaming_iterator, _rlds_spec)


def _rlu_atari() -> Loader:

  return Loader(rlu_atari.load_rlu_atari, rlu_atari.stream_rlu_atari, rlu_atari.observation_spec)


def _sequences() -> Loader:

  def load(source, **kwargs: Any):
    return sequences.load_sequences(source, **kwargs)

  def stream(
    source,
    batch_size: int,
    *,
    sequence_length=None,
    burn_in: int = 0,
    period=None,
    pad_to=None,
    n_step: int = sequences.DEFAULT_N_STEP,
    discount: float = sequences.DEFAULT_DISCOUNT,
    shuffle_buffer: int = 1000,
    **kwargs: Any,
  ):
    kwargs.pop("fraction", None)  # streams read every episode
    config = sequences.SequenceConfig(sequence_length, burn_in, period, pad_to, n_step, discount)
    return sequences.sequence_iterator(source, batch_size, config=config, shuffle_buffer=shuffle_buffer, **kwargs)

  return Loader(load, stream, _rlds_spec)


def _rlu_dmlab() -> Loader:

  def spec(source, **unused: Any):
    return ObservationSpec(rlu_dmlab.PIXELS_SHAPE, np.dtype(np.uint8))

  def stream(source, batch_size: int, *, max_episodes=None, **kwargs: Any):
    del max_episodes  # streams read every episode
    return rlu_dmlab.rlu_dmlab_iterator(source, batch_size, **kwargs)

  return Loader(rlu_dmlab.load_rlu_dmlab, stream, spec)


def _rlu_control() -> Loader:

  return Loader(rlu_control.load_rlu_control, rlu_control.stream_rlu_control, rlu_control.observation_spec)


def _minari() -> Loader:

  return Loader(minari_loader.load_minari, minari_loader.stream_minari, minari_loader.observation_spec)


_FACTORIES: dict[str, Callable[[], Loader]] = {
  "rlds": _rlds,
  "rlu_atari": _rlu_atari,
  "sequences": _sequences,
  "rlu_dmlab": _rlu_dmlab,
  "rlu_control": _rlu_control,
  "minari": _minari,
}


def kwargs_of(name: str) -> tuple[str, ...]:
  """The load keyword arguments of loader `name`, without importing its reader."""
  if name not in _KWARGS:
    raise ConfigError(f"loader {name!r}: expected one of {', '.join(LOADERS)}")
  return _KWARGS[name]


def batches_of(name: str) -> str:
  """'transitions' or 'sequences': what loader `name` yields."""
  kwargs_of(name)
  return BATCHES[name]


def get(name: str) -> Loader:
  """The loader called `name` (ConfigError naming the choices otherwise)."""
  kwargs_of(name)
  return _FACTORIES[name]()
