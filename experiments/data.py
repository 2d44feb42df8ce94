"""Where a plan's updates come from: stores read once per process, streams, and members' stores stacked.

  load_options(agent, config)                           the loader's options (rbve.datasets.options)
  cached_store(agent, dataset, config)                  a DeviceStore, read once per process
  stream_opener(agent, dataset, config, k)              opens a stream of batches [K, B, ...]
  sequence_data(agent, dataset, config, k, env_spec)    a sequence run's store or stream
  stack_stores(stores) -> PaddedStore                    members' datasets padded to one shape, stacked

A plan with one member samples its store inside the compiled update (loop.StoreSource) or reads a
stream (loop.StreamSource); a plan with several samples a PaddedStore, each member from its own dataset
(loop.SeedStoresSource).
"""

from __future__ import annotations

import json
import os
from typing import Any, Callable, NamedTuple, Sequence

import jax
import numpy as np

from rbve import caching, errors
from rbve.agents import builders
from rbve.datasets import learner_data, loaders, rlu_dmlab, sequences
from rbve.datasets import options as options_lib
from rbve.errors import ConfigError
from rbve.experiments import loop


def _nbytes(tree: Any) -> int:
  return sum(int(getattr(x, "nbytes", 0)) for x in jax.tree_util.tree_leaves(tree))


# Datasets read in this process, kept up to 1 GiB in all: a study's grids and runs read each once.
STORE_CACHE_BYTES = 2**30
_STORES = caching.Memo(64, max_bytes=STORE_CACHE_BYTES, size=_nbytes)


def load_options(agent: Any, config: Any, **more: Any) -> Any:
  """The loader options of a run: the agent's discount, n_step and frame_stack, then the config's
  load_kwargs, then `more` (rbve.datasets.options.options_for)."""
  return options_lib.options_for(config.loader, agent, {**dict(config.load_kwargs), **more})


def cached_store(agent: Any, dataset: str, config: Any) -> Any:
  """The DeviceStore of (dataset, loader, load options), cached in-process (the most recently used, up to
  STORE_CACHE_BYTES in all), so the demo's agents, a study's runs and its grids read a dataset once."""
  options = load_options(agent, config)
  key = (
    os.path.abspath(dataset) if os.path.exists(dataset) else dataset,
    config.loader,
    json.dumps(options.kwargs(), sort_keys=True, default=repr),
  )
  return _STORES.get(key, lambda: learner_data.device_data(dataset, config.loader, options))


def clear_stores() -> None:
  """Forgets the datasets read in this process."""
  _STORES.clear()


def streaming_spec(agent: Any, dataset: str, config: Any, env_spec: Any) -> Any:
  """The observation spec of a streamed dataset, from its features (nothing is read: the stream
  itself opens at the first update), and the environment's action count."""
  spec = loaders.get(config.loader).spec(dataset, load_options(agent, config))
  return builders.EnvironmentSpec(
    tuple(spec.shape), np.dtype(spec.dtype), env_spec.num_actions, env_spec.action_minimum, env_spec.action_maximum
  )


def _stream_options(agent: Any, config: Any) -> Any:
  # A stream is seeded by the run's seed, or by load_kwargs' seed, which then also picks the episode
  # subset as it does for a store.
  return load_options(agent, config, **({} if "seed" in config.load_kwargs else {"seed": config.seed}))


def stream_opener(agent: Any, dataset: str, config: Any, k: int) -> Callable[[], Any]:
  """opens batches stacked [K, B, ...] from the loader's stream (its position saved with checkpoints)."""
  options = _stream_options(agent, config)

  def open_stream() -> Any:
    return learner_data.batch_stream(
      dataset, agent.sample_batch_size, k, config.loader, options, shuffle_buffer=config.shuffle_buffer
    )

  return open_stream


