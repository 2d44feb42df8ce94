"""The one in-process cache every layer shares: a small, thread-safe, least-recently-used memo.

  PROGRAMS = Memo(8)
  made = PROGRAMS.get(key, lambda: build(...))                 # built once, reused
  actor = ACTORS.get(key, make, valid=lambda a: a.policy is policy)   # rebuilt when no longer valid

Learners, policies and evaluators are stateless apart from their jit caches, so keeping the latest few
lets the runs and grids of one process compile each program once. Threads share it (the local launcher
runs grids concurrently, docs/decisions/0115-concurrent-grids.md): lookups and insertions hold a lock;
`make` runs outside it, so a slow build (a dataset read) never blocks another thread's lookup, and two
threads that miss the same key at once both build and the first to finish is kept.

`cache_home()` is where the on-disk caches live ($RBVE_CACHE, default ~/.cache/rbve): datasets/,
episodes/ (decoded datasets) and xla/ (compiled programs).
"""

from __future__ import annotations

import collections
import os
import threading
from pathlib import Path
from typing import Any, Callable, Hashable, Mapping, Optional


def cache_home(environ: Mapping[str, str] = os.environ) -> Path:
  """$RBVE_CACHE, or ~/.cache/rbve: the root of rbve's on-disk caches."""
  base = environ.get("RBVE_CACHE")
  return Path(base).expanduser() if base else Path.home() / ".cache" / "rbve"


class Memo:
  """At most `capacity` values by key, the least recently used dropped first; with `max_bytes`, also
  at most that many bytes in all (`size(value)` each; a value larger than max_bytes is not held)."""

  def __init__(self, capacity: int, *, max_bytes: Optional[int] = None, size: Optional[Callable[[Any], int]] = None):
    if capacity < 1:
      raise ValueError(f"Memo capacity must be >= 1, got {capacity}")
    if (max_bytes is None) != (size is None):
      raise ValueError("Memo: pass max_bytes and size together")
    self.capacity = int(capacity)
    self.max_bytes = max_bytes
    self._size = size
    self._items: collections.OrderedDict[Hashable, Any] = collections.OrderedDict()
    self._bytes: dict[Hashable, int] = {}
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
    nbytes = int(self._size(value)) if self._size is not None else 0
    with self._lock:
      if key in self._items and (valid is None or valid(self._items[key])):
        self._items.move_to_end(key)
        return self._items[key]
      if self.max_bytes is not None and nbytes > self.max_bytes:
        self._drop(key)
        return value
      self._items[key] = value
      self._items.move_to_end(key)
      self._bytes[key] = nbytes
      while len(self._items) > self.capacity or (self.max_bytes is not None and self.nbytes > self.max_bytes):
        self._drop(next(iter(self._items)))
      return value

  def _drop(self, key: Hashable) -> None:
    self._items.pop(key, None)
    self._bytes.pop(key, None)

  @property
  def nbytes(self) -> int:
    """The bytes held, by `size` (0 without one)."""
    return sum(self._bytes.values())

  def get(self, key: Hashable, make: Callable[[], Any], valid: Optional[Callable[[Any], bool]] = None) -> Any:
    """The value held under `key`, or `make()`'s (then held)."""
    found, value = self.lookup(key, valid)
    if found:
      return value
    return self.put(key, make(), valid)

  def keys(self) -> list[Hashable]:
    """The keys held, least recently used first."""
    with self._lock:
      return list(self._items.keys())

  def values(self) -> list[Any]:
    """The values held, least recently used first."""
    with self._lock:
      return list(self._items.values())

  def clear(self) -> None:
    with self._lock:
      self._items.clear()
      self._bytes.clear()

  def __len__(self) -> int:
    with self._lock:
      return len(self._items)

  def __contains__(self, key: Hashable) -> bool:
    with self._lock:
      return key in self._items
