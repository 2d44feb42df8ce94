"""What a learner reads: a dataset on the device, or a stream of K stacked batches.

  device_data(source, loader='rlds', options=None) -> DeviceStore (DeviceSequenceStore for a sequence
      loader), sampled inside the compiled update
  batch_stream(source, batch_size, k, loader='rlds', options=None, **stream_kwargs)
      -> batches stacked [K, batch_size, ...] for Learner.update_batches (save_state / restore_state
         where the loader's stream has them)
  stacked_batches(iterator, k) -> K consecutive batches of `iterator` stacked on a new leading axis

`options` are the loader's (rbve.datasets.options.options_for(loader, agent_config, load_kwargs): the
agent's discount, n_step and frame_stack, then the user's); None reads with the loader's defaults.
"""

from __future__ import annotations

from typing import Any, Iterator

import numpy as np

from rbve.datasets import loaders, sequences
from rbve.datasets import options as options_lib
from rbve.datasets.iterators import device_store


def _options(loader: str, options: Any) -> Any:
  return options_lib.options_for(loader) if options is None else options


def device_data(source: Any, loader: str = "rlds", options: Any = None) -> Any:
  """The dataset read by `loader` with `options`, put on the device whole."""
  store = loaders.get(loader).load(source, _options(loader, options))
  if loaders.batches_of(loader) == "sequences":
    return sequences.device_sequence_store(store)
  return device_store(store)


def batch_stream(
  source: Any, batch_size: int, k: int, loader: str = "rlds", options: Any = None, **stream_kwargs: Any
) -> "StackedBatches":
  """Batches of `batch_size` streamed from `source` (shuffle_buffer, prefetch, ... in stream_kwargs; the
  seed is the options'), K of them stacked per item."""
  stream = loaders.get(loader).stream(source, int(batch_size), _options(loader, options), **stream_kwargs)
  return stacked_batches(stream, k)


class StackedBatches:
  """Groups K consecutive batches of an iterator into one pytree stacked on a new leading axis.

  A group is formed whole inside `__next__`, so between calls the position is the inner iterator's."""

  def __init__(self, iterator: Iterator, k: int):
    self.inner, self.k = iterator, int(k)

  def __iter__(self) -> "StackedBatches":
    return self

  def __next__(self) -> Any:
    import jax  # lazy: rbve.datasets imports JAX only where a function needs it

    group = [next(self.inner) for _ in range(self.k)]  # StopIteration ends the stream
    return jax.tree.map(lambda *xs: np.stack(xs), *group)


class CheckpointableStackedBatches(StackedBatches):
  """StackedBatches over an iterator with a saved position: save_state / restore_state pass through
  (the streaming iterator's checkpoint)."""

  def save_state(self, directory: Any) -> None:
    self.inner.save_state(directory)

  def restore_state(self, directory: Any) -> Any:
    return self.inner.restore_state(directory)


def stacked_batches(iterator: Iterator, k: int) -> StackedBatches:
  """K consecutive batches of `iterator` stacked; checkpointable where the iterator is."""
  if callable(getattr(iterator, "save_state", None)):
    return CheckpointableStackedBatches(iterator, k)
  return StackedBatches(iterator, k)
