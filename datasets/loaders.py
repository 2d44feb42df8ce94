"""Dataset loaders by name: how a training run turns its dataset source into a store or a stream.

  'rlds'       any RLDS dataset (one split): `store.load_store` / `iterators.streaming_iterator`
  'rlu_atari'  RL Unplugged Atari (`rlu_atari`, `rlu_atari_checkpoints`, `..._ordered`): game and run
               names, every checkpoint split, subsampling by checkpoints, return bins
               (`rlu_atari.load_rlu_atari` / `rlu_atari.stream_rlu_atari`)

`ExperimentConfig.loader` names one; its `load_kwargs` are checked against the loader's `kwargs`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

from rbve.errors import ConfigError

# Keyword arguments every loader takes besides the source (`load_store`'s), and each loader's.
COMMON_KWARGS: tuple[str, ...] = (
    "discount", "n_step", "frame_stack", "fraction", "subsample", "seed", "data_dir", "split")
_KWARGS: dict[str, tuple[str, ...]] = {
    "rlds": COMMON_KWARGS,
    "rlu_atari": COMMON_KWARGS + ("run", "variant", "checkpoints", "return_bin"),
}
LOADERS: tuple[str, ...] = tuple(_KWARGS)


@dataclasses.dataclass(frozen=True)
class Loader:
  """load(source, **kwargs) -> TransitionStore; stream(source, batch_size, *, shuffle_buffer,
  prefetch, repeat, drop_remainder, **kwargs) -> ShuffleBufferIterator (save_state / restore_state);
  spec(source, **kwargs) -> the stream's ObservationSpec, from the dataset's features alone."""

  load: Callable[..., Any]
  stream: Callable[..., Any]
  spec: Callable[..., Any]


def _rlds_spec(source, *, frame_stack: int = 1, data_dir=None, split: str = "train", **unused: Any):
  from rbve.datasets.iterators import stream_spec
  from rbve.datasets.rlds_reader import open_source

  return stream_spec(open_source(source, data_dir=data_dir, split=split), frame_stack)


def _rlds() -> Loader:
  from rbve.datasets.iterators import streaming_iterator
  from rbve.datasets.store import load_store

  return Loader(load_store, streaming_iterator, _rlds_spec)


def _rlu_atari() -> Loader:
  from rbve.datasets import rlu_atari

  return Loader(rlu_atari.load_rlu_atari, rlu_atari.stream_rlu_atari, rlu_atari.observation_spec)


_FACTORIES: dict[str, Callable[[], Loader]] = {"rlds": _rlds, "rlu_atari": _rlu_atari}


def kwargs_of(name: str) -> tuple[str, ...]:
  """The load keyword arguments of loader `name`, without importing its reader."""
  if name not in _KWARGS:
    raise ConfigError(f"loader {name!r}: expected one of {', '.join(LOADERS)}")
  return _KWARGS[name]


def get(name: str) -> Loader:
  """The loader called `name` (ConfigError naming the choices otherwise)."""
  kwargs_of(name)
  return _FACTORIES[name]()
