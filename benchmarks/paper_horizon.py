"""The paper's central bsuite claim at the paper's horizon: methods and readings of the paper over 2M updates.

  python benchmarks/paper_horizon.py --out results/paper-horizon          # the default measurement
      [--methods DDQN BRr B BR QRr] [--seeds 0 1 2 3 4] [--tasks cartpole] [--epsilons 0]
      [--readings as-coded qhat standardised ...] [--num-steps 2000000] [--eval-every 25000]
      [--eval-episodes 20] [--workers N] [--report-only] [--list-readings]

Every run is a run of the bsuite study (rbve.studies.bsuite_study) on the paper's datasets (appendix C.1:
the online DQN's experience, 10% kept), with the medium preset's settings (lr 1e-4, ranking 0.05,
CQL 0.01, BCQ 0.3), trained with the compiled path (a method's seeds on one dataset as one vmapped
program, evaluation in-graph) and scored as D.1.1 does: the mean evaluation return over the final 10%
of training. A reading (`--readings`, READINGS below) is a set of AgentConfig overrides (or dataset
changes) standing for one way of reading an equation the paper leaves open; several joined with '+'
apply together. Reruns skip finished runs (the study's runs.csv), so the script resumes where it
stopped, and `--report-only` rebuilds the report from what is there.

Output under --out: runs.csv and runs/<id>/logs/{train,eval}.csv (the study's), report.md (this
script's tables, also printed), report.csv (one row per reading x method x task x epsilon) and
figures/<task>_eps<e>_<reading>_{score,overestimation,diagnostics}.png (mean over seeds against the
update step). The final score's standard error is given two ways: over seeds (the protocol's), and
within runs (the evaluation noise: the final window's episode returns, std / sqrt(episodes),
averaged over seeds), so a reader sees whether more episodes or more seeds would narrow it.

On 2 CPU cores (2 workers, each pinned to one core) the default measurement (5 methods x 5 seeds on
cartpole, epsilon 0) takes about an hour; the numbers are deterministic for a machine (they may
differ on another CPU model).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from rbve import errors, signals
from rbve import io as rbve_io
from rbve.experiments import sweeps
from rbve.studies import bsuite_study

STUDY = "paper_horizon"

# name -> (what it reads, AgentConfig overrides, RunSpec changes, methods it applies to (None: all)).
READINGS: dict[str, tuple[str, dict[str, Any], dict[str, Any], tuple[str, ...] | None]] = {
  "as-coded": ("the library's defaults", {}, {}, None),
  "q-ranking": (
    "the ranking hinge on Q = alpha Qhat (alpha held fixed) for reparametrised agents",
    {"ranking_values": "q"},
    {},
    ("BRr", "QRr"),
  ),
  "qhat": (
    "the ranking hinge on Qhat (appendix F, eqs. 13-14; decision 0011's text)",
    {"ranking_values": "qhat"},
    {},
    ("BRr", "QRr"),
  ),
  "eq5": (
    "eq. 5's weights as written: exp((G - mean_B G) / beta)",
    {"ranking_weights": "batch_mean"},
    {},
    ("BR", "BRr", "QR", "QRr"),
  ),
  "eq14": (
    "eq. 14's weights, without /beta: exp(G - mean_B G) (beta = 1)",
    {"ranking_beta": 1.0},
    {},
    ("BR", "BRr", "QR", "QRr"),
  ),
  "standardised": (
    "eq. 5 with G standardised in the batch: exp((G - mean_B G) / (beta std_B G))",
    {"ranking_weights": "standardised"},
    {},
    ("BR", "BRr", "QR", "QRr"),
  ),
  "alpha-gradient": (
    "algorithm 1's sqrt(B1/B2) on alpha's gradient (eta2 = eta1 / 2) instead of its step size",
    {"alpha_factor_mode": "gradient"},
    {},
    ("BRr", "QRr"),
  ),
  "all-data": (
    "appendix C.1's cartpole without the 10% subsample (table 2's 1000 episodes)",
    {},
    {"dataset_fraction": 1.0},
    None,
  ),
  "online-300": (
    "data from an online DQN trained for 300 episodes instead of table 2's 1000 (about 26k updates "
    "against 169k), a third of them kept: 100 episodes, as many as the paper's 10% of 1000",
    {},
    {"dataset_episodes": 300, "dataset_fraction": 1 / 3},
    None,
  ),
  "target-100": (
    "the target network copied every 100 updates (25x as often as table 4's 2500; the data's online DQN: 250)",
    {"target_update_period": 100},
    {},
    None,
  ),
  "coef-0.005": (
    "the smallest ranking coefficient of appendix D's grid (0.005; the medium preset's: 0.05)",
    {},
    {"coefficient": 0.005},
    ("BR", "BRr", "QR", "QRr"),
  ),
  "lr-8e-5": ("learning rate 8e-5 (appendix D's grid)", {}, {"learning_rate": 8e-5}, None),
  "lr-3e-4": ("learning rate 3e-4 (appendix D's grid)", {}, {"learning_rate": 3e-4}, None),
}

# Training metrics reported at the end of training (the last train.csv row) and plotted over training.
DIAGNOSTICS = (
  "q_mean",
  "behaviour_value_error",
  "behaviour_td_error",
  "action_gap",
  "ranking_violations",
  "ranking_at_guard",
  "ranking_loss_share",
  "ranking_loss_grad_share",
  "qhat_saturated",
  "alpha",
)


def reading_changes(name: str, method: str) -> tuple[dict[str, Any], dict[str, Any]] | None:
  """(AgentConfig overrides, RunSpec changes) of a '+'-joined reading for `method`, or None where a part
  does not apply to the method (e.g. 'qhat' to DDQN). 'reading@M1,M2' applies it to those methods only."""
  name, _, only = name.partition("@")
  if only and method not in only.split(","):
    return None
  overrides: dict[str, Any] = {}
  changes: dict[str, Any] = {}
  for part in name.split("+"):
    if part not in READINGS:
      raise SystemExit(f"unknown reading {part!r}; --list-readings shows them")
    _, o, c, methods = READINGS[part]
    if methods is not None and method not in methods:
      return None
    overrides.update(o)
    changes.update(c)
  return overrides, changes


def make_specs(args: argparse.Namespace) -> list[tuple[str, sweeps.RunSpec]]:
  """(reading, RunSpec) for every reading x method x task x epsilon x seed that applies."""
  preset = sweeps.get_preset("medium").replace(
    num_steps=args.num_steps, eval_every=args.eval_every, eval_episodes=args.eval_episodes
  )
  out = []
  for reading in args.readings:
    label = reading.partition("@")[0]
    for method in args.methods:
      found = reading_changes(reading, method)
      if found is None:
        continue
      overrides, changes = found
      for spec in sweeps.make_runs(
        preset, tasks=args.tasks, methods=[method], epsilons=args.epsilons, seeds=args.seeds, study=STUDY
      ):
        spec = dataclasses.replace(spec, extra=tuple(sorted(overrides.items())), **changes)
        out.append((label, spec))
  return out


def _rows(path: Path) -> list[dict[str, str]]:
  return rbve_io.read_csv(path) if path.exists() else []


def _float(x: Any) -> float:
  try:
    return float(x)
  except (TypeError, ValueError):
    return float("nan")


def run_summary(out: Path, spec: sweeps.RunSpec) -> dict[str, Any] | None:
  """A finished run's score, window noise and final diagnostics from its logs (None if unfinished)."""
  logs = out / "runs" / spec.run_id / "logs"
  # One row per step (the last written): a run resumed by an older revision could log its final
  # evaluation twice, and the protocol's window mean counts each evaluation once.
  evals = list({e["step"]: e for e in _rows(logs / "eval.csv")}.values())
  if not evals:
    return None
  start = (1.0 - spec.score_window) * spec.num_steps
  window = [e for e in evals if _float(e["step"]) >= start - 1e-9]
  if not window or int(_float(evals[-1]["step"])) < spec.num_steps:
    return None
  returns = np.array([_float(e["mean_return"]) for e in window])
  stds = np.array([_float(e.get("std_return")) for e in window])
  episodes = np.array([_float(e.get("episodes")) for e in window])
  # Within-run standard error of the window mean: the evaluations are independent, each a mean of
  # `episodes` returns with spread std.
  within = math.sqrt(np.sum(stds**2 / episodes)) / len(window) if np.all(episodes > 0) else float("nan")
  train = _rows(logs / "train.csv")
  last = train[-1] if train else {}
  return {
    "score": float(np.mean(returns)),
    "within_se": within,
    "overestimation_error": float(np.mean([_float(e["overestimation_error"]) for e in window])),
    "value_error": float(np.mean([_float(e["value_error"]) for e in window])),
    **{k: _float(last.get(k)) for k in DIAGNOSTICS},
  }


