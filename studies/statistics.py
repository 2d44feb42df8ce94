"""Aggregate metrics over runs with stratified bootstrap intervals (Agarwal et al., 2021, rliable).

A method's scores are runs grouped by task: {task: [score of each run (seed)]}, normalised so that
tasks are comparable (Atari: 100 (s - random) / (online DQN - random); bsuite:
`bsuite_normalized_score`). With x_{r,t} the score of run r on task t, N runs in all, T tasks:

  IQM                  mean of the pooled scores left after dropping the floor(N / 4) lowest and
                       the floor(N / 4) highest (scipy.stats.trim_mean(x, 0.25), rliable's
                       aggregate_iqm)
  median               median over tasks of the mean over a task's runs
  mean                 mean over tasks of the mean over a task's runs
  optimality gap       gamma - mean over the pooled runs of min(x, gamma); gamma is the score that
                       counts as solved (1 for bsuite, 100 for normalised Atari)
  P(X > Y)             probability of improvement of method X over Y: the mean over the common
                       tasks of the Mann-Whitney form (1 / (m n)) sum_{i, j} [1{x_i > y_j}
                       + 1/2 1{x_i = y_j}] of the task's m runs of X and n runs of Y
  profile(tau)         performance profile: the share of the pooled runs with score > tau

Intervals (confidence 95% by default) are percentile intervals of a stratified bootstrap over runs:
each replicate draws, for every task, as many runs as the task has, with replacement, from that
task's runs (rliable's StratifiedBootstrap; tasks are not resampled); P(X > Y) resamples X's and
Y's runs independently. Evaluation episodes never enter: a run's score is already its mean over
episodes. All draws come from `numpy.random.default_rng(seed)`, so a seed fixes every interval.
With a full [runs, tasks] matrix these are rliable's definitions exactly; with tasks of unequal
run counts, IQM, optimality gap and profiles pool runs, mean and median weight tasks equally.
See docs/statistics.md and docs/decisions/0081-aggregate-statistics-in-numpy.md.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from rbve import errors
from rbve import io as rbve_io
from rbve.studies import figures, tables

METRICS = ("IQM", "median", "mean", "optimality_gap")
# Pairs (X, Y) whose P(X > Y) the studies report when both methods ran.
DEFAULT_PAIRS: tuple[tuple[str, str], ...] = (("BRr", "DDQN"), ("BRr", "CQL"), ("QRr", "DDQN"))
DEFAULT_REPS = 2000
DEFAULT_CONFIDENCE = 0.95

# bsuite's own score normalisation (bsuite/experiments/<task>/analysis.py): the per-episode regret
# against the best return, over a baseline regret, clipped to [0, 1]:
#   score = clip(1 - (best - mean_return) / base_regret, 0, 1).
BSUITE_REFERENCE: dict[str, tuple[float, float]] = {
  "catch": (1.0, 1.6),  # reward +-1 per episode; a random policy's regret is about 1.6
  "cartpole": (1000.0, 1000.0),  # 1 per step balanced, episodes of at most 1000 steps
  "mountain_car": (-100.0, 1000.0),  # -1 per step; solved in 100 steps, 1000 steps at most
}

Scores = Mapping[str, Sequence[float]]  # task -> the runs' scores


@dataclasses.dataclass(frozen=True)
class Estimate:
  """A point estimate and its bootstrap interval [low, high]."""

  value: float
  low: float
  high: float

  def text(self, digits: int = 3) -> str:
    return f"{self.value:.{digits}g} [{self.low:.{digits}g}, {self.high:.{digits}g}]"


# ------------------------------------------------------------------------------------------------
# Inputs


def as_tasks(scores: Scores | np.ndarray, name: str = "scores") -> dict[str, np.ndarray]:
  """{task: runs} from a mapping or a [runs, tasks] matrix (columns become tasks '0', '1', ...)."""
  if isinstance(scores, Mapping):
    out = {str(t): np.asarray(v, np.float64).reshape(-1) for t, v in scores.items()}
  else:
    matrix = np.asarray(scores, np.float64)
    if matrix.ndim != 2:
      raise errors.ConfigError(
        f"{name}: expected a [runs, tasks] matrix or {{task: runs}}, found an array of shape {matrix.shape}"
      )
    out = {str(j): matrix[:, j] for j in range(matrix.shape[1])}
  if not out or any(v.size == 0 for v in out.values()):
    raise errors.ConfigError(
      f"{name}: every task needs at least one run; found { {t: int(v.size) for t, v in out.items()} }"
    )
  bad = [t for t, v in out.items() if not np.all(np.isfinite(v))]
  if bad:
    raise errors.ConfigError(f"{name}: non-finite scores in tasks {bad}; drop or fix those runs")
  return out


def bsuite_normalized_score(task: str, score: float | np.ndarray) -> float | np.ndarray:
  """bsuite's normalisation of a mean episode return: clip(1 - (best - s) / base_regret, 0, 1)."""
  if task not in BSUITE_REFERENCE:
    raise errors.ConfigError(
      f"no bsuite score normalisation for task {task!r}: expected one of {sorted(BSUITE_REFERENCE)}"
    )
  best, base = BSUITE_REFERENCE[task]
  return np.clip(1.0 - (best - np.asarray(score, np.float64)) / base, 0.0, 1.0)


