"""RL Unplugged Atari scores: normalisation, the median over games with bootstrapped error bars, tables.

  normalised(game, s) = 100 * (s - random_game) / (online_dqn_game - random_game)

with the per-game references of RL Unplugged (Gulcehre et al. 2020) shipped in
`core/data/rlu_atari_reference_scores.json` (package data of `rbve`), which also holds the RLU offline
baselines BC, BCQ, DQN, IQN and REM and the 9 "online policy selection" games (the other 37 are the
"offline policy selection" games).
"""

from __future__ import annotations

import csv
import functools
import importlib.resources
import io
import json
import os
import warnings
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from rbve import io as rbve_io
from rbve.environments.atari_envs import canonical_game, snake_case
from rbve.errors import ConfigError

BASELINES: tuple[str, ...] = ("BC", "BCQ", "DQN", "IQN", "REM")
REFERENCE_FILE = "data/rlu_atari_reference_scores.json"


@functools.lru_cache(maxsize=1)
def reference_data() -> dict[str, Any]:
  """The shipped JSON: {'games': {snake_game: {BC, BCQ, DQN, IQN, REM, online_dqn, random}}, ...}."""
  text = importlib.resources.files("rbve").joinpath(REFERENCE_FILE).read_text()
  return json.loads(text)


def game_key(game: str) -> str:
  """Snake-case key of the reference JSON for any spelling of an RLU game ('MsPacman' -> 'ms_pacman')."""

  return snake_case(canonical_game(game))


def games(selection: str = "all") -> list[str]:
  """Snake-case game keys: 'all' (46), 'online' (the 9 tuning games) or 'offline' (the other 37)."""
  data = reference_data()
  every = list(data["games"])
  online = list(data["online_policy_selection_games"])
  if selection == "all":
    return every
  if selection == "online":
    return online
  if selection == "offline":
    return [g for g in every if g not in online]
  raise ConfigError(f"game selection: expected 'all', 'online' or 'offline', found {selection!r}")


def reference(game: str) -> dict[str, float]:
  return dict(reference_data()["games"][game_key(game)])


def normalized_score(game: str, score: float | np.ndarray) -> float | np.ndarray:
  """100 * (score - random) / (online_dqn - random) for `game`."""
  ref = reference(game)
  return 100.0 * (np.asarray(score, np.float64) - ref["random"]) / (ref["online_dqn"] - ref["random"])


def normalized_scores(scores: Mapping[str, float | Sequence[float]]) -> dict[str, np.ndarray]:
  """{game: raw score or per-run scores} -> {snake game: normalised scores (array of runs)}."""
  return {game_key(g): np.atleast_1d(normalized_score(g, np.asarray(s, np.float64))) for g, s in scores.items()}


def _as_matrix(per_game: Mapping[str, Any] | np.ndarray | Sequence[float]) -> np.ndarray:
  """[runs, games] array (NaN where a game has fewer runs)."""
  if isinstance(per_game, Mapping):
    cols = [np.atleast_1d(np.asarray(v, np.float64)) for v in per_game.values()]
    runs = max(len(c) for c in cols)
    out = np.full((runs, len(cols)), np.nan)
    for j, c in enumerate(cols):
      out[: len(c), j] = c
    return out
  arr = np.asarray(per_game, np.float64)
  return arr[None] if arr.ndim == 1 else arr


def median_score(per_game: Mapping[str, Any] | np.ndarray | Sequence[float]) -> float:
  """median over games of the mean over runs (input [games], [runs, games] or {game: runs})."""
  m = _as_matrix(per_game)
  return float(np.median(np.nanmean(m, axis=0)))


def bootstrap_interval(
  per_game: Mapping[str, Any] | np.ndarray | Sequence[float],
  *,
  percentiles: tuple[float, float] = (25.0, 75.0),
  reps: int = 2000,
  seed: int = 0,
  statistic=median_score,
) -> tuple[float, float]:
  """Percentile bootstrap of `statistic` (default the median over games).

  Each replicate draws the games with replacement and, when there are several runs, each drawn game's runs
  with replacement (stratified); the interval is the given percentiles of the replicate statistics.
  """
  m = _as_matrix(per_game)
  runs, n_games = m.shape
  rng = np.random.default_rng(seed)
  cols = np.empty((reps, n_games), np.int64)
  rows = np.zeros((reps, runs, n_games), np.int64)
  for i in range(reps):  # the draws in replicate order: the same intervals as one replicate at a time
    cols[i] = rng.integers(n_games, size=n_games)
    if runs > 1:
      rows[i] = rng.integers(runs, size=(runs, n_games))
  samples = m[rows, cols[:, None, :]]  # [reps, runs, games]: replicate i's drawn games and runs
  if statistic is median_score:  # all replicates at once (the Atari tables call this per agent and table)
    with warnings.catch_warnings():
      warnings.simplefilter("ignore", RuntimeWarning)  # a drawn game without a finite run: NaN, as before
      stats = np.median(np.nanmean(samples, axis=1), axis=1)
  else:
    stats = np.array([statistic(sample) for sample in samples])
  lo, hi = np.percentile(stats, percentiles)
  return float(lo), float(hi)


