"""CSV of runs -> Markdown table method x (task, epsilon): mean +- standard error over seeds (D.1).

For each (method, setting, task, epsilon) cell the seeds' scores give
  mean = (1/n) sum_i x_i,
  standard error = sqrt(sum_i (x_i - mean)^2 / (n - 1)) / sqrt(n)   (n >= 2),
and for each method the setting with the highest mean is reported (D.1 step 4). `select` says
over what the best is chosen: 'cell' per (task, epsilon) as the protocol states it, 'task' one
setting per task (mean over its epsilons), 'global' one setting for all datasets.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
from pathlib import Path
from typing import Any, Iterable, Sequence

from rbve import errors
from rbve import io as rbve_io

SELECT_MODES = ("cell", "task", "global")
REQUIRED = ("method", "task", "epsilon", "seed")


@dataclasses.dataclass(frozen=True)
class CellStat:
  method: str
  setting: str
  task: str
  epsilon: float
  n: int
  mean: float
  stderr: float  # nan when n < 2
  scores: tuple[float, ...]


def read_rows(path: str | Path) -> list[dict[str, str]]:
  path = Path(path)
  if not path.exists():
    raise errors.ConfigError(f"results CSV {path} does not exist: run the sweep first")
  return rbve_io.read_csv(path)


def setting_of(row: dict[str, Any]) -> str:
  if row.get("setting"):
    return str(row["setting"])
  text = f"lr={float(row['learning_rate']):g}" if row.get("learning_rate") not in (None, "") else ""
  if row.get("coefficient") not in (None, "", "None"):
    text += f" coef={float(row['coefficient']):g}"
  return text.strip() or "default"


def mean_stderr(xs: Sequence[float]) -> tuple[float, float]:
  """(mean, standard error of the mean with the n-1 sample variance); stderr nan for n < 2."""
  n = len(xs)
  if n == 0:
    return math.nan, math.nan
  mean = sum(xs) / n
  if n < 2:
    return mean, math.nan
  var = sum((x - mean) ** 2 for x in xs) / (n - 1)
  return mean, math.sqrt(var) / math.sqrt(n)


def cell_stats(rows: Iterable[dict[str, Any]], score_key: str = "score") -> list[CellStat]:
  """Groups rows by (method, setting, task, epsilon), reduces over seeds; skips rows sans score."""
  groups: dict[tuple[str, str, str, float], dict[int, float]] = {}
  for i, row in enumerate(rows):
    missing = [k for k in REQUIRED + (score_key,) if k not in row]
    if missing:
      raise errors.ConfigError(f"results row {i}: missing columns {missing}; found {sorted(row)}")
    if row[score_key] in (None, ""):
      continue
    key = (str(row["method"]), setting_of(row), str(row["task"]), float(row["epsilon"]))
    seeds = groups.setdefault(key, {})
    seeds[int(float(row["seed"]))] = float(row[score_key])  # a rerun row of the same seed replaces
  stats = []
  for (method, setting, task, eps), by_seed in sorted(groups.items()):
    scores = tuple(by_seed[s] for s in sorted(by_seed))
    mean, se = mean_stderr(scores)
    stats.append(CellStat(method, setting, task, eps, len(scores), mean, se, scores))
  return stats


def best_settings(stats: Sequence[CellStat], select: str = "cell") -> dict[tuple[str, str, float], CellStat]:
  """(method, task, epsilon) -> the CellStat of the chosen setting; ties go to the first."""
  if select not in SELECT_MODES:
    raise errors.ConfigError(f"select={select!r}: expected one of {SELECT_MODES}")
  by_key = {(s.method, s.setting, s.task, s.epsilon): s for s in stats}
  chosen: dict[tuple[str, str, float], CellStat] = {}
  if select == "cell":
    for s in stats:
      k = (s.method, s.task, s.epsilon)
      if k not in chosen or s.mean > chosen[k].mean:
        chosen[k] = s
    return chosen
  # 'task' / 'global': rank settings by the mean over the datasets they cover.
  scope = (lambda s: s.task) if select == "task" else (lambda s: "")
  totals: dict[tuple[str, str, str], list[float]] = {}
  for s in stats:
    totals.setdefault((s.method, scope(s), s.setting), []).append(s.mean)
  best: dict[tuple[str, str], tuple[float, str]] = {}
  for (method, sc, setting), means in sorted(totals.items()):
    m = sum(means) / len(means)
    if (method, sc) not in best or m > best[(method, sc)][0]:
      best[(method, sc)] = (m, setting)
  for s in stats:
    if best[(s.method, scope(s))][1] == s.setting:
      chosen[(s.method, s.task, s.epsilon)] = by_key[(s.method, s.setting, s.task, s.epsilon)]
  return chosen


def _fmt(mean: float, se: float, digits: int) -> str:
  if math.isnan(mean):
    return "-"
  if math.isnan(se):
    return f"{mean:.{digits}f}"
  return f"{mean:.{digits}f} ± {se:.{digits}f}"


def ordered(names: Iterable[str], preferred: Sequence[str]) -> list[str]:
  names = set(names)
  return [m for m in preferred if m in names] + sorted(names - set(preferred))


def markdown_table(
  rows: Iterable[dict[str, Any]],
  *,
  select: str = "cell",
  score_key: str = "score",
  digits: int = 2,
  method_order: Sequence[str] = (),
  with_settings: bool = True,
) -> str:
  """Markdown: one row per method, one column per (task, epsilon), 'mean ± se' of the best setting.

  A second table lists the chosen setting of each entry when with_settings is True and some method
  has more than one setting.
  """
  stats = cell_stats(rows, score_key)
  if not stats:
    raise errors.ConfigError("results table: no rows with a score")
  chosen = best_settings(stats, select)
  columns = sorted({(s.task, s.epsilon) for s in stats})
  methods = ordered({s.method for s in stats}, method_order)
  seeds = sorted({s.n for s in chosen.values()})
  head = "| method | " + " | ".join(f"{t} ε={e:g}" for t, e in columns) + " |"
  sep = "|---|" + "---|" * len(columns)
  lines = [head, sep]
  for m in methods:
    cells = []
    for t, e in columns:
      s = chosen.get((m, t, e))
      cells.append(_fmt(s.mean, s.stderr, digits) if s else "-")
    lines.append(f"| {m} | " + " | ".join(cells) + " |")
  text = "\n".join(lines)
  note = (
    f"\n\nMean ± standard error over seeds (n = {', '.join(map(str, seeds))}) of the best "
    f"setting per method (chosen per {select})."
  )
  text += note
  several = any(len({s.setting for s in stats if s.method == m}) > 1 for m in methods)
  if with_settings and several:
    lines = ["", "", "| method | " + " | ".join(f"{t} ε={e:g}" for t, e in columns) + " |", sep]
    for m in methods:
      cells = [chosen[(m, t, e)].setting if (m, t, e) in chosen else "-" for t, e in columns]
      lines.append(f"| {m} | " + " | ".join(cells) + " |")
    text += "\n\nChosen settings:" + "\n".join(lines)
  return text + "\n"


def write_table(csv_path: str | Path, out_path: str | Path, **kwargs: Any) -> str:
  text = markdown_table(read_rows(csv_path), **kwargs)
  out = Path(out_path)
  out.parent.mkdir(parents=True, exist_ok=True)
  out.write_text(text)
  return text


def aggregate(rows: Iterable[dict[str, Any]], by: Sequence[str], metrics: Sequence[str]) -> list[dict[str, Any]]:
  """Mean and standard error of each metric over the rows sharing the `by` columns (seeds, usually).

  Returns one dict per group: the `by` values, n, and <metric>_mean / <metric>_se; sorted by group.
  Values that do not parse as numbers (or are empty) are left out of that metric's mean.
  """
  groups: dict[tuple, list[dict[str, Any]]] = {}
  for row in rows:
    groups.setdefault(tuple(row[k] for k in by), []).append(row)
  out = []
  for key in sorted(groups, key=lambda k: tuple(_sort_key(v) for v in k)):
    members = groups[key]
    entry: dict[str, Any] = dict(zip(by, key))
    entry["n"] = len(members)
    for m in metrics:
      xs = [_number(r.get(m)) for r in members]
      mean, se = mean_stderr([x for x in xs if x is not None and not math.isnan(x)])
      entry[f"{m}_mean"], entry[f"{m}_se"] = mean, se
    out.append(entry)
  return out


def _number(v: Any) -> float | None:
  try:
    return float(v)
  except (TypeError, ValueError):
    return None


def _sort_key(v: Any) -> tuple[int, Any]:
  x = _number(v)
  return (0, x) if x is not None else (1, str(v))


def write_csv(path: str | Path, rows: Sequence[dict[str, Any]]) -> Path:
  """Rows (dicts) to CSV; the header is the union of keys in first-seen order."""
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  keys: list[str] = []
  for r in rows:
    keys += [k for k in r if k not in keys]
  with path.open("w", newline="") as f:
    w = csv.DictWriter(f, keys, restval="")
    w.writeheader()
    w.writerows(rows)
  return path


def write_sweep_record(out: str | Path, preset: Any, args: Any, num_runs: int, **extra: Any) -> Path:
  """OUT/sweep.json, written atomically: the study's preset, its command-line arguments, the number of
  runs, this machine's CPU count (what a reader needs to know how the study was started) and `extra`."""
  record = {
    "preset": dataclasses.asdict(preset),
    "args": dict(vars(args)),
    "num_runs": num_runs,
    "cpu_count": os.cpu_count(),
    **extra,
  }
  return rbve_io.atomic_write_json(Path(out) / "sweep.json", record, default=str)
