"""rbve.caching.Memo: least-recently-used eviction, validity, and sharing between threads."""

import threading

import numpy as np
import pytest

from rbve.caching import Memo
from rbve.environments import jax_bsuite


def test_memo_keeps_the_most_recently_used():
  memo = Memo(2)
  built = []
  make = lambda k: lambda: built.append(k) or k * 10
  assert memo.get("a", make("a")) == "a" * 10
  assert memo.get("b", make("b")) == "b" * 10
  assert memo.get("a", make("a")) == "a" * 10  # held: not rebuilt, and now the most recent
  memo.get("c", make("c"))  # drops b, the least recently used
  assert built == ["a", "b", "c"]
  assert "a" in memo and "c" in memo and "b" not in memo
  assert len(memo) == 2
  memo.clear()
  assert len(memo) == 0


def test_memo_rebuilds_an_entry_that_is_no_longer_valid():
  memo = Memo(4)
  owner = object()
  first = memo.get("k", lambda: (owner, 1), valid=lambda held: held[0] is owner)
  other = object()
  second = memo.get("k", lambda: (other, 2), valid=lambda held: held[0] is other)
  assert first == (owner, 1) and second == (other, 2)
  assert memo.values() == [(other, 2)]


def test_memo_rejects_a_capacity_below_one():
  with pytest.raises(ValueError, match="capacity"):
    Memo(0)


def test_threads_that_miss_together_share_the_first_value():
  memo = Memo(8)
  barrier = threading.Barrier(8)
  got = [None] * 8

  def work(i):
    barrier.wait()
    got[i] = memo.get("same", lambda: object())

  threads = [threading.Thread(target=work, args=(i,)) for i in range(8)]
  for t in threads:
    t.start()
  for t in threads:
    t.join()
  assert all(g is got[0] for g in got)  # every thread uses the one object kept


def test_memo_stays_consistent_under_concurrent_use():
  memo = Memo(3)
  errors = []

  def work(i):
    try:
      for j in range(300):
        key = (i + j) % 7
        assert memo.get(key, lambda key=key: key * 2) == key * 2
    except Exception as e:  # noqa: BLE001 - reported below
      errors.append(e)

  threads = [threading.Thread(target=work, args=(i,)) for i in range(6)]
  for t in threads:
    t.start()
  for t in threads:
    t.join()
  assert not errors
  assert len(memo) == 3


def test_bsuite_initial_states_are_the_same_from_concurrent_threads():
  tasks = ("catch", "cartpole", "mountain_car")
  want = {(task, seed): jax_bsuite.bsuite_initial_states(task, seed, 5) for task in tasks for seed in range(6)}
  got, wrong = {}, []
  barrier = threading.Barrier(len(tasks))

  def work(task):
    barrier.wait()
    for _ in range(20):
      for seed in range(6):
        got[(task, seed)] = jax_bsuite.bsuite_initial_states(task, seed, 5)
        if not np.array_equal(got[(task, seed)], want[(task, seed)]):
          wrong.append((task, seed))

  threads = [threading.Thread(target=work, args=(t,)) for t in tasks]
  for t in threads:
    t.start()
  for t in threads:
    t.join()
  assert got.keys() == want.keys()
  assert not wrong


def test_a_byte_budget_drops_the_oldest_and_never_holds_a_value_larger_than_it():
  memo = Memo(10, max_bytes=100, size=len)
  memo.put("a", b"x" * 40)
  memo.put("b", b"x" * 40)
  assert memo.nbytes == 80
  memo.get("a", lambda: b"")  # a is now the most recent
  memo.put("c", b"x" * 40)  # 120 > 100: b, the least recently used, goes
  assert memo.keys() == ["a", "c"] and memo.nbytes == 80
  big = memo.put("d", b"x" * 101)  # returned to the caller, not held
  assert len(big) == 101 and "d" not in memo and memo.keys() == ["a", "c"]
  with pytest.raises(ValueError, match="together"):
    Memo(2, max_bytes=10)
