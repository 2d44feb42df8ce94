"""DeviceStore sampling (uniform, deterministic, jit/vmap) and the streaming iterator (same transitions)."""

import json

import jax
import numpy as np
import pytest

from rbve.datasets import device_store, load_store, load_transitions, streaming_iterator  # noqa: E402
from rbve.datasets import testing as helpers_rlds
from rbve.errors import ConfigError, DatasetError  # noqa: E402
from rbve.types import Transitions  # noqa: E402


@pytest.fixture(scope="module")
def standard_path(tmp_path_factory):
  return helpers_rlds.write_standard(tmp_path_factory.mktemp("std") / "ds")


@pytest.fixture(scope="module")
def random_path(tmp_path_factory):
  return helpers_rlds.write_episodes(
    tmp_path_factory.mktemp("rand") / "ds", helpers_rlds.random_episodes(25, seed=5, max_len=25)
  )


@pytest.fixture(scope="module")
def standard_device(standard_path):
  return device_store(load_store(standard_path, frame_stack=2, n_step=2, discount=0.9))


# Draws of 64, one per key, in one compiled program: a jitted `sample` alone (no loop or vmap around it)
# compiles for 4-10 CPU-seconds under rbve's CPU Threefry lowering (decision 0116), a vmapped one in
# about 1; vmap keeps each key's draw (test_sample_under_vmap_and_pytree).
_samples_64 = jax.jit(jax.vmap(lambda k, s: s.sample(k, 64), in_axes=(0, None)))


def _sample_64(store, key):
  return jax.tree.map(lambda x: x[0], _samples_64(key[None], store))


def test_sample_is_uniform_with_replacement(standard_device):
  keys = jax.random.split(jax.random.PRNGKey(0), 250)
  first = np.asarray(_samples_64(keys, standard_device).observation[:, :, -1]).ravel()
  values, counts = np.unique(first, return_counts=True)  # s_t identifies the transition (values are unique)
  np.testing.assert_array_equal(values, [0, 1, 2, 3, 100, 101, 102, 200])
  expected = first.size / 8
  chi2 = float(((counts - expected) ** 2 / expected).sum())
  assert chi2 < 26.0, (chi2, counts)  # 7 degrees of freedom: P(chi2 > 26) < 0.1%


def test_sample_is_deterministic_per_key_and_matches_host_gather(standard_path, standard_device):
  a = _sample_64(standard_device, jax.random.PRNGKey(3))
  b = _sample_64(standard_device, jax.random.PRNGKey(3))
  c = _sample_64(standard_device, jax.random.PRNGKey(4))
  jax.tree.map(np.testing.assert_array_equal, a, b)
  assert not np.array_equal(a.observation, c.observation)
  host = load_store(standard_path, frame_stack=2, n_step=2, discount=0.9)
  index = jax.random.randint(jax.random.PRNGKey(3), (64,), 0, len(host))
  want = host.gather(np.asarray(index))
  for got_field, want_field in zip(a, want):
    assert got_field.dtype == want_field.dtype and got_field.shape == want_field.shape
    np.testing.assert_allclose(np.asarray(got_field), want_field, rtol=1e-6)


def test_sample_under_vmap_and_pytree(standard_device):
  keys = jax.random.split(jax.random.PRNGKey(0), 3)
  batched = jax.jit(jax.vmap(lambda k, s: s.sample(k, 5), in_axes=(0, None)))(keys, standard_device)
  assert batched.observation.shape == (3, 5, 4)
  single = standard_device.sample(keys[1], 5)
  np.testing.assert_array_equal(batched.action[1], single.action)
  assert len(standard_device) == standard_device.size == 8
  assert standard_device.observation_spec == ((4,), np.float32)
  replaced = standard_device._replace(reward=standard_device.reward * 0)
  assert float(replaced.reward.sum()) == 0.0
  assert len(jax.tree.leaves(standard_device)) == 10


def test_device_store_samples_are_seeded(standard_device):
  one, two = standard_device.sample(jax.random.PRNGKey(1), 32), standard_device.sample(jax.random.PRNGKey(1), 32)
  jax.tree.map(np.testing.assert_array_equal, one, two)
  other = standard_device.sample(jax.random.PRNGKey(2), 32)
  assert not np.array_equal(np.asarray(one.action), np.asarray(other.action))


def _rows(t: Transitions) -> np.ndarray:
  parts = [np.asarray(x, np.float64).reshape(len(t), -1) for x in t]
  rows = np.concatenate(parts, 1)
  return rows[np.lexsort(rows.T[::-1])]