def scores_from_rows(
  rows: Iterable[Mapping[str, Any]],
  *,
  method_key: str = "method",
  task_keys: Sequence[str] = ("task",),
  seed_key: str = "seed",
  score_key: str = "score",
) -> dict[str, dict[str, np.ndarray]]:
  """{method: {task: runs}} from CSV rows; a task is the joined `task_keys` ('cartpole eps=0.1').

  A later row of the same (method, task, seed) replaces an earlier one; rows without a score are
  left out.
  """
  by: dict[str, dict[str, dict[str, float]]] = {}
  for i, row in enumerate(rows):
    missing = [k for k in (method_key, seed_key, score_key, *task_keys) if k not in row]
    if missing:
      raise errors.ConfigError(f"runs row {i}: missing columns {missing}; found {sorted(row)}")
    if row[score_key] in (None, ""):
      continue
    task = " ".join(_task_part(k, row[k]) for k in task_keys)
    by.setdefault(str(row[method_key]), {}).setdefault(task, {})[str(row[seed_key])] = float(row[score_key])
  return {m: {t: np.array([s[k] for k in sorted(s)]) for t, s in sorted(tasks.items())} for m, tasks in by.items()}


def bsuite_scores(
  rows: Iterable[Mapping[str, Any]], *, select: str = "cell", score_key: str = "score", method_order: Sequence[str] = ()
) -> dict[str, dict[str, np.ndarray]]:
  """{method: {'<task> eps=<epsilon>': normalised scores of its seeds}} for the setting the bsuite
  table reports (tables.best_settings with `select`), scores through `bsuite_normalized_score`."""
  chosen = tables.best_settings(tables.cell_stats(rows, score_key), select)
  out: dict[str, dict[str, np.ndarray]] = {}
  for (method, task, eps), cell in sorted(chosen.items()):
    out.setdefault(method, {})[f"{task} eps={eps:g}"] = np.asarray(
      bsuite_normalized_score(task, np.asarray(cell.scores, np.float64))
    )
  order = [m for m in method_order if m in out] + sorted(set(out) - set(method_order))
  return {m: out[m] for m in order}


def grouped_bsuite_scores(
  rows: Iterable[Mapping[str, Any]], group_keys: Sequence[str], *, score_key: str = "score"
) -> dict[str, dict[str, np.ndarray]]:
  """{group: {'<task> eps=<epsilon>': normalised scores of its seeds}}, a group being the method and
  the values of `group_keys` (e.g. 'QRr load_fraction=0.1'); for the analyses' runs."""
  rows = list(rows)
  keys = ("method", *group_keys)
  labelled = [
    {**r, "group": " ".join(_task_part(k, r[k]) if k != "method" else str(r[k]) for k in keys)}
    for r in rows
    if all(k in r for k in keys)
  ]
  raw = scores_from_rows(labelled, method_key="group", task_keys=("task", "epsilon"), score_key=score_key)
  return {
    g: {t: np.asarray(bsuite_normalized_score(t.split(" ")[0], v)) for t, v in tasks.items()}
    for g, tasks in raw.items()
  }


