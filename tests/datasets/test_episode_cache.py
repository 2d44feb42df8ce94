"""The decoded-episode cache (rbve.datasets.episode_cache): a local RLDS directory read once is loaded again
from its kept copy, equal array for array; any change to a file of the dataset, other arguments, a
damaged entry or a cache that cannot be written fall back to reading through TFDS."""

from __future__ import annotations

import os

import numpy as np
import pytest

from rbve.datasets import episode_cache, rlds_reader
from rbve.datasets import testing as helpers_rlds
from rbve.datasets.rlds_reader import read_episodes
from rbve.datasets.spec import read_spec
from rbve.errors import DatasetError


@pytest.fixture
def cache(tmp_path, monkeypatch):
  monkeypatch.setenv("RBVE_CACHE", str(tmp_path / "cache"))
  monkeypatch.delenv(episode_cache.ENV, raising=False)
  return tmp_path / "cache" / "episodes"


@pytest.fixture
def dataset(tmp_path):
  episodes = helpers_rlds.random_episodes(9, seed=2, min_len=3, max_len=8, obs_shape=(4,))
  return helpers_rlds.write_episodes(tmp_path / "ds", episodes, max_examples_per_shard=4, metadata={"num_actions": 3})


@pytest.fixture
def tfds_reads(monkeypatch):
  """Counts the reads that go through TFDS."""
  calls = []
  real = rlds_reader._read_episodes

  def counted(*args):
    calls.append(args)
    return real(*args)

  monkeypatch.setattr(rlds_reader, "_read_episodes", counted)
  return calls


def _assert_equal(a, b):
  assert a.source == b.source and a.metadata == b.metadata
  np.testing.assert_array_equal(a.offsets, b.offsets)
  np.testing.assert_array_equal(a.episode_ids, b.episode_ids)
  assert sorted(a.steps) == sorted(b.steps) and sorted(a.episode_fields) == sorted(b.episode_fields)
  for k in a.steps:
    assert a.steps[k].dtype == b.steps[k].dtype, k
    np.testing.assert_array_equal(a.steps[k], b.steps[k])
  for k in a.episode_fields:
    np.testing.assert_array_equal(a.episode_fields[k], b.episode_fields[k])


def test_a_second_read_is_the_kept_copy_and_equals_the_first(cache, dataset, tfds_reads):
  first = read_episodes(dataset, fraction=0.7, seed=3)
  assert len(tfds_reads) == 1 and len(list(cache.glob("episodes-*.npz"))) == 1
  again = read_episodes(dataset, fraction=0.7, seed=3)
  assert len(tfds_reads) == 1  # not read through TFDS again
  _assert_equal(first, again)
  assert first.num_episodes == 6 and first.metadata["num_actions"] == 3
  read_episodes(dataset, fraction=0.7, seed=4)  # other arguments: another entry
  read_episodes(dataset)
  assert len(tfds_reads) == 3 and len(list(cache.glob("episodes-*.npz"))) == 3


def test_any_change_to_the_datasets_files_reads_it_again(cache, dataset, tfds_reads):
  read_episodes(dataset)
  shard = sorted(dataset.glob("*.tfrecord-*"))[0]
  st = shard.stat()
  os.utime(shard, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
  read_episodes(dataset)
  assert len(tfds_reads) == 2
  shard.chmod(0o600)  # a change of mode alone (its change time) reads it again too
  read_episodes(dataset)
  assert len(tfds_reads) == 3
  with open(shard, "r+b") as f:  # a damaged shard is found by the TFDS read, not hidden by the copy
    f.seek(30)
    f.write(b"\xde\xad\xbe\xef")
  with pytest.raises(DatasetError, match=shard.name):
    read_episodes(dataset)


def test_a_damaged_entry_warns_names_it_and_is_read_again(cache, dataset, tfds_reads):
  first = read_episodes(dataset)
  (entry,) = cache.glob("episodes-*.npz")
  entry.write_bytes(entry.read_bytes()[:100])  # a partial file (a full disk, a killed writer)
  with pytest.warns(UserWarning, match=entry.name):
    again = read_episodes(dataset)
  assert len(tfds_reads) == 2
  _assert_equal(first, again)
  assert entry.stat().st_size > 100  # kept again, whole


def test_a_cache_that_cannot_be_written_warns_and_the_read_succeeds(tmp_path, monkeypatch, dataset, tfds_reads):
  (tmp_path / "not-a-dir").write_text("")
  monkeypatch.setenv("RBVE_CACHE", str(tmp_path / "not-a-dir"))
  with pytest.warns(UserWarning, match="is not kept"):
    episodes = read_episodes(dataset)
  assert episodes.num_episodes == 9


def test_off_keeps_nothing(cache, dataset, tfds_reads, monkeypatch):
  monkeypatch.setenv(episode_cache.ENV, "off")
  read_episodes(dataset)
  read_episodes(dataset)
  assert len(tfds_reads) == 2 and not cache.exists()


def test_the_spec_is_kept_too(cache, dataset, monkeypatch):
  spec = read_spec(dataset, "rlds", frame_stack=2)
  assert spec.observation.shape == (8,) and not spec.float_actions
  assert len(list(cache.glob("spec-*.json"))) == 1

  def no_tfds(*args, **kwargs):
    raise AssertionError("opened through TFDS")

  monkeypatch.setattr("rbve.datasets.spec.open_source", no_tfds)
  monkeypatch.setattr("rbve.datasets.loaders.open_source", no_tfds)
  assert read_spec(dataset, "rlds", frame_stack=2) == spec
  with pytest.raises(AssertionError, match="through TFDS"):
    read_spec(dataset, "rlds", frame_stack=3)  # another frame stack: read from the features


def test_entries_beyond_the_cap_are_dropped_oldest_first(cache, dataset, monkeypatch):
  read_episodes(dataset, fraction=0.5)
  (old,) = cache.glob("episodes-*.npz")
  os.utime(old, ns=(1, 1))  # least recently used
  monkeypatch.setattr(episode_cache, "MAX_TOTAL_BYTES", int(old.stat().st_size * 1.5))
  read_episodes(dataset, fraction=0.5, seed=1)  # another entry of about the same size: the two exceed the cap
  (kept,) = cache.glob("episodes-*.npz")
  assert kept != old and not old.exists()


def test_a_damaged_spec_entry_warns_names_it_and_is_read_again(cache, dataset):
  spec = read_spec(dataset, "rlds")
  (entry,) = cache.glob("spec-*.json")
  entry.write_text('{"observation": ')  # cut short
  with pytest.warns(UserWarning, match=entry.name):
    assert read_spec(dataset, "rlds") == spec
  assert read_spec(dataset, "rlds") == spec  # kept again, whole
