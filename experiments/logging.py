"""Experiment loggers: CSV files, TensorBoard event files and a terminal progress bar.

CSV: one file per label (`train.csv` one row per training log interval, `eval.csv` one row per
evaluation, `timing.csv` wall-clock figures), each row carrying its learner `step`. Values are
written with `repr` (shortest round-trip form), so a number printed anywhere can be matched to its
row exactly. On resume, `truncate(step)` drops the rows written after the restored checkpoint's
step, so a resumed run appends exactly the rows an uninterrupted run would have written (wall-clock
figures live only in `timing.csv` and TensorBoard, never in train.csv / eval.csv).
"""

from __future__ import annotations

import csv
import io
import itertools
import os
import socket
import sys
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from rbve import io as rbve_io
from rbve.experiments import tensorboard_events

STEP = "step"
_WRITERS = itertools.count()  # a process's event files get distinct names, as TensorFlow's do


def _format(value: Any) -> str:
  if value is None:
    return ""
  if isinstance(value, bool):
    return str(int(value))
  if isinstance(value, int):
    return str(value)
  if isinstance(value, float):
    return repr(value)
  try:  # numpy / jax scalars
    array = np.asarray(value)
    if array.shape == ():
      item = array.item()
      return _format(float(item) if isinstance(item, float) else item)
  except Exception:  # pylint: disable=broad-except
    pass
  return str(value)


def _line(cells: list[Any]) -> str:
  buffer = io.StringIO()
  csv.writer(buffer, lineterminator="\n").writerow(cells)
  return buffer.getvalue()


class CsvLogger:
  """Appends rows (dicts with a `step` key) to one CSV file; append-safe across resumes.

  The header is the first row's keys (`step` first); a row with new keys rewrites the file with the
  extended header, missing values are written empty.
  """

  def __init__(self, path: str | os.PathLike):
    self._path = Path(path)
    self._path.parent.mkdir(parents=True, exist_ok=True)
    self._fields: list[str] | None = None
    self._rows = 0
    if self._path.exists():
      header, rows = self._read()
      self._fields = header or None
      self._rows = len(rows)

  @property
  def path(self) -> Path:
    return self._path

  @property
  def num_rows(self) -> int:
    return self._rows

  def _read(self) -> tuple[list[str], list[dict[str, str]]]:
    return rbve_io.read_csv_table(self._path)

  def truncate(self, step: int) -> int:
    """Keeps only the rows with step <= `step` (none for step < 0); returns the rows kept."""
    if not self._path.exists():
      return 0
    header, rows = self._read()
    kept = [r for r in rows if r.get(STEP) not in (None, "") and int(float(r[STEP])) <= step]
    if len(kept) != len(rows):
      self._rewrite(header, kept)
    self._fields = header or None
    self._rows = len(kept)
    return self._rows

  def _rewrite(self, header: list[str], rows: list[dict[str, str]]) -> None:
    buffer = io.StringIO()
    if header:
      writer = csv.DictWriter(buffer, fieldnames=header, restval="", lineterminator="\n")
      writer.writeheader()
      for r in rows:
        writer.writerow({k: r.get(k, "") for k in header})
    rbve_io.atomic_write(self._path, buffer.getvalue())

  def write(self, row: Mapping[str, Any]) -> None:
    if STEP not in row:
      raise ValueError(f"a CSV row needs a {STEP!r} field, got {sorted(row)}")
    keys = [STEP] + [k for k in row if k != STEP]
    if self._fields is None:
      self._fields = keys
      rbve_io.atomic_write(self._path, _line(self._fields))
    elif any(k not in self._fields for k in keys):
      header, rows = self._read()
      header = list(self._fields) + [k for k in keys if k not in self._fields]
      self._rewrite(header, rows)
      self._fields = header
    rbve_io.append_line(self._path, _line([_format(row.get(k)) for k in self._fields]))
    self._rows += 1

  def read(self) -> list[dict[str, str]]:
    return self._read()[1] if self._path.exists() else []