def _task_part(key: str, value: Any) -> str:
  if key in ("task", "game"):
    return str(value)
  if key == "epsilon":
    key = "eps"
  try:
    return f"{key}={float(value):g}"
  except (TypeError, ValueError):
    return f"{key}={value}"


# ------------------------------------------------------------------------------------------------
# Point estimates (rows of a batch: every function takes pooled runs [..., N] and task ids [N]).


def _iqm(pooled: np.ndarray) -> np.ndarray:
  n = pooled.shape[-1]
  cut = int(0.25 * n)
  return np.mean(np.sort(pooled, axis=-1)[..., cut : n - cut], axis=-1)


def _task_means(pooled: np.ndarray, task_of: np.ndarray, num_tasks: int) -> np.ndarray:
  return np.stack([np.mean(pooled[..., task_of == t], axis=-1) for t in range(num_tasks)], axis=-1)


def _metrics(pooled: np.ndarray, task_of: np.ndarray, num_tasks: int, gamma: float) -> np.ndarray:
  """[..., 4]: IQM, median, mean, optimality gap of pooled runs [..., N]."""
  means = _task_means(pooled, task_of, num_tasks)
  return np.stack(
    [
      _iqm(pooled),
      np.median(means, axis=-1),
      np.mean(means, axis=-1),
      gamma - np.mean(np.minimum(pooled, gamma), axis=-1),
    ],
    axis=-1,
  )


