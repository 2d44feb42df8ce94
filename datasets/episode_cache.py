"""Decoded episodes and observation specs of local RLDS directories, kept on disk after their first read.

Reading an RLDS directory goes through tensorflow-datasets: a TensorFlow import (3-7 CPU-seconds) and
the decode, in every process that reads it: each grid worker, separate evaluator, resumed run and FQE
pass. The first read is always that one (its checks and its errors included); what it returned is then
kept under `$RBVE_CACHE/episodes/` (default ~/.cache/rbve/episodes), and later reads of the same
directory with the same arguments load it from there, without TensorFlow
(docs/decisions/0125-decoded-episode-cache.md).

  key = entry_key("episodes", directory, {"split": "train", "fraction": 0.1, ...})
  fields = load_episodes(key)                       # Episodes' fields; None: not kept (or not loadable)
  save_episodes(key, episodes)                      # after a read that passed its checks

The key is a hash of the directory's absolute path, every file in it (relative path, size, modification
and change times in nanoseconds, inode) and the read's arguments, so rewriting, truncating, replacing or
chmod-ing any file of the dataset makes the next read go through TFDS again. Only local directories are
kept (not registered names or remote paths, whose files cannot be listed cheaply), and only reads of
at most MAX_ENTRY_BYTES decoded. A kept entry that cannot be loaded (a partial file from a full disk,
a foreign file) is dropped with a warning naming it and the dataset is read again; a failure to write
one warns and changes nothing else. `RBVE_EPISODE_CACHE=off` turns the cache off.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
import zipfile
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from rbve import caching
from rbve import io as rbve_io

ENV = "RBVE_EPISODE_CACHE"
FORMAT = 1  # bump when what an entry holds changes: older entries then miss
MAX_ENTRY_BYTES = 256 << 20  # decoded bytes of one read; larger reads are not kept
MAX_TOTAL_BYTES = 2 << 30  # the least recently used entries go first beyond this
_META = "__rbve_meta__"


def enabled() -> bool:
  return os.environ.get(ENV, "").strip().lower() not in ("0", "off", "false", "no")


def cache_dir() -> Path:
  """$RBVE_CACHE/episodes, or ~/.cache/rbve/episodes."""
  return caching.cache_home() / "episodes"


def _files(directory: Path) -> list[list[Any]]:
  out = []
  for root, dirs, names in os.walk(directory):
    dirs.sort()
    for name in sorted(names):
      path = Path(root) / name
      st = path.stat()
      out.append([str(path.relative_to(directory)), st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino])
  return out


def entry_key(kind: str, source: Any, arguments: Mapping[str, Any], *, data_dir: Any = None) -> str | None:
  """The key of a read of `source` (a local RLDS directory) with `arguments`; None when the cache is off
  or `source` is not a local directory (a registered name, a remote path)."""
  if not enabled() or data_dir is not None:
    return None
  text = os.fspath(source)
  if "://" in text:
    return None
  directory = Path(text).expanduser()
  if not directory.is_dir():
    return None
  try:
    files = _files(directory.resolve())
  except OSError:  # a file vanished or cannot be stat-ed: read it the ordinary way, which says why
    return None
  blob = json.dumps(
    {"format": FORMAT, "kind": kind, "directory": str(directory.resolve()), "files": files, "arguments": arguments},
    sort_keys=True,
    default=str,
  )
  return f"{kind}-{hashlib.sha256(blob.encode()).hexdigest()[:32]}"


def _path(key: str, suffix: str) -> Path:
  return cache_dir() / f"{key}{suffix}"


def _dropped(path: Path, e: BaseException) -> None:
  warnings.warn(
    f"{path}: a kept decoded dataset that cannot be loaded ({type(e).__name__}: {e}); it is removed and the "
    f"dataset is read again",
    stacklevel=3,
  )
  path.unlink(missing_ok=True)


def _touch(path: Path) -> None:
  try:
    os.utime(path)  # the least recently used entries are dropped first
  except OSError:
    pass


def _flatten(prefix: str, value: Any, out: dict[str, np.ndarray]) -> None:
  if isinstance(value, Mapping):
    for k, v in value.items():
      if "/" in k:
        raise ValueError(f"field name {k!r} has a '/'")
      _flatten(f"{prefix}/{k}", v, out)
  else:
    out[prefix] = np.asarray(value)


def _unflatten(arrays: Mapping[str, np.ndarray], prefix: str) -> dict[str, Any]:
  out: dict[str, Any] = {}
  for name, array in arrays.items():
    if not name.startswith(prefix + "/"):
      continue
    parts = name[len(prefix) + 1 :].split("/")
    node = out
    for part in parts[:-1]:
      node = node.setdefault(part, {})
    node[parts[-1]] = array
  return out


def save_episodes(key: str | None, episodes: Any) -> None:
  """Keeps `episodes` (an rlds_reader.Episodes) under `key`; no-op for key None or too large a read."""
  if key is None:
    return
  arrays: dict[str, np.ndarray] = {}
  try:
    _flatten("steps", episodes.steps, arrays)
    _flatten("episode", episodes.episode_fields, arrays)
    arrays["offsets"] = np.asarray(episodes.offsets)
    arrays["episode_ids"] = np.asarray(episodes.episode_ids)
    meta = json.dumps({"metadata": episodes.metadata})
  except (TypeError, ValueError):  # metadata that is not JSON, a field name with '/': not kept
    return
  if any(a.dtype.hasobject for a in arrays.values()) or sum(a.nbytes for a in arrays.values()) > MAX_ENTRY_BYTES:
    return
  arrays[_META] = np.frombuffer(meta.encode(), np.uint8)
  _write(_path(key, ".npz"), lambda f: np.savez(f, **arrays))


def _kept(key: str | None, suffix: str, read: Callable[[Path], Any], faults: tuple[type[BaseException], ...]) -> Any:
  """`read(path)` of the entry kept under `key`, marked as used; None where there is none, or where it
  cannot be read (`faults`): that entry is dropped with a warning."""
  if key is None:
    return None
  path = _path(key, suffix)
  if not path.is_file():
    return None
  try:
    value = read(path)
  except faults as e:
    _dropped(path, e)
    return None
  _touch(path)
  return value


def _read_episodes(path: Path) -> dict[str, Any]:
  with np.load(path, allow_pickle=False) as z:
    arrays = {name: z[name] for name in z.files}
  meta = json.loads(arrays.pop(_META).tobytes().decode())
  return {
    "steps": _unflatten(arrays, "steps"),
    "offsets": arrays["offsets"],
    "episode_fields": _unflatten(arrays, "episode"),
    "episode_ids": arrays["episode_ids"],
    "metadata": meta["metadata"],
  }


def load_episodes(key: str | None) -> dict[str, Any] | None:
  """The fields of the Episodes kept under `key` (steps, offsets, episode_fields, episode_ids,
  metadata), or None."""
  return _kept(key, ".npz", _read_episodes, (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile))


def save_json(key: str | None, value: Any) -> None:
  if key is not None:
    _write(_path(key, ".json"), lambda f: f.write(json.dumps(value).encode()))


def load_json(key: str | None) -> Any:
  """The JSON value kept under `key`, or None."""
  return _kept(key, ".json", lambda path: json.loads(path.read_text()), (OSError, ValueError))


def _write(path: Path, write) -> None:
  """Writes an entry atomically; a failure (a full disk, a read-only cache) warns and keeps nothing."""
  import io

  buffer = io.BytesIO()
  write(buffer)
  try:
    rbve_io.atomic_write(path, buffer.getvalue())
  except OSError as e:
    reason = f"{type(e).__name__}: {e}"
    warnings.warn(f"{path}: the decoded dataset is not kept ({reason}); nothing else changes", stacklevel=3)
    return
  _evict(path.parent)


def _evict(directory: Path) -> None:
  """Drops the least recently used entries while the directory holds more than MAX_TOTAL_BYTES."""
  try:
    stats = [(p, p.stat()) for p in directory.iterdir() if p.suffix in (".npz", ".json")]
    entries = [(st.st_mtime_ns, st.st_size, p) for p, st in stats]
  except OSError:
    return
  total = sum(size for _, size, _ in entries)
  for _, size, p in sorted(entries, key=lambda e: e[0]):
    if total <= MAX_TOTAL_BYTES:
      break
    p.unlink(missing_ok=True)
    total -= size
