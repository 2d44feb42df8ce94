"""Figures (matplotlib, Agg backend): score against epsilon per task, and the analyses' line plots.

Every figure is drawn from rows of a CSV the same command wrote: each point traces to a logged row.
"""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from rbve import io as rbve_io  # noqa: E402
from rbve.studies import tables  # noqa: E402

Series = Mapping[str, tuple[Sequence[float], Sequence[float], Sequence[float] | None]]


def save(fig: Any, path: str | Path, *, dpi: int = 120) -> Path:
  """Renders `fig` to PNG in memory and writes it atomically (a full disk leaves the old file, or none),
  then closes it."""
  buffer = io.BytesIO()
  try:
    fig.savefig(buffer, dpi=dpi, format="png")
  finally:
    plt.close(fig)
  return rbve_io.atomic_write(path, buffer.getvalue())


def line_figure(
  path: str | Path,
  series: Series,
  *,
  xlabel: str,
  ylabel: str,
  title: str = "",
  logx: bool = False,
  symlogx: float | None = None,
  logy: bool = False,
  symlogy: bool = False,
) -> Path:
  """One axis, a line with +- error bars per label: series[label] = (xs, ys, errs or None).

  symlogx: a symmetric-log x axis with this linear threshold (for grids that include 0).
  """
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  fig, ax = plt.subplots(figsize=(6.5, 4.0))
  _draw(ax, series)
  if logx:
    ax.set_xscale("log")
  if symlogx is not None:
    ax.set_xscale("symlog", linthresh=symlogx)
  if logy:
    ax.set_yscale("log")
  if symlogy:
    ax.set_yscale("symlog")
  ax.set_xlabel(xlabel)
  ax.set_ylabel(ylabel)
  if title:
    ax.set_title(title)
  ax.grid(alpha=0.3)
  ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
  fig.tight_layout()
  save(fig, path, dpi=120)
  return path


_MARKERS = "os^vD<>ph*X"


def _style(i: int, markers: bool) -> dict[str, Any]:
  """Distinct colour and marker per line for up to 20 lines (tab20, dark shades first)."""
  cmap = plt.get_cmap("tab20")
  color = cmap((2 * i) % 20 + (2 * i) // 20 % 2)
  return {
    "color": color,
    "marker": _MARKERS[i % len(_MARKERS)] if markers else None,
    "markersize": 3.5,
    "linestyle": "-" if i < 10 else "--",
  }


def _draw(ax: Any, series: Series, markers: bool = True) -> None:
  for i, (label, (xs, ys, errs)) in enumerate(series.items()):
    style = _style(i, markers)
    if errs is not None:
      clean = [0.0 if (e is None or math.isnan(e)) else e for e in errs]
      ax.errorbar(xs, ys, yerr=clean, capsize=2, label=label, **style)
    else:
      ax.plot(xs, ys, label=label, **style)


def panels_figure(
  path: str | Path,
  panels: Sequence[tuple[str, Series]],
  *,
  xlabel: str,
  title: str = "",
  logx: bool = False,
  symlogx: float | None = None,
  symlogy: bool = False,
  markers: bool = True,
) -> Path:
  """Side-by-side axes sharing x; panels = [(ylabel, series), ...], series as for line_figure."""
  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  fig, axes = plt.subplots(1, len(panels), figsize=(5.0 * len(panels), 3.8), squeeze=False)
  for ax, (ylabel, series) in zip(axes[0], panels):
    _draw(ax, series, markers)
    if logx:
      ax.set_xscale("log")
    if symlogx is not None:
      ax.set_xscale("symlog", linthresh=symlogx)
    if symlogy:
      ax.set_yscale("symlog")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
  if title:
    fig.suptitle(title)
  fig.tight_layout()
  save(fig, path, dpi=120)
  return path


def score_vs_epsilon_series(
  rows: Iterable[dict[str, Any]],
  task: str,
  *,
  select: str = "cell",
  score_key: str = "score",
  method_order: Sequence[str] = (),
) -> dict[str, tuple[list, list, list]]:
  """method -> (epsilons, means, standard errors) of the best setting, for one task."""
  stats = [s for s in tables.cell_stats(rows, score_key) if s.task == task]
  chosen = tables.best_settings(stats, select) if stats else {}
  out: dict[str, tuple[list, list, list]] = {}
  for m in tables.ordered({k[0] for k in chosen}, method_order):
    pts = sorted((e, s.mean, s.stderr) for (mm, _, e), s in chosen.items() if mm == m)
    out[m] = ([p[0] for p in pts], [p[1] for p in pts], [p[2] for p in pts])
  return out


def score_vs_epsilon(
  rows: Sequence[dict[str, Any]],
  out_dir: str | Path,
  *,
  select: str = "cell",
  score_key: str = "score",
  method_order: Sequence[str] = (),
  prefix: str = "score_vs_epsilon",
  ylabel: str = "score (episode return)",
) -> list[Path]:
  """One figure per task: score against epsilon, one line per method (best setting, +- s.e.)."""
  rows = list(rows)
  paths = []
  for task in sorted({str(r["task"]) for r in rows}):
    series = score_vs_epsilon_series(rows, task, select=select, score_key=score_key, method_order=method_order)
    if not series:
      continue
    paths.append(
      line_figure(Path(out_dir) / f"{prefix}_{task}.png", series, xlabel="ε (dataset noise)", ylabel=ylabel, title=task)
    )
  return paths
