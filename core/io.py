"""Small file helpers every layer shares: the one atomic write and the one CSV reader.

`atomic_write(path, data)` writes `data` (str or bytes) to a temp file beside `path`, fsyncs it and
moves it into place with `os.replace`, so a reader sees the old file or the new one, never a part.
`read_csv(path)` returns the rows of a CSV file as dicts (no file: no rows); `read_csv_table` also
returns its header.
"""

from __future__ import annotations

import csv
import json
import os
import uuid
from pathlib import Path
from typing import Any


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
  except BaseException:
    tmp.unlink(missing_ok=True)
    raise
  return path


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