def median_with_interval(
  per_game: Mapping[str, Any] | np.ndarray | Sequence[float],
  *,
  reps: int = 2000,
  seed: int = 0,
) -> tuple[float, float, float]:
  """(median, 25th, 75th percentile of its bootstrap): the paper's median normalised score and error bar."""
  lo, hi = bootstrap_interval(per_game, reps=reps, seed=seed)
  return median_score(per_game), lo, hi


# ----------------------------------------------------------------------------------------------- tables


def score_table(
  agent_scores: Mapping[str, Mapping[str, float | Sequence[float]]],
  *,
  selection: str | Sequence[str] = "offline",
  baselines: Sequence[str] = BASELINES,
  normalized: bool = False,
  reps: int = 2000,
  seed: int = 0,
) -> tuple[list[str], list[list[Any]]]:
  """Per-game scores of our agents beside the RLU baselines, plus a median-normalised row.

  Args:
    agent_scores: {agent: {game (any spelling): score or per-run scores}}; a per-game cell is the mean
      over runs. Missing games are left empty.
    selection: 'offline' (37 games), 'online' (9 games), 'all' or a list of games.
    normalized: print normalised scores per game instead of raw scores.

  Returns:
    (header, rows): columns are our agents then "RLU BC" ... "RLU REM"; rows per game, then
    'median normalised [25, 75]' with (median, 25th, 75th percentile, number of games) per column,
    over the games each column has.
  """
  keys = games(selection) if isinstance(selection, str) else [game_key(g) for g in selection]
  ours = {
    a: {game_key(g): np.atleast_1d(np.asarray(v, np.float64)) for g, v in s.items()} for a, s in agent_scores.items()
  }
  for a, s in ours.items():
    unknown = sorted(set(s) - set(games("all")))
    if unknown:
      raise ConfigError(f"score table: agent {a!r} has scores for unknown games {unknown}")
  columns = list(ours) + [f"RLU {b}" for b in baselines]
  header = ["game"] + columns
  rows: list[list[Any]] = []
  per_col: dict[str, dict[str, float]] = {c: {} for c in columns}
  for g in keys:
    ref = reference(g)
    row: list[Any] = [g]
    for c in columns:
      if c in ours:
        raw = float(np.mean(ours[c][g])) if g in ours[c] else None
      else:
        raw = ref.get(c[len("RLU ") :])
      if raw is None:
        row.append(None)
        continue
      norm = float(normalized_score(g, raw))
      per_col[c][g] = norm
      row.append(norm if normalized else raw)
    rows.append(row)
  summary: list[Any] = ["median normalised [25, 75]"]
  for c in columns:
    vals = per_col[c]
    if not vals:
      summary.append(None)
      continue
    med, lo, hi = median_with_interval(np.array(list(vals.values())), reps=reps, seed=seed)
    summary.append((med, lo, hi, len(vals)))
  rows.append(summary)
  return header, rows


def _cell(x: Any) -> str:
  if x is None:
    return ""
  if isinstance(x, tuple):
    med, lo, hi, n = x
    return f"{med:.1f} [{lo:.1f}, {hi:.1f}] (n={n})"
  if isinstance(x, float):
    return f"{x:.4g}" if abs(x) < 1e5 else f"{x:.3e}"
  return str(x)


def to_markdown(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
  lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
  for r in rows:
    lines.append("| " + " | ".join(_cell(x) for x in r) + " |")
  return "\n".join(lines) + "\n"


def to_csv(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
  """CSV text; the summary cell is written as 'median;lo;hi;n'."""
  buf = io.StringIO()
  w = csv.writer(buf)
  w.writerow(header)
  for r in rows:
    w.writerow(
      [
        ""
        if x is None
        else (";".join(f"{v:g}" for v in x) if isinstance(x, tuple) else (f"{x:.6g}" if isinstance(x, float) else x))
        for x in r
      ]
    )
  return buf.getvalue()


def write_tables(
  agent_scores: Mapping[str, Mapping[str, float | Sequence[float]]],
  out_dir: str | os.PathLike,
  *,
  normalized: bool = False,
  reps: int = 2000,
  seed: int = 0,
) -> dict[str, Path]:
  """Writes {offline,online}_selection.{md,csv} under `out_dir`; returns the paths."""
  out = Path(out_dir)
  out.mkdir(parents=True, exist_ok=True)
  paths = {}
  for sel in ("offline", "online"):
    header, rows = score_table(agent_scores, selection=sel, normalized=normalized, reps=reps, seed=seed)
    for ext, fmt in (("md", to_markdown), ("csv", to_csv)):
      p = out / f"{sel}_selection.{ext}"
      rbve_io.atomic_write(p, fmt(header, rows))
      paths[f"{sel}_{ext}"] = p
  return paths