@pytest.mark.parametrize(
  "kwargs",
  [
    dict(n_step=2, frame_stack=3),
    dict(fraction=0.4, subsample="transitions", seed=3),
    dict(fraction=0.4, subsample="episodes", seed=3, n_step=3),
  ],
)
def test_streaming_one_pass_gives_the_in_memory_transitions(random_path, kwargs):
  want = load_transitions(random_path, **kwargs)
  batches = list(streaming_iterator(random_path, 16, repeat=False, drop_remainder=False, shuffle_buffer=50, **kwargs))
  assert all(len(b) == 16 for b in batches[:-1])
  got = Transitions(*[np.concatenate(f) for f in zip(*batches)])
  for g, w in zip(got, want):
    assert g.dtype == w.dtype and g.shape[1:] == w.shape[1:]
  np.testing.assert_array_equal(_rows(got), _rows(want))
  assert not np.array_equal(got.observation, want.observation)  # it was shuffled


def test_streaming_repeats_with_fixed_batches_and_same_structure(random_path, standard_device):
  it = streaming_iterator(random_path, 32, seed=0, shuffle_buffer=100)
  n = len(load_transitions(random_path))
  batches = [next(it) for _ in range(n // 32 + 3)]  # more than one epoch
  assert all(b.observation.shape == (32, 3) for b in batches)
  sample = standard_device.sample(jax.random.PRNGKey(0), 32)
  assert [f.dtype for f in batches[0]] == [np.dtype(f.dtype) for f in sample]
  again = streaming_iterator(random_path, 32, seed=0, shuffle_buffer=100)
  np.testing.assert_array_equal(next(again).observation, batches[0].observation)


@pytest.mark.parametrize("kwargs", [dict(n_step=2, seed=4), dict(fraction=0.5, subsample="transitions", seed=2)])
def test_the_chunk_size_changes_no_batch(random_path, kwargs):
  """Chunks are the next episodes in the stream's order and every transform is per episode, so a
  repeated stream gives the same batches, across epochs, whatever `episodes_per_chunk` (decision 0127)."""
  from rbve.datasets.iterators import default_episodes_per_chunk

  assert [default_episodes_per_chunk(b) for b in (12, 200, 1024, 1025, 28224)] == [64, 40, 8, 1, 1]
  n = len(load_transitions(random_path, **kwargs))
  streams = [streaming_iterator(random_path, 16, shuffle_buffer=40, episodes_per_chunk=k, **kwargs) for k in (1, 3, 64)]
  for _ in range(2 * n // 16 + 3):  # two epochs and more
    one, *others = [next(s) for s in streams]
    for other in others:
      for x, y in zip(one, other):
        np.testing.assert_array_equal(x, y)


def test_a_position_saved_with_other_chunks_restores_into_the_default_stream(random_path, tmp_path):
  """A position records its episodes per chunk, and one that does not (written before decision 0127,
  with 8 for these frames) is read as 8: the restored stream rebuilds its pipeline with them (TensorFlow
  would crash restoring into another) and continues with the same batches."""
  n = len(load_transitions(random_path))
  it = streaming_iterator(random_path, 16, seed=3, shuffle_buffer=60, episodes_per_chunk=8)
  for _ in range(n // 16 + 2):
    next(it)
  it.save_state(tmp_path / "position")
  state = json.loads((tmp_path / "position" / "state.json").read_text())
  assert state["episodes_per_chunk"] == 8
  want = [next(it) for _ in range(2 * n // 16)]
  del state["episodes_per_chunk"]
  (tmp_path / "unrecorded").mkdir()
  for f in (tmp_path / "position").iterdir():
    (tmp_path / "unrecorded" / f.name).write_bytes(f.read_bytes())
  (tmp_path / "unrecorded" / "state.json").write_text(json.dumps(state))
  for saved in ("position", "unrecorded"):
    fresh = streaming_iterator(random_path, 16, seed=3, shuffle_buffer=60)  # 64 episodes per chunk
    fresh.restore_state(tmp_path / saved)
    for a, b in zip(want, [next(fresh) for _ in range(len(want))]):
      for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_streaming_subset_stays_fixed_when_shuffled_shards_are_reread(tmp_path):
  """Many shards read in a reshuffled order every epoch: a repeated stream with fraction=0.25 keeps
  drawing from the 10 episodes load_store keeps (positions are file-order positions, not the order
  the shards happened to be read in)."""
  eps = [helpers_rlds.make_episode([1.0, 2.0, 3.0], terminal=True, base=100.0 * i) for i in range(40)]
  path = helpers_rlds.write_episodes(tmp_path / "ds", eps, max_examples_per_shard=5)  # 8 shard files
  want = load_transitions(path, fraction=0.25, seed=1)
  episodes = lambda t: set((np.asarray(t.observation)[:, 0] // 100).astype(int).tolist())
  it = streaming_iterator(path, 8, fraction=0.25, seed=1, shuffle_buffer=16)
  seen = set()
  for _ in range(60):  # 30 transitions per epoch: 16 epochs, shards reshuffled in each
    seen |= episodes(next(it))
  assert seen == episodes(want) and len(seen) == 10


def test_streaming_position_saved_and_restored_continues_the_same_batches(random_path, tmp_path):
  """save_state mid-stream (buffer full, chunks read ahead, across an epoch boundary) and
  restore_state into a fresh iterator of the same arguments: the next batches are identical."""
  it = streaming_iterator(random_path, 16, seed=3, shuffle_buffer=60, prefetch=2)
  n = len(load_transitions(random_path))
  for _ in range(n // 16 + 2):
    next(it)
  it.save_state(tmp_path / "position")
  want = [next(it) for _ in range(12)]
  fresh = streaming_iterator(random_path, 16, seed=3, shuffle_buffer=60, prefetch=2)
  fresh.restore_state(tmp_path / "position")
  for a, b in zip(want, [next(fresh) for _ in range(12)]):
    for x, y in zip(a, b):
      np.testing.assert_array_equal(x, y)
  other = streaming_iterator(random_path, 16, seed=3, shuffle_buffer=61)
  with pytest.raises(ConfigError, match="shuffle buffer 60"):
    other.restore_state(tmp_path / "position")
  with pytest.raises(DatasetError, match="no readable stream state"):
    fresh.restore_state(tmp_path / "nowhere")


def test_streaming_reports_a_bad_episode_clearly(tmp_path):
  eps = helpers_rlds.standard_episodes()
  eps[2]["steps"]["reward"][0] = np.nan
  path = helpers_rlds.write_episodes(tmp_path / "nan", eps)
  with pytest.raises(DatasetError, match=r"episode 2 \(2 steps\): reward at step 0 is nan"):
    list(streaming_iterator(path, 4, repeat=False))


def test_a_bad_episode_of_a_multi_part_stream_names_its_split(tmp_path):
  from rbve.datasets import StreamPart, open_source, stream_parts

  clean = helpers_rlds.write_episodes(tmp_path / "clean", helpers_rlds.standard_episodes())
  eps = helpers_rlds.standard_episodes()
  eps[2]["steps"]["reward"][0] = np.nan
  bad = helpers_rlds.write_episodes(tmp_path / "bad", eps)
  parts = [StreamPart(open_source(clean)), StreamPart(open_source(bad), id_offset=3)]
  with pytest.raises(DatasetError, match=r"bad.*\(split 'train'\).*episode 5 \(2 steps\): reward"):
    list(stream_parts(parts, 4, repeat=False, episodes_per_chunk=1))


def _chunks(sizes):
  start = 0
  for n in sizes:
    ids = np.arange(start, start + n)
    start += n
    yield {
      f: (ids[:, None] * np.ones((1, 2)) if f.endswith("observation") else ids).astype(np.float32)
      for f in Transitions._fields
    }


@pytest.mark.parametrize("capacity", [5, 64])
def test_shuffle_buffer_yields_each_transition_once_per_finite_stream(capacity):
  from rbve.datasets.iterators import ShuffleBufferIterator

  it = ShuffleBufferIterator(_chunks([7, 0, 13, 1, 9]), [], None, 4, capacity, seed=0, drop_remainder=False)
  batches = list(it)
  got = np.concatenate([b.action for b in batches])
  np.testing.assert_array_equal(np.sort(got), np.arange(30))
  assert not np.array_equal(got, np.arange(30))
  assert [len(b) for b in batches] == [4] * 7 + [2]
  np.testing.assert_array_equal(np.concatenate([b.observation[:, 1] for b in batches]), got)
  again = ShuffleBufferIterator(_chunks([7, 0, 13, 1, 9]), [], None, 4, capacity, seed=0, drop_remainder=True)
  np.testing.assert_array_equal(np.concatenate([b.action for b in again]), got[:28])


def test_shuffle_buffer_reports_a_stream_without_transitions(monkeypatch):
  from rbve.datasets import iterators

  monkeypatch.setattr(iterators, "_EMPTY_CHUNK_LIMIT", 50)
  forever_empty = iter(lambda: next(_chunks([0])), None)
  it = iterators.ShuffleBufferIterator(forever_empty, [], None, 4, 8, seed=0, drop_remainder=True, name="ds")
  with pytest.raises(DatasetError, match="ds: 50 chunks of episodes in a row gave no transitions"):
    next(it)