def _mean_se(values: Sequence[float]) -> tuple[float, float]:
  v = np.asarray([x for x in values if not math.isnan(x)], float)
  if v.size == 0:
    return float("nan"), float("nan")
  return float(v.mean()), float(v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1 else float("nan")


def report(out: Path, pairs: Sequence[tuple[str, sweeps.RunSpec]], elapsed_s: float | None = None) -> str:
  """report.md / report.csv over the finished runs; returns the markdown."""
  cells: dict[tuple, list[tuple[sweeps.RunSpec, dict[str, Any]]]] = {}
  missing = 0
  for reading, spec in pairs:
    s = run_summary(out, spec)
    if s is None:
      missing += 1
      continue
    cells.setdefault((spec.task, spec.epsilon, reading, spec.method), []).append((spec, s))
  lines = [
    f"# Paper horizon: {pairs[0][1].num_steps:,} updates" if pairs else "# Paper horizon",
    "",
    "Score: mean over seeds of D.1.1's final-window mean return, ± its standard error over seeds; "
    "eval SE: the evaluation noise within a run (mean over seeds). Diagnostics: the last training log "
    "row (means over the final compiled call; shares in [0, 1]).",
    "",
    "| task | eps | reading | method | seeds | score | ± SE | eval SE | per seed | over-est. | value err. | "
    + " | ".join(DIAGNOSTICS)
    + " |",
    "|" + "---|" * (11 + len(DIAGNOSTICS)),
  ]
  csv_rows = []
  for key in sorted(cells, key=lambda k: (k[0], k[1], k[2], k[3])):
    task, eps, reading, method = key
    runs = sorted(cells[key], key=lambda p: p[0].seed)
    scores = [s["score"] for _, s in runs]
    mean, se = _mean_se(scores)
    within = float(np.nanmean([s["within_se"] for _, s in runs]))
    diag = {
      k: float(np.nanmean([s[k] for _, s in runs])) if any(not math.isnan(s[k]) for _, s in runs) else float("nan")
      for k in DIAGNOSTICS
    }
    over = float(np.mean([s["overestimation_error"] for _, s in runs]))
    verr = float(np.mean([s["value_error"] for _, s in runs]))
    per_seed = " ".join(f"{x:.0f}" if abs(x) >= 10 else f"{x:.2f}" for x in scores)
    fmt = lambda x: "-" if math.isnan(x) else (f"{x:.3g}" if abs(x) < 1e4 else f"{x:.2e}")  # noqa: E731
    lines.append(
      f"| {task} | {eps:g} | {reading} | {method} | {len(runs)} | {mean:.1f} | {se:.1f} | {within:.1f} | {per_seed} | "
      f"{fmt(over)} | {fmt(verr)} | " + " | ".join(fmt(diag[k]) for k in DIAGNOSTICS) + " |"
    )
    csv_rows.append(
      dict(
        task=task,
        epsilon=eps,
        reading=reading,
        method=method,
        seeds=len(runs),
        score=mean,
        score_se=se,
        eval_se=within,
        scores=" ".join(repr(x) for x in scores),
        overestimation_error=over,
        value_error=verr,
        **diag,
      )
    )
  if missing:
    lines += ["", f"{missing} runs not finished yet (rerun the same command to go on)."]
  if elapsed_s is not None:
    lines += ["", f"Wall time of this invocation: {elapsed_s / 60:.1f} min."]
  text = "\n".join(lines) + "\n"
  rbve_io.atomic_write(out / "report.md", text)
  if csv_rows:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, list(csv_rows[0]))
    writer.writeheader()
    writer.writerows(csv_rows)
    rbve_io.atomic_write(out / "report.csv", buf.getvalue())
  figures(out, pairs)
  return text


