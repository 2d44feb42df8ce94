"""rbve.datasets: RLDS episodes -> transitions, stores and iterators.

TensorFlow and JAX are imported only when a function needs them.
"""

from rbve.datasets.iterators import (
  DeviceStore,
  ShuffleBufferIterator,
  StreamPart,
  device_store,
  stream_parts,
  streaming_iterator,
)
from rbve.datasets.rlds_reader import Episodes, open_source, read_episodes, validate_episodes
from rbve.datasets.rlds_writer import episode_from_steps, read_metadata, write_rlds
from rbve.datasets.stats import dataset_stats
from rbve.datasets.store import ObservationSpec, TransitionStore, load_store, load_transitions
from rbve.datasets.transforms import build_transitions, episode_returns
from rbve.types import Transitions

__all__ = [
  "DeviceStore",
  "Episodes",
  "ObservationSpec",
  "ShuffleBufferIterator",
  "StreamPart",
  "TransitionStore",
  "Transitions",
  "build_transitions",
  "dataset_stats",
  "device_store",
  "episode_returns",
  "load_store",
  "load_transitions",
  "open_source",
  "read_episodes",
  "read_metadata",
  "stream_parts",
  "streaming_iterator",
  "validate_episodes",
  "write_rlds",
  "episode_from_steps",
]