class TensorBoardLogger:
  """Scalars to a TensorBoard event file (`tensorboard_events`: what `tf.summary.scalar` writes, without
  TensorFlow), tag `<label>/<key>`, one event per row. A new logger (a resumed run) starts a new file
  beside the earlier ones, as TensorFlow's writers do.

  Events are buffered and appended on `flush()` (and every MAX_QUEUE events or FLUSH_SECONDS); an append
  that fails (a full disk) cuts the file back to its last whole event, so the file stays readable.
  """

  MAX_QUEUE = 10  # tf.summary.create_file_writer's defaults
  FLUSH_SECONDS = 120.0

  def __init__(self, logdir: str | os.PathLike):
    self._logdir = Path(logdir)
    self._logdir.mkdir(parents=True, exist_ok=True)
    now = time.time()
    name = f"events.out.tfevents.{int(now):010d}.{socket.gethostname()}.{os.getpid()}.{next(_WRITERS)}.v2"
    self._path = self._logdir / name
    self._pending = [tensorboard_events.record(tensorboard_events.file_version_event(now))]
    self._last_flush = now
    self.flush()

  @property
  def path(self) -> Path:
    return self._path

  def write(self, label: str, row: Mapping[str, Any]) -> None:
    scalars = []
    for key, value in row.items():
      if key == STEP:
        continue
      try:
        scalars.append((f"{label}/{key}", float(value)))
      except (TypeError, ValueError):
        continue
    event = tensorboard_events.scalars_event(time.time(), int(row[STEP]), scalars)
    self._pending.append(tensorboard_events.record(event))
    if len(self._pending) >= self.MAX_QUEUE or time.time() - self._last_flush >= self.FLUSH_SECONDS:
      self.flush()

  def flush(self) -> None:
    if not self._pending:
      return
    data = b"".join(self._pending)
    try:
      rbve_io.append_bytes(self._path, data)
    except Exception as e:  # a full disk under the event files: one line naming them
      if rbve_io.is_disk_full(e):
        raise rbve_io.disk_full(e, self._logdir, "the events written before are kept, readable") from None
      raise
    self._pending = []
    self._last_flush = time.time()

  def close(self) -> None:
    self.flush()


class ProgressBar:
  """A tqdm bar over learner updates showing updates/s and the latest evaluation score."""

  def __init__(self, total: int, *, initial: int = 0, enabled: bool = True, desc: str | None = None):
    self._bar = None
    self._postfix: dict[str, str] = {}
    if enabled:
      from tqdm.auto import tqdm

      self._bar = tqdm(
        total=total,
        initial=initial,
        desc=desc,
        unit="upd",
        unit_scale=True,
        dynamic_ncols=True,
        file=sys.stderr,
        smoothing=0.1,
        mininterval=0.5,
      )

  def update(self, n: int, **postfix: Any) -> None:
    if self._bar is None:
      return
    for key, value in postfix.items():
      self._postfix[key] = f"{value:.3g}" if isinstance(value, float) else str(value)
    if postfix:
      self._bar.set_postfix(self._postfix, refresh=False)
    self._bar.update(n)

  def write(self, text: str) -> None:
    if self._bar is not None:
      self._bar.write(text, file=sys.stderr)

  def close(self) -> None:
    if self._bar is not None:
      self._bar.close()


class ExperimentLogger:
  """The loggers of one run: `<logdir>/<label>.csv` per label plus optional TensorBoard events."""

  def __init__(self, logdir: str | os.PathLike, *, tensorboard: bool = True):
    self._logdir = Path(logdir)
    self._logdir.mkdir(parents=True, exist_ok=True)
    self._csv: dict[str, CsvLogger] = {}
    self._tb = TensorBoardLogger(self._logdir / "tensorboard") if tensorboard else None

  @property
  def logdir(self) -> Path:
    return self._logdir

  def csv(self, label: str) -> CsvLogger:
    if label not in self._csv:
      self._csv[label] = CsvLogger(self._logdir / f"{label}.csv")
    return self._csv[label]

  def truncate(self, step: int, labels: tuple[str, ...]) -> dict[str, int]:
    """Drops rows after `step` in each label's CSV; returns the rows kept per label."""
    return {label: self.csv(label).truncate(step) for label in labels}

  def write(self, label: str, row: Mapping[str, Any], *, tensorboard: bool = True) -> None:
    self.csv(label).write(row)
    if self._tb is not None and tensorboard:
      self._tb.write(label, row)

  def flush(self) -> None:
    if self._tb is not None:
      self._tb.flush()

  def close(self) -> None:
    if self._tb is not None:
      self._tb.close()
