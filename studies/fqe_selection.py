"""Hyperparameter selection by fitted Q evaluation: a post-pass over a finished study's runs.

  rbve experiment bsuite ... --select fqe [--fqe-steps N]

For every finished run in OUT/runs.csv (its directory OUT/runs/<run_id> holds run.json and
checkpoints), FQE estimates the final policy's value on the run's own training dataset
(rbve.experiments.offline_evaluation.evaluate_run; cached as OUT/runs/<run_id>/fqe_selection.json). Within each
(method, task, epsilon) cell the settings (learning rate x coefficient) are compared by their seed
means:

  online choice   the setting with the best online score (what the table reports)
  FQE choice      the setting with the best FQE estimate; its online score is the score of selecting
                  without an environment
  rho             Spearman's rank correlation between FQE estimates and online scores across the
                  cell's settings (nan for one setting); 'all' pools every (method, setting, cell)

Outputs: OUT/fqe_selection.csv (one row per setting) and OUT/fqe_selection.md (one row per cell).
See docs/offline_evaluation.md.
"""

from __future__ import annotations

import collections
import csv
import math
from pathlib import Path
from typing import Any, Optional

import numpy as np

from rbve import io as rbve_io
from rbve.agents import fqe
from rbve.experiments import offline_evaluation as ope
from rbve.studies import tables

SELECTION_CSV = "fqe_selection.csv"
SELECTION_MD = "fqe_selection.md"
RUN_CACHE = "fqe_selection.json"  # per run directory (rbve evaluate-offline writes fqe.json)


def run_values(run_dir: Path, *, num_steps: int, seed: int = 0) -> Optional[dict]:
  """The FQE result of a finished run on its own dataset, its coverage included (cached in
  RUN/fqe_selection.json); None when the run has no record or checkpoint."""
  cache = run_dir / RUN_CACHE
  if cache.exists():
    cached = ope.read_result(cache)
    same = int(cached.get("num_steps", -1)) == int(num_steps) and cached.get("fqe_seed") == seed
    if same and "coverage" in cached:
      return cached
  if not (run_dir / "run.json").exists() or not (run_dir / "checkpoints").is_dir():
    return None
  evaluation = ope.evaluate_run(run_dir, ope.RUN_DATASET, num_steps=num_steps, seeds=(seed,))
  values = evaluation.to_dict()
  values["fqe_seed"] = seed
  rbve_io.atomic_write_json(cache, values)
  return values


def run_estimate(run_dir: Path, *, num_steps: int, seed: int = 0) -> Optional[float]:
  """run_values' estimate (None where the run has no record or checkpoint)."""
  values = run_values(run_dir, num_steps=num_steps, seed=seed)
  return None if values is None else float(values["estimate"])


def fqe_selection(
  out: str | Path, *, num_steps: int = fqe.DEFAULT_STEPS, seed: int = 0, progress: bool = False
) -> dict[str, Any]:
  """FQE estimates for every finished run of a study and the cell-wise comparison (module doc)."""
  out = Path(out)
  rows = tables.read_rows(out / "runs.csv")
  settings: dict[tuple, dict[str, list[float]]] = collections.defaultdict(
    lambda: {"score": [], "fqe": [], "coverage": []}
  )
  for i, row in enumerate(rows):
    values = run_values(out / "runs" / row["run_id"], num_steps=num_steps, seed=seed)
    if progress:
      text = "no checkpoint" if values is None else f"{values['estimate']:.4f} (coverage {values['coverage']:.2f})"
      print(f"  FQE {i + 1}/{len(rows)} {row['run_id']}: {text}", flush=True)
    if values is None:
      continue
    key = (row["method"], float(row["epsilon"]), row["task"], row["setting"])
    settings[key]["score"].append(float(row["score"]))
    settings[key]["fqe"].append(float(values["estimate"]))
    settings[key]["coverage"].append(float(values["coverage"]))
  per_setting = [
    {
      "method": m,
      "task": t,
      "epsilon": e,
      "setting": s,
      "score": float(np.mean(v["score"])),
      "fqe": float(np.mean(v["fqe"])),
      "coverage": float(np.mean(v["coverage"])),
      "seeds": len(v["score"]),
    }
    for (m, e, t, s), v in sorted(settings.items())
  ]
  cells: dict[tuple, list[dict]] = collections.defaultdict(list)
  for r in per_setting:
    cells[(r["method"], r["task"], r["epsilon"])].append(r)
  per_cell = []
  for (method, task, epsilon), group in cells.items():
    online = max(group, key=lambda r: r["score"])
    picked = max(group, key=lambda r: r["fqe"])
    per_cell.append(
      {
        "method": method,
        "task": task,
        "epsilon": epsilon,
        "settings": len(group),
        "rho": ope.rank_correlation([r["fqe"] for r in group], [r["score"] for r in group]),
        "online_setting": online["setting"],
        "online_score": online["score"],
        "fqe_setting": picked["setting"],
        "fqe_pick_score": picked["score"],
        "fqe_pick_estimate": picked["fqe"],
        "fqe_pick_coverage": picked["coverage"],
      }
    )
  pooled = ope.rank_correlation([r["fqe"] for r in per_setting], [r["score"] for r in per_setting])
  _write(out, per_setting, per_cell, pooled, num_steps)
  return {
    "per_setting": per_setting,
    "per_cell": per_cell,
    "rho_all": pooled,
    "csv": out / SELECTION_CSV,
    "md": out / SELECTION_MD,
  }


def _fmt(v: float) -> str:
  return "nan" if isinstance(v, float) and math.isnan(v) else f"{v:.3f}"


def _write(out: Path, per_setting: list, per_cell: list, pooled: float, num_steps: int) -> None:
  with open(out / SELECTION_CSV, "w", newline="") as f:
    fields = ["method", "task", "epsilon", "setting", "seeds", "score", "fqe", "coverage"]
    writer = csv.DictWriter(f, fieldnames=fields)
    writer.writeheader()
    writer.writerows(per_setting)
  lines = [
    f"FQE selection ({num_steps} FQE updates per run, on each run's own dataset): "
    f"Spearman rho over all settings = {_fmt(pooled)}. Coverage: the share of dataset states whose logged "
    f"action is the FQE choice's greedy one; below {fqe.COVERAGE_WARNING:g} (marked !) its estimate "
    "extrapolates beyond the data (docs/decisions/0119-fqe-coverage.md).",
    "",
    "| method | task | epsilon | settings | rho | online choice | online score | FQE choice | its online score "
    "| its coverage |",
    "|---|---|---|---|---|---|---|---|---|---|",
  ]
  for c in per_cell:
    flag = " !" if c["fqe_pick_coverage"] < fqe.COVERAGE_WARNING else ""
    lines.append(
      f"| {c['method']} | {c['task']} | {c['epsilon']:g} | {c['settings']} | "
      f"{_fmt(c['rho'])} | {c['online_setting']} | {_fmt(c['online_score'])} | "
      f"{c['fqe_setting']} | {_fmt(c['fqe_pick_score'])} | {_fmt(c['fqe_pick_coverage'])}{flag} |"
    )
  (out / SELECTION_MD).write_text("\n".join(lines) + "\n")