def _curves(out: Path, specs: Sequence[sweeps.RunSpec], label: str, key: str) -> tuple[np.ndarray, np.ndarray] | None:
  """(steps, mean over runs) of column `key` of logs/<label>.csv (runs with the full curve only)."""
  series = []
  for spec in specs:
    rows = _rows(out / "runs" / spec.run_id / "logs" / f"{label}.csv")
    if rows and key in rows[0]:
      series.append({int(_float(r["step"])): _float(r[key]) for r in rows})
  if not series:
    return None
  steps = sorted(set.intersection(*(set(s) for s in series)))
  if not steps:
    return None
  return np.asarray(steps), np.asarray([[s[t] for t in steps] for s in series]).mean(axis=0)


def _color(method: str) -> Any:
  """One colour per method in every figure (tab10, in the study's method order)."""
  import matplotlib

  order = list(sweeps.METHODS) + [m for m in ("QR", "Q") if m not in sweeps.METHODS]
  index = order.index(method) if method in order else len(order) + sum(map(ord, method))
  return matplotlib.colormaps["tab10"](index % 10)


def figures(out: Path, pairs: Sequence[tuple[str, sweeps.RunSpec]]) -> list[Path]:
  """Score, over-estimation and diagnostics against the update step, one line per method; and for a
  method run under several readings, its score under each."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  groups: dict[tuple, dict[str, list[sweeps.RunSpec]]] = {}
  for reading, spec in pairs:
    groups.setdefault((spec.task, spec.epsilon, reading), {}).setdefault(spec.method, []).append(spec)
  written = []
  fig_dir = out / "figures"
  fig_dir.mkdir(parents=True, exist_ok=True)
  for (task, eps, reading), by_method in sorted(groups.items()):
    stem = f"{task}_eps{eps:g}_{reading}"
    for kind, label, key, log in (
      ("score", "eval", "mean_return", False),
      ("overestimation", "eval", "overestimation_error", True),
    ):
      fig, ax = plt.subplots(figsize=(7, 4))
      for method, specs in sorted(by_method.items()):
        c = _curves(out, specs, label, key)
        if c is not None:
          ax.plot(c[0], c[1], label=f"{method} ({len(specs)} seeds)", color=_color(method))
      ax.set_xlabel("learner updates")
      ax.set_ylabel(key.replace("_", " "))
      if log:
        ax.set_yscale("symlog", linthresh=1.0)
      ax.set_title(f"{task}, epsilon {eps:g}, reading {reading}")
      ax.legend(fontsize=8)
      fig.tight_layout()
      path = fig_dir / f"{stem}_{kind}.png"
      fig.savefig(path, dpi=90)
      plt.close(fig)
      written.append(path)
    fig, axes = plt.subplots(2, 5, figsize=(18, 6.5))
    for ax, key in zip(axes.ravel(), DIAGNOSTICS):
      for method, specs in sorted(by_method.items()):
        if key == "alpha" and not method.endswith("r"):
          continue  # alpha is 1 without the reparametrisation
        c = _curves(out, specs, "train", key)
        if c is not None and not np.all(np.isnan(c[1])):
          ax.plot(c[0], c[1], label=method, color=_color(method))
      ax.set_title(key, fontsize=9)
      if key in ("q_mean", "behaviour_value_error", "behaviour_td_error", "alpha"):
        ax.set_yscale("symlog", linthresh=1.0)
      else:
        ax.ticklabel_format(axis="y", useOffset=False, style="plain")
      if ax.lines:
        ax.legend(fontsize=6)
    fig.suptitle(f"training diagnostics: {task}, epsilon {eps:g}, reading {reading}")
    fig.tight_layout()
    path = fig_dir / f"{stem}_diagnostics.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    written.append(path)
  by_reading: dict[tuple, dict[str, list[sweeps.RunSpec]]] = {}
  for reading, spec in pairs:
    by_reading.setdefault((spec.task, spec.epsilon, spec.method), {}).setdefault(reading, []).append(spec)
  for (task, eps, method), readings in sorted(by_reading.items()):
    if len(readings) < 2:
      continue
    fig, ax = plt.subplots(figsize=(7, 4))
    for reading, specs in sorted(readings.items()):
      c = _curves(out, specs, "eval", "mean_return")
      if c is not None:
        ax.plot(c[0], c[1], label=f"{reading} ({len(specs)} seeds)")
    ax.set_xlabel("learner updates")
    ax.set_ylabel("mean return")
    ax.set_title(f"{method} on {task}, epsilon {eps:g}: the readings")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = fig_dir / f"{task}_eps{eps:g}_{method}_readings_score.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    written.append(path)
  return written


def main(argv: Sequence[str] | None = None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--out", help="study directory (required but with --list-readings)")
  p.add_argument("--methods", nargs="+", default=["DDQN", "BRr", "B", "BR", "QRr"])
  p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
  p.add_argument("--tasks", nargs="+", default=["cartpole"], choices=sweeps.TASKS)
  p.add_argument("--epsilons", nargs="+", type=float, default=[0.0])
  p.add_argument(
    "--readings",
    nargs="+",
    default=["as-coded"],
    help="names of READINGS, '+' joins several, '@M1,M2' restricts one to those methods",
  )
  p.add_argument("--num-steps", type=int, default=2_000_000)
  p.add_argument("--eval-every", type=int, default=25_000)
  p.add_argument("--eval-episodes", type=int, default=20)
  p.add_argument("--workers", type=int, default=None, help="grids at once (default: the cores, at most 4)")
  p.add_argument("--report-only", action="store_true", help="rebuild the report from the finished runs")
  p.add_argument("--list-readings", action="store_true")
  args = p.parse_args(argv)
  if args.list_readings:
    for name, (text, overrides, changes, methods) in READINGS.items():
      print(f"{name:16s} {text}; {overrides or ''}{changes or ''} {'(' + ', '.join(methods) + ')' if methods else ''}")
    return 0
  if not args.out:
    p.error("--out is required: the study directory (runs, report.csv and figures go there)")
  out = Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  pairs = make_specs(args)
  t0 = time.perf_counter()
  if not args.report_only:
    rbve_io.atomic_write(out / "sweep.json", json.dumps({"args": vars(args), "runs": len(pairs)}, indent=1))
    print(f"paper horizon: {len(pairs)} runs -> {out}", flush=True)
    with signals.graceful():  # SIGTERM / Ctrl-C: the grids checkpoint, the same command resumes them
      try:
        res = bsuite_study.run_study(
          [s for _, s in pairs], out, fuse=True, eval_backend="jax", workers=args.workers, outputs=False
        )
      except errors.StopRequested as e:
        print(f"paper horizon: {e}", file=sys.stderr)
        return signals.STOPPED_EXIT_CODE
    for rid, err in res.failures:
      print(f"  FAILED {rid}: {err}", file=sys.stderr)
  print(report(out, pairs, None if args.report_only else time.perf_counter() - t0))
  return 0


if __name__ == "__main__":
  sys.exit(main())