def sequence_data(
  agent: Any, dataset: str, config: Any, k: int, env_spec: Any
) -> tuple[Any, Any, Callable[[], Any] | None]:
  """(device sequence store or None, spec, stream opener or None) of a sequence run."""
  read = loaders.get(config.loader)
  if not config.streaming:
    store = read.load(dataset, load_options(agent, config))
    spec = builders.EnvironmentSpec(
      tuple(store.observation_spec.shape), np.dtype(store.observation_spec.dtype), int(store.num_actions)
    )
    return sequences.device_sequence_store(store), spec, None
  obs = read.spec(dataset, load_options(agent, config))
  num_actions = (
    env_spec.num_actions if env_spec is not None else rlu_dmlab.NUM_ACTIONS if config.loader == "rlu_dmlab" else None
  )
  if num_actions is None:
    raise ConfigError(
      f"a streamed sequence dataset on task {config.task!r}: the action count comes "
      f"from the environment, which is not available; drop --streaming"
    )
  spec = builders.EnvironmentSpec(tuple(obs.shape), np.dtype(obs.dtype), int(num_actions))
  options = _stream_options(agent, config)

  def open_stream() -> Any:
    return learner_data.batch_stream(
      dataset, agent.sample_batch_size, k, config.loader, options, shuffle_buffer=config.shuffle_buffer
    )

  return None, spec, open_stream


# ------------------------------------------------------------------------------------------------
# Several members' datasets as one store.


class PaddedStore(NamedTuple):
  """DeviceStores of several datasets padded to one shape and stacked on a leading member axis.

  Under vmap each member sees its own `base` slice and samples uniformly from its first `count`
  transitions (index = randint(key, [B], 0, count)), as DeviceStore.sample does with its size.
  """

  base: Any  # DeviceStore with leaves [M, T_max, ...] / frames [M, F_max, ...]
  count: Any  # int32 [M] (a scalar per member inside vmap)

  def sample(self, key: Any, batch_size: int) -> Any:
    index = jax.random.randint(key, (batch_size,), 0, self.count)
    return self.base.gather(index)


def bucket_size(n: int) -> int:
  """n rounded up to a power of two: the grids of one task (datasets of different sizes) share one
  compiled program, for at most twice the memory of the largest dataset (padding costs no compute)."""
  n = max(int(n), 1)
  return 1 << (n - 1).bit_length()


def stack_stores(stores: Sequence[Any], *, bucket: bool = True) -> PaddedStore:
  """Pads every DeviceStore to the largest transition and frame counts (with `bucket`, rounded up by
  bucket_size) and stacks them. Padding never changes what a member samples: member m draws its
  indices from its own first count[m] transitions."""
  first = stores[0]
  if not hasattr(first, "gather"):
    raise errors.ConfigError(
      f"several members in one program need in-memory transition stores, found {type(first).__name__}: "
      "train sequence (recurrent) runs and streamed runs one by one"
    )
  for s in stores[1:]:
    if s.observation_spec != first.observation_spec:
      raise errors.ConfigError(
        f"the members of one plan need datasets of one observation shape; found {first.observation_spec} and "
        f"{s.observation_spec}"
      )
  padded = []
  for name in first._fields:
    leaves = [getattr(s, name) for s in stores]
    n = max(int(x.shape[0]) for x in leaves)
    n = bucket_size(n) if bucket else n
    padded.append(jax.device_put(stack_padded(leaves, n)))
  base = type(first)(*padded)
  return PaddedStore(base, jax.device_put(np.array([s.size for s in stores], np.int32)))


def stack_padded(arrays: Sequence[Any], n: int) -> np.ndarray:
  """[len(arrays), n, ...]: each array zero-padded to n rows. Built on the host in numpy: on the
  device each array shape would compile a pad and a stack program of its own (1-2 s per grid)."""
  first = np.asarray(arrays[0])
  out = np.zeros((len(arrays), n) + first.shape[1:], first.dtype)
  for i, x in enumerate(arrays):
    x = np.asarray(x)
    out[i, : x.shape[0]] = x
  return out


def stack_trees(trees: Sequence[Any]) -> Any:
  """The pytrees stacked leaf by leaf on a new leading axis, on the host (no program compiled)."""
  return jax.device_put(jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees))


def member_tree(stacked: Any, index: int) -> Any:
  """Member `index`'s slice of a stacked pytree, as host numpy arrays."""
  host = jax.device_get(stacked)
  return jax.tree.map(lambda x: np.asarray(x)[index], host)


def source_of(store: Any, opener: Callable[[], Any] | None, members: int) -> loop.DataSource:
  """The loop's data source: one member's store (sampled in the update) or stream, or members' stacked."""
  if members > 1:
    return loop.SeedStoresSource(store)
  if store is not None:
    return loop.StoreSource(store)
  return loop.StreamSource(opener)