def _pool(tasks: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
  pooled = np.concatenate([tasks[t] for t in tasks])
  task_of = np.concatenate([np.full(len(tasks[t]), j) for j, t in enumerate(tasks)])
  return pooled, task_of


def iqm(scores: Scores | np.ndarray) -> float:
  """Interquartile mean of the pooled runs (25% trimmed from each end, scipy's trim_mean)."""
  return float(_iqm(_pool(as_tasks(scores))[0]))


def median(scores: Scores | np.ndarray) -> float:
  """Median over tasks of the per-task mean over runs."""
  return aggregate_metrics(scores)["median"]


def mean(scores: Scores | np.ndarray) -> float:
  """Mean over tasks of the per-task mean over runs."""
  return aggregate_metrics(scores)["mean"]


def optimality_gap(scores: Scores | np.ndarray, gamma: float = 1.0) -> float:
  """gamma - mean over the pooled runs of min(score, gamma)."""
  return aggregate_metrics(scores, gamma=gamma)["optimality_gap"]


def aggregate_metrics(scores: Scores | np.ndarray, gamma: float = 1.0) -> dict[str, float]:
  """{IQM, median, mean, optimality_gap} of one method's runs."""
  tasks = as_tasks(scores)
  pooled, task_of = _pool(tasks)
  values = _metrics(pooled, task_of, len(tasks), gamma)
  return {name: float(v) for name, v in zip(METRICS, values)}


def _task_probability(x: np.ndarray, y: np.ndarray) -> np.ndarray:
  """(1 / (m n)) sum_ij 1{x_i > y_j} + 1/2 1{x_i = y_j} for x [..., m], y [..., n]."""
  xi, yj = x[..., :, None], y[..., None, :]
  return np.mean((xi > yj) + 0.5 * (xi == yj), axis=(-2, -1))


def _common_tasks(x: Mapping[str, np.ndarray], y: Mapping[str, np.ndarray], names: str) -> list[str]:
  common = [t for t in x if t in y]
  if not common:
    raise errors.ConfigError(
      f"probability of improvement {names}: the two methods share no task ({sorted(x)} against {sorted(y)})"
    )
  return common


def probability_of_improvement(scores_x: Scores | np.ndarray, scores_y: Scores | np.ndarray) -> float:
  """P(X > Y): the mean over common tasks of the Mann-Whitney U statistic of X's runs over Y's / (m n)."""
  x, y = as_tasks(scores_x, "scores_x"), as_tasks(scores_y, "scores_y")
  common = _common_tasks(x, y, "X > Y")
  return float(np.mean([_task_probability(x[t], y[t]) for t in common]))


# ------------------------------------------------------------------------------------------------
# Stratified bootstrap


def _resample(rng: np.random.Generator, runs: np.ndarray, reps: int) -> np.ndarray:
  """[reps, n]: each row n draws with replacement from the n runs of one task."""
  return runs[rng.integers(len(runs), size=(reps, len(runs)))]


def _interval(replicates: np.ndarray, confidence: float) -> tuple[np.ndarray, np.ndarray]:
  if not 0.0 < confidence < 1.0:
    raise errors.ConfigError(f"confidence must lie in (0, 1); found {confidence}")
  tail = 100.0 * (1.0 - confidence) / 2.0
  low, high = np.percentile(replicates, [tail, 100.0 - tail], axis=0)
  return low, high


def _check_reps(reps: int) -> int:
  if not isinstance(reps, (int, np.integer)) or reps < 1:
    raise errors.ConfigError(f"bootstrap reps must be a positive int; found {reps!r}")
  return int(reps)


def aggregate_intervals(
  scores: Scores | np.ndarray,
  *,
  gamma: float = 1.0,
  reps: int = DEFAULT_REPS,
  confidence: float = DEFAULT_CONFIDENCE,
  seed: int = 0,
) -> dict[str, Estimate]:
  """{IQM, median, mean, optimality_gap: Estimate}: point estimates with stratified bootstrap intervals.

  The four metrics share each replicate's draw.
  """
  tasks = as_tasks(scores)
  reps = _check_reps(reps)
  rng = np.random.default_rng(seed)
  pooled, task_of = _pool(tasks)
  sample = np.concatenate([_resample(rng, tasks[t], reps) for t in tasks], axis=1)
  low, high = _interval(_metrics(sample, task_of, len(tasks), gamma), confidence)
  point = _metrics(pooled, task_of, len(tasks), gamma)
  return {name: Estimate(float(point[i]), float(low[i]), float(high[i])) for i, name in enumerate(METRICS)}


def probability_of_improvement_interval(
  scores_x: Scores | np.ndarray,
  scores_y: Scores | np.ndarray,
  *,
  reps: int = DEFAULT_REPS,
  confidence: float = DEFAULT_CONFIDENCE,
  seed: int = 0,
) -> Estimate:
  """P(X > Y) with its interval; X's and Y's runs are resampled independently within each task."""
  x, y = as_tasks(scores_x, "scores_x"), as_tasks(scores_y, "scores_y")
  common = _common_tasks(x, y, "X > Y")
  reps = _check_reps(reps)
  rng = np.random.default_rng(seed)
  replicates = np.zeros(reps)
  for t in common:
    replicates += _task_probability(_resample(rng, x[t], reps), _resample(rng, y[t], reps))
  low, high = _interval(replicates / len(common), confidence)
  point = np.mean([_task_probability(x[t], y[t]) for t in common])
  return Estimate(float(point), float(low), float(high))


@dataclasses.dataclass(frozen=True)
class Profile:
  """A performance profile: fraction[i] of the pooled runs score above taus[i], in [low[i], high[i]]."""

  taus: np.ndarray
  fraction: np.ndarray
  low: np.ndarray
  high: np.ndarray


def performance_profile(
  scores: Scores | np.ndarray,
  taus: Sequence[float],
  *,
  reps: int = DEFAULT_REPS,
  confidence: float = DEFAULT_CONFIDENCE,
  seed: int = 0,
) -> Profile:
  """The share of runs with score > tau for each tau, with stratified bootstrap intervals."""
  tasks = as_tasks(scores)
  reps = _check_reps(reps)
  taus = np.asarray(taus, np.float64).reshape(-1)
  rng = np.random.default_rng(seed)
  pooled, _ = _pool(tasks)
  sample = np.concatenate([_resample(rng, tasks[t], reps) for t in tasks], axis=1)
  above = lambda runs: np.mean(runs[..., None, :] > taus[:, None], axis=-1)
  low, high = _interval(above(sample), confidence)
  return Profile(taus, above(pooled), low, high)


def default_taus(per_method: Mapping[str, Scores], num: int = 101) -> np.ndarray:
  """`num` thresholds evenly spaced from the lowest to the highest score of any run."""
  pooled = np.concatenate([_pool(as_tasks(s, m))[0] for m, s in per_method.items()])
  return np.linspace(float(pooled.min()), float(pooled.max()), num)


# ------------------------------------------------------------------------------------------------
# Reports


AGGREGATE_HEADER = (
  "method",
  "tasks",
  "runs",
  "IQM",
  "IQM_low",
  "IQM_high",
  "median",
  "median_low",
  "median_high",
  "mean",
  "mean_low",
  "mean_high",
  "optimality_gap",
  "optimality_gap_low",
  "optimality_gap_high",
)
IMPROVEMENT_HEADER = ("X", "Y", "tasks", "P(X>Y)", "low", "high")


def present_pairs(methods: Iterable[str], pairs: Sequence[tuple[str, str]] = DEFAULT_PAIRS) -> list[tuple[str, str]]:
  """The pairs whose two methods are both among `methods`."""
  names = set(methods)
  return [(x, y) for x, y in pairs if x in names and y in names and x != y]


def aggregate_rows(
  per_method: Mapping[str, Scores],
  *,
  gamma: float = 1.0,
  reps: int = DEFAULT_REPS,
  confidence: float = DEFAULT_CONFIDENCE,
  seed: int = 0,
) -> list[dict[str, Any]]:
  """One row per method (AGGREGATE_HEADER's columns)."""
  rows = []
  for method, scores in per_method.items():
    tasks = as_tasks(scores, method)
    est = aggregate_intervals(tasks, gamma=gamma, reps=reps, confidence=confidence, seed=seed)
    row: dict[str, Any] = {"method": method, "tasks": len(tasks), "runs": sum(len(v) for v in tasks.values())}
    for name in METRICS:
      row[name], row[f"{name}_low"], row[f"{name}_high"] = est[name].value, est[name].low, est[name].high
    rows.append(row)
  return rows


def improvement_rows(
  per_method: Mapping[str, Scores],
  pairs: Sequence[tuple[str, str]],
  *,
  reps: int = DEFAULT_REPS,
  confidence: float = DEFAULT_CONFIDENCE,
  seed: int = 0,
) -> list[dict[str, Any]]:
  """One row per pair (X, Y) present in `per_method` (IMPROVEMENT_HEADER's columns)."""
  rows = []
  for x, y in present_pairs(per_method, pairs):
    sx, sy = as_tasks(per_method[x], x), as_tasks(per_method[y], y)
    est = probability_of_improvement_interval(sx, sy, reps=reps, confidence=confidence, seed=seed)
    rows.append(
      {
        "X": x,
        "Y": y,
        "tasks": len(_common_tasks(sx, sy, f"{x} > {y}")),
        "P(X>Y)": est.value,
        "low": est.low,
        "high": est.high,
      }
    )
  return rows


def _fmt(v: Any) -> str:
  return f"{v:.4g}" if isinstance(v, float) else str(v)


def markdown(
  aggregates: Sequence[Mapping[str, Any]],
  improvements: Sequence[Mapping[str, Any]],
  *,
  confidence: float = DEFAULT_CONFIDENCE,
  gamma: float = 1.0,
  score_label: str = "score",
) -> str:
  """The aggregate table, then the probability-of-improvement table, as Markdown."""
  pct = f"{100 * confidence:g}%"
  lines = [
    f"Aggregates of {score_label} over runs (seeds x tasks), {pct} stratified bootstrap "
    f"intervals over runs; optimality gap below gamma = {gamma:g}.",
    "",
    "| method | tasks | runs | IQM | median | mean | optimality gap |",
    "|---|---|---|---|---|---|---|",
  ]
  for r in aggregates:
    cells = [f"{r[m]:.3g} [{r[m + '_low']:.3g}, {r[m + '_high']:.3g}]" for m in METRICS]
    lines.append(f"| {r['method']} | {r['tasks']} | {r['runs']} | " + " | ".join(cells) + " |")
  if improvements:
    lines += [
      "",
      f"Probability of improvement P(X > Y) with {pct} intervals:",
      "",
      "| X | Y | tasks | P(X > Y) |",
      "|---|---|---|---|",
    ]
    for r in improvements:
      lines.append(f"| {r['X']} | {r['Y']} | {r['tasks']} | {r['P(X>Y)']:.3g} [{r['low']:.3g}, {r['high']:.3g}] |")
  return "\n".join(lines) + "\n"


def _csv(header: Sequence[str], rows: Iterable[Mapping[str, Any]]) -> str:
  lines = [",".join(header)]
  for r in rows:
    lines.append(",".join(_csv_cell(_fmt(r[h]) if isinstance(r[h], float) else str(r[h])) for h in header))
  return "\n".join(lines) + "\n"


def _csv_cell(text: str) -> str:
  return f'"{text}"' if ("," in text or '"' in text) else text


def performance_profile_figure(
  path: str | Path, profiles: Mapping[str, Profile], *, xlabel: str = "score (tau)", title: str = ""
) -> Path:
  """Fraction of runs with score > tau against tau, one line and shaded interval per method."""
  import matplotlib  # a plotting dependency, only for the figure

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # after choosing the backend

  path = Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  fig, ax = plt.subplots(figsize=(6.0, 4.0))
  for i, (method, p) in enumerate(profiles.items()):
    color = plt.get_cmap("tab10")(i % 10)
    ax.plot(p.taus, p.fraction, label=method, color=color, linestyle="-" if i < 10 else "--")
    ax.fill_between(p.taus, p.low, p.high, color=color, alpha=0.2, linewidth=0)
  ax.set_xlabel(xlabel)
  ax.set_ylabel("fraction of runs with score > tau")
  ax.set_ylim(-0.02, 1.02)
  if title:
    ax.set_title(title)
  ax.grid(alpha=0.3)
  ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
  fig.tight_layout()
  figures.save(fig, path, dpi=120)
  return path


def write_report(
  out_dir: str | Path,
  per_method: Mapping[str, Scores],
  *,
  gamma: float = 1.0,
  pairs: Sequence[tuple[str, str]] = DEFAULT_PAIRS,
  taus: Sequence[float] | None = None,
  reps: int = DEFAULT_REPS,
  confidence: float = DEFAULT_CONFIDENCE,
  seed: int = 0,
  prefix: str = "aggregates",
  score_label: str = "normalised score",
  figure_dir: str | Path | None = None,
) -> dict[str, Path]:
  """Writes <prefix>.{csv,md}, <prefix>_improvement.csv, <prefix>_profile.csv under out_dir and the
  performance-profile figure <figure_dir or out_dir>/<prefix>_profile.png; returns their paths."""
  out = Path(out_dir)
  per_method = {m: as_tasks(s, m) for m, s in per_method.items()}
  if not per_method:
    return {}
  aggregates = aggregate_rows(per_method, gamma=gamma, reps=reps, confidence=confidence, seed=seed)
  improvements = improvement_rows(per_method, pairs, reps=reps, confidence=confidence, seed=seed)
  taus = default_taus(per_method) if taus is None else np.asarray(taus, np.float64)
  profiles = {
    m: performance_profile(s, taus, reps=reps, confidence=confidence, seed=seed) for m, s in per_method.items()
  }
  paths = {
    "aggregates_csv": rbve_io.atomic_write(out / f"{prefix}.csv", _csv(AGGREGATE_HEADER, aggregates)),
    "aggregates_md": rbve_io.atomic_write(
      out / f"{prefix}.md",
      markdown(aggregates, improvements, confidence=confidence, gamma=gamma, score_label=score_label),
    ),
    "improvement_csv": rbve_io.atomic_write(out / f"{prefix}_improvement.csv", _csv(IMPROVEMENT_HEADER, improvements)),
  }
  profile_rows = [
    {"method": m, "tau": float(t), "fraction": float(f), "low": float(lo), "high": float(hi)}
    for m, p in profiles.items()
    for t, f, lo, hi in zip(p.taus, p.fraction, p.low, p.high)
  ]
  paths["profile_csv"] = rbve_io.atomic_write(
    out / f"{prefix}_profile.csv", _csv(("method", "tau", "fraction", "low", "high"), profile_rows)
  )
  paths["profile_png"] = performance_profile_figure(
    Path(figure_dir or out) / f"{prefix}_profile.png", profiles, xlabel=f"{score_label} (tau)"
  )
  return paths
