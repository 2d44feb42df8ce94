"""The one in-process cache every layer shares: a small, thread-safe, least-recently-used memo.

  PROGRAMS = Memo(8)
  made = PROGRAMS.get(key, lambda: build(...))                 # built once, reused
  actor = ACTORS.get(key, make, valid=lambda a: a.policy is policy)   # rebuilt when no longer valid

Learners, policies and evaluators are stateless apart from their jit caches, so keeping the latest few
lets the runs and grids of one process compile each program once. Threads share it (the local launcher
runs grids concurrently, docs/decisions/0115-concurrent-grids.md): lookups and insertions hold a lock;
`make` runs outside it, so a slow build (a dataset read) never blocks another thread's lookup, and two
threads that miss the same key at once both build and the first to finish is kept.
"""

from __future__ import annotations

import collections
import threading
from typing import Any, Callable, Hashable, Optional


class Memo:
  """At most `capacity` values by key, the least recently used dropped first."""

  def __init__(self, capacity: int):
    if capacity < 1:
      raise ValueError(f"Memo capacity must be >= 1, got {capacity}")
    self.capacity = int(capacity)
    self._items: collections.OrderedDict[Hashable, Any] = collections.OrderedDict()
    self._lock = threading.Lock()

  def lookup(self, key: Hashable, valid: Optional[Callable[[Any], bool]] = None) -> tuple[bool, Any]:
    """(True, value) when `key` is held (and `valid(value)`), marking it most recently used; else (False, None)."""
    with self._lock:
      if key in self._items and (valid is None or valid(self._items[key])):
        self._items.move_to_end(key)
        return True, self._items[key]
    return False, None

  def put(self, key: Hashable, value: Any, valid: Optional[Callable[[Any], bool]] = None) -> Any:
    """Holds `value` under `key` and returns it; where another thread put a (valid) value under `key`
    first, that one is kept and returned instead, so both threads share one object."""
    with self._lock:
      if key in self._items and (valid is None or valid(self._items[key])):
        self._items.move_to_end(key)
        return self._items[key]
      self._items[key] = value
      self._items.move_to_end(key)
      while len(self._items) > self.capacity:
        self._items.popitem(last=False)
      return value

  def get(self, key: Hashable, make: Callable[[], Any], valid: Optional[Callable[[Any], bool]] = None) -> Any:
    """The value held under `key`, or `make()`'s (then held)."""
    found, value = self.lookup(key, valid)
    if found:
      return value
    return self.put(key, make(), valid)

  def values(self) -> list[Any]:
    """The values held, least recently used first."""
    with self._lock:
      return list(self._items.values())

  def clear(self) -> None:
    with self._lock:
      self._items.clear()

  def __len__(self) -> int:
    with self._lock:
      return len(self._items)

  def __contains__(self, key: Hashable) -> bool:
    with self._lock:
      return key in self._items
