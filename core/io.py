"""Small file helpers every layer shares: the one atomic write and the one CSV reader.

`atomic_write(path, data)` writes `data` (str or bytes) to a temp file beside `path`, fsyncs it and
moves it into place with `os.replace`, so a reader sees the old file or the new one, never a part.
`read_csv(path)` returns the rows of a CSV file as dicts (no file: no rows); `read_csv_table` also
returns its header. `append_line(path, text)` (and `append_bytes`) appends to a file and, when the write
fails (a full disk), cuts the file back to its length before, so no partial line is left.

A write that fails for lack of space raises DiskFullError (`disk_full(e, path)` builds it from any
OSError or TensorFlow error that means ENOSPC): one line naming the path, what was kept, and the fix.
"""

from __future__ import annotations

import csv
import errno
import json
import os
import uuid
from pathlib import Path
from typing import Any

from rbve.errors import DiskFullError


def is_disk_full(e: BaseException) -> bool:
  """Whether `e` means the device is full (ENOSPC / EDQUOT, or TensorFlow's 'No space left on device')."""
  if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
    return True
  text = str(e)
  return "No space left on device" in text or "ENOSPC" in text or "Disk quota exceeded" in text


def disk_full(e: BaseException, path: str | os.PathLike, kept: str = "nothing partial was kept") -> DiskFullError:
  """The DiskFullError of a failed write to `path` (see the module docstring)."""
  err = DiskFullError(
    errno.ENOSPC,
    f"no space left on the device writing {path} ({kept}); free space there, then run the same command again",
  )
  err.filename = str(path)
  return err


def atomic_write(path: str | os.PathLike, data: str | bytes) -> Path:
  """Writes `data` to `path` atomically (temp file in the same directory, fsync, os.replace)."""
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
  try:
    if isinstance(data, bytes):
      with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    else:
      with open(tmp, "w", newline="") as f:  # newline="": the text's own line ends (CSV's \r\n)
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
  except BaseException as e:
    tmp.unlink(missing_ok=True)
    if isinstance(e, OSError) and is_disk_full(e) and not isinstance(e, DiskFullError):
      raise disk_full(e, path, "the file as it was before is kept") from e
    raise
  return path


def append_line(path: str | os.PathLike, text: str) -> None:
  """Appends `text` to `path`, fsynced; on a failed write the file is cut back to its length before."""
  append_bytes(path, text.encode(), "its rows before this one are kept")


def append_bytes(path: str | os.PathLike, data: bytes, kept: str = "what it held before is kept") -> None:
  """Appends `data` to `path`, fsynced; on a failed write the file is cut back to its length before."""
  path = Path(path)
  fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
  try:
    before = os.fstat(fd).st_size
    try:
      written = 0
      while written < len(data):
        written += os.write(fd, data[written:])
      os.fsync(fd)
    except OSError as e:
      try:
        os.ftruncate(fd, before)
      except OSError:
        pass
      if is_disk_full(e):
        raise disk_full(e, path, kept) from e
      raise
  finally:
    os.close(fd)


def atomic_write_json(path: str | os.PathLike, data: Any, **dumps_kwargs: Any) -> Path:
  """`atomic_write(path, json.dumps(data, indent=1, sort_keys=True, default=float, ...))`."""
  kwargs = {"indent": 1, "sort_keys": True, "default": float, **dumps_kwargs}
  return atomic_write(path, json.dumps(data, **kwargs))


def read_csv_table(path: str | os.PathLike) -> tuple[list[str], list[dict[str, str]]]:
  """(header, rows) of a CSV file; ([], []) when it does not exist."""
  path = Path(path)
  if not path.exists():
    return [], []
  with open(path, newline="") as f:
    reader = csv.DictReader(f)
    rows = list(reader)
    return list(reader.fieldnames or []), rows


def read_csv(path: str | os.PathLike) -> list[dict[str, str]]:
  """The rows of a CSV file as dicts keyed by its header; [] when it does not exist."""
  return read_csv_table(path)[1]


def read_csv_header(path: str | os.PathLike) -> list[str]:
  """The header row of a CSV file ([] when it does not exist or is empty), reading nothing else."""
  path = Path(path)
  if not path.exists():
    return []
  with open(path, newline="") as f:
    return next(csv.reader(f), [])
