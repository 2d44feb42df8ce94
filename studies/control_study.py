"""The control-suite study: the paper's agents on generated dm-control data (docs/control.md).

  rbve experiment control --preset tiny|reduced|paper --out DIR [--launcher local|ray]
                          [--tasks ...] [--methods ...] [--epsilons ...] [--seeds ...] [--list]

1. datasets: one per (task, epsilon, seed), generated on first use and cached under
   DATA_ROOT/control-<source> (DATA_ROOT: --data-root or $RBVE_CACHE/datasets). `reduced` and
   `paper` use the appendix-C.1 recipe of rbve.datasets.control_behaviour (an online DQN on joint
   action bins, its checkpoints played with epsilon noise, 10% kept; one training run per (task,
   seed) writes every epsilon); `tiny` plays the uniform random policy with epsilon noise, so a test
   needs no behaviour training;
2. runs: every method x setting x dataset x seed through run_experiment (loader 'rlu_control': the
   paper's agents through the decoupled discretised head, CRR and TD3BC as actor-critics at their
   papers' learning rates), evaluated in the noise-free task with the preset's episode length; a
   run's score is the mean evaluation return over the final `score_window` share of training;
3. outputs under DIR: runs.csv, table.md (method x (task, epsilon), mean ± standard error over seeds
   of the best setting), figures/control_score_vs_epsilon_<task>.png, sweep.json, and
   aggregates.{md,csv}, aggregates_improvement.csv, aggregates_profile.csv,
   figures/aggregates_profile.png of the returns normalised by the episode length (return / T in
   [0, 1]: the suite's reward is in [0, 1] per step). A rerun skips the runs already finished.

Presets: `tiny` (tests: 1 task, 2 agents, 1 noise level, 1 seed, 200 updates, 100-step episodes),
`reduced` (2 tasks x 8 agents x 3 noise levels x 2 seeds, 1000-step episodes; 9 min 19 s on 2 CPU
cores with Ray, datasets included, measured in docs/control.md), `paper` (2 tasks x
12 agents x 3 noise levels x 5 seeds, 500k updates).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import json
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from rbve import errors
from rbve.datasets import bsuite_generation as gen
from rbve.datasets import control_behaviour, control_generation
from rbve.environments import control_envs
from rbve.experiments import evaluation as evaluation_lib
from rbve.experiments import sweeps
from rbve.experiments.config import ExperimentConfig
from rbve.experiments.run import run_experiment
from rbve.experiments.sweeps import RunSpec
from rbve.launch import local, ray_sweep
from rbve.studies import figures, statistics, study_command, tables

LAUNCHERS = ("local", "ray")
METHODS: tuple[str, ...] = ("B", "BR", "BRr", "Q", "QR", "QRr", "DDQN", "CQL", "MC", "BC", "CRR", "TD3BC")
# Methods trained at their own paper's learning rate instead of the preset's (the preset's batch size
# applies to every method): TD3+BC 3e-4 (Fujimoto & Gu, 2021), CRR 1e-4 (docs/decisions/0114).
OWN_LEARNING_RATES: dict[str, tuple[float, ...]] = {"TD3BC": (3e-4,), "CRR": (1e-4,)}
TASKS: tuple[str, ...] = ("cartpole_swingup", "point_mass_easy")
FIGURE_PREFIX = "control_score_vs_epsilon"


@dataclasses.dataclass(frozen=True)
class ControlPreset:
  """What the control study runs. policy: 'random' (uniform, with epsilon noise; `episodes` played
  and all written) or 'dqn' (control_behaviour's recipe with `behaviour`)."""

  name: str
  num_steps: int
  eval_every: int
  eval_episodes: int
  episode_steps: int = control_envs.EPISODE_STEPS
  batch_size: int = 128
  score_window: float = 0.5
  tasks: tuple[str, ...] = TASKS
  methods: tuple[str, ...] = METHODS
  epsilons: tuple[float, ...] = control_behaviour.EPSILONS
  seeds: tuple[int, ...] = (0,)
  learning_rates: tuple[float, ...] = (1e-4,)
  coefficients: tuple[float, ...] = (0.05,)  # ranking 0.05; CQL takes sweeps.SINGLE_COEFFICIENT
  policy: str = "dqn"
  episodes: int = 0  # random policy only
  behaviour: control_behaviour.BehaviourSettings = control_behaviour.REDUCED

  def replace(self, **changes: Any) -> "ControlPreset":
    return dataclasses.replace(self, **changes)

  @property
  def source(self) -> str:
    """Names the data recipe (the cache folder): same name, same datasets."""
    if self.policy == "random":
      return f"random-ep{self.episodes}-T{self.episode_steps}"
    settings = dataclasses.replace(self.behaviour, episode_steps=self.episode_steps)
    digest = hashlib.sha1(json.dumps(dataclasses.asdict(settings), sort_keys=True, default=str).encode()).hexdigest()[
      :8
    ]
    return f"dqn-{digest}"


TINY = ControlPreset(
  name="tiny",
  num_steps=200,
  eval_every=100,
  eval_episodes=2,
  episode_steps=100,
  batch_size=32,
  tasks=("cartpole_swingup",),
  methods=("B", "BR"),
  epsilons=(0.25,),
  seeds=(0,),
  policy="random",
  episodes=6,
)
# 2 cores: 8 agents x 2 tasks x 3 noise levels x 2 seeds = 96 runs of 5,000 updates, evaluated at
# 2,500 and 5,000 (5 episodes of 1000 steps each), on the REDUCED behaviour data; 9 min 19 s on 2 cores
# with Ray, datasets included (docs/control.md).
REDUCED = ControlPreset(
  name="reduced",
  num_steps=5_000,
  eval_every=2_500,
  eval_episodes=5,
  seeds=(0, 1),
  methods=("B", "BR", "BRr", "QR", "QRr", "DDQN", "CQL", "BC"),
)
PAPER = ControlPreset(
  name="paper",
  num_steps=500_000,
  eval_every=50_000,
  eval_episodes=10,
  score_window=0.1,
  seeds=(0, 1, 2, 3, 4),
  behaviour=control_behaviour.BehaviourSettings(training_episodes=200, checkpoints=5, episodes_per_checkpoint=100),
)
PRESETS: dict[str, ControlPreset] = {"tiny": TINY, "reduced": REDUCED, "paper": PAPER}


def get_preset(name: str) -> ControlPreset:
  if name not in PRESETS:
    raise errors.ConfigError(f"--preset {name!r} unknown: expected one of {sorted(PRESETS)}")
  return PRESETS[name]


def make_runs(
  preset: ControlPreset,
  *,
  tasks: Sequence[str] | None = None,
  methods: Sequence[str] | None = None,
  epsilons: Sequence[float] | None = None,
  seeds: Sequence[int] | None = None,
) -> list[RunSpec]:
  """methods x (lr x coefficient) x tasks x epsilons x seeds, in that nesting order. The study
  name holds the data source and episode length, so the run ids differ when they do."""
  tasks = tuple(tasks or preset.tasks)
  methods = tuple(methods or preset.methods)
  epsilons = tuple(epsilons) if epsilons else preset.epsilons
  seeds = tuple(seeds) if seeds else preset.seeds
  for t in tasks:
    control_envs.split_task(t)  # a ConfigError naming the suite's tasks
  for m in methods:
    if m not in METHODS:
      raise errors.ConfigError(
        f"--methods: {m!r} has no float-action form in this study; expected names from {METHODS}"
      )
  grid = sweeps.Preset(
    name=preset.name, num_steps=preset.num_steps, learning_rates=preset.learning_rates, coefficients=preset.coefficients
  )
  study = f"control:{preset.source}"
  return [
    RunSpec.of(
      preset,
      study=study,
      method=m,
      task=t,
      epsilon=float(e),
      seed=int(s),
      learning_rate=lr,
      coefficient=c,
      dataset_fraction=preset.behaviour.fraction,
    )
    for m in methods
    for lr, c in sweeps.method_grid(m, _grid_of(m, grid))
    for t in tasks
    for e in epsilons
    for s in seeds
  ]


def _grid_of(method: str, grid: sweeps.Preset) -> sweeps.Preset:
  """The sweep grid of `method`: the preset's, with its own learning rates where it has them."""
  if method in OWN_LEARNING_RATES:
    return dataclasses.replace(grid, learning_rates=OWN_LEARNING_RATES[method])
  return grid


# ------------------------------------------------------------------------------------------------
# Datasets


def data_base(preset: ControlPreset, data_root: str | None = None) -> Path:
  return (Path(data_root) if data_root else gen.cache_root()) / f"control-{preset.source}"


def dataset_path(preset: ControlPreset, task: str, epsilon: float, seed: int, data_root: str | None = None) -> Path:
  d, t = control_envs.split_task(task)
  return data_base(preset, data_root) / control_behaviour.dataset_name(d, t, epsilon, seed)


def ensure_datasets(
  preset: ControlPreset, task: str, seed: int, epsilons: Sequence[float], data_root: str | None = None
) -> list[str]:
  """Generates (once) the datasets of (task, seed) at `epsilons`; returns their paths."""
  d, t = control_envs.split_task(task)
  paths = [dataset_path(preset, task, e, seed, data_root) for e in epsilons]
  missing = [(e, p) for e, p in zip(epsilons, paths) if not gen.is_complete(p)]
  if not missing:
    return [str(p) for p in paths]
  for _, p in missing:
    gen.remove_stale_temporaries(p)
  if preset.policy == "random":
    for e, p in missing:
      control_generation.generate_control_dataset(
        d,
        t,
        preset.episodes,
        p,
        policy="random",
        epsilon=e,
        seed=seed,
        episode_steps=preset.episode_steps,
        overwrite=p.exists(),
      )
  else:  # one behaviour training writes every missing noise level
    settings = dataclasses.replace(preset.behaviour, episode_steps=preset.episode_steps)
    control_behaviour.generate_behaviour_datasets(
      d,
      t,
      None,
      seed=seed,
      epsilons=[e for e, _ in missing],
      settings=settings,
      overwrite=True,
      outs=[p for _, p in missing],
    )
  return [str(p) for p in paths]


def prepare_datasets(preset: ControlPreset, specs: Sequence[RunSpec], *, launcher: str, data_root: str | None) -> None:
  """Every dataset the runs need, before training (one task per (task, seed) under Ray)."""
  groups: dict[tuple[str, int], set[float]] = {}
  for s in specs:
    groups.setdefault((s.task, s.seed), set()).add(s.epsilon)
  items = [(task, seed, tuple(sorted(eps))) for (task, seed), eps in sorted(groups.items())]
  items = [i for i in items if not all(gen.is_complete(dataset_path(preset, i[0], e, i[1], data_root)) for e in i[2])]
  fn = functools.partial(_ensure_item, preset, data_root=data_root)
  if items and launcher == "ray":
    ray_sweep.map_tasks(fn, items, desc="datasets")
  else:
    for item in items:
      print(f"[datasets] generating {item[0]} seed={item[1]} eps={list(item[2])} ({preset.source})", flush=True)
      fn(item)


def _ensure_item(
  preset: ControlPreset, item: tuple[str, int, tuple[float, ...]], *, data_root: str | None
) -> list[str]:
  task, seed, epsilons = item
  return ensure_datasets(preset, task, seed, epsilons, data_root)


# ------------------------------------------------------------------------------------------------
# One run


def experiment_config(spec: RunSpec, preset: ControlPreset, run_dir: Path, dataset: str) -> Any:
  d, t = control_envs.split_task(spec.task)
  return ExperimentConfig(
    **spec.experiment_fields(run_dir),
    dataset=dataset,
    loader="rlu_control",
    task=f"{control_envs.CONTROL_PREFIX}{d}/{t}",
    task_kwargs={"episode_steps": preset.episode_steps},
    progress=False,
  )


def run_spec(spec: RunSpec, run_dir: Path, *, preset: ControlPreset, data_root: str | None = None) -> dict[str, Any]:
  """Trains and evaluates one run; its metrics (score: the final-window mean return)."""
  dataset = ensure_datasets(preset, spec.task, spec.seed, (spec.epsilon,), data_root)[0]
  t0 = time.perf_counter()
  result = run_experiment(experiment_config(spec, preset, Path(run_dir), dataset))
  return {
    **evaluation_lib.protocol_metrics(result.evaluations, spec.num_steps, spec.score_window),
    "episode_steps": preset.episode_steps,
    "data_source": preset.source,
    "train_wall_s": round(time.perf_counter() - t0, 3),
  }


# ------------------------------------------------------------------------------------------------
# The study


def normalised_scores(rows: Sequence[dict[str, Any]], episode_steps: int) -> dict[str, dict[str, np.ndarray]]:
  """{method: {'<task> eps=<epsilon>': return / episode_steps of its seeds}} at the table's best
  setting per cell (a control-suite return is in [0, T])."""
  chosen = tables.best_settings(tables.cell_stats(rows), "cell")
  out: dict[str, dict[str, np.ndarray]] = {}
  for (method, task, eps), cell in sorted(chosen.items()):
    out.setdefault(method, {})[f"{task} eps={eps:g}"] = np.asarray(cell.scores, np.float64) / episode_steps
  order = [m for m in METHODS if m in out] + sorted(set(out) - set(METHODS))
  return {m: out[m] for m in order}


def write_outputs(out: Path, episode_steps: int) -> tuple[Path | None, list[Path]]:
  csv_path = out / "runs.csv"
  rows = tables.read_rows(csv_path) if csv_path.exists() else []
  if not rows:
    return None, []
  table_path = out / "table.md"
  tables.write_table(csv_path, table_path, select="cell", method_order=METHODS)
  figs = figures.score_vs_epsilon(rows, out / "figures", select="cell", method_order=METHODS, prefix=FIGURE_PREFIX)
  report = statistics.write_report(
    out,
    normalised_scores(rows, episode_steps),
    gamma=1.0,
    score_label=f"return / {episode_steps}",
    figure_dir=out / "figures",
  )
  figs += [report["profile_png"]] if report else []
  return table_path, figs


def run_study(
  preset: ControlPreset,
  specs: Sequence[RunSpec],
  out: str | Path,
  *,
  launcher: str = "local",
  ray_address: str | None = None,
  num_cpus: int | None = None,
  data_root: str | None = None,
  progress: bool = True,
) -> study_command.StudyResult:
  """Datasets, then every unfinished run on `launcher`, then the table, aggregates and figures."""
  if launcher not in LAUNCHERS:
    raise errors.ConfigError(f"--launcher {launcher!r}: expected one of {LAUNCHERS}")
  out = Path(out)
  out.mkdir(parents=True, exist_ok=True)
  t0 = time.perf_counter()
  pending = local.ResultsStore(out).pending(specs)
  fn = functools.partial(run_spec, preset=preset, data_root=data_root)
  if launcher == "ray" and pending:
    started = ray_sweep.init_ray(ray_address, num_cpus)
    try:
      prepare_datasets(preset, pending, launcher=launcher, data_root=data_root)
      res = ray_sweep.run_sweep(specs, fn, out, progress=progress, shutdown=False)
    finally:
      if started:
        import ray  # optional dependency, only under --launcher ray

        ray.shutdown()
  else:
    if pending:
      prepare_datasets(preset, pending, launcher=launcher, data_root=data_root)
    res = local.run_sweep(specs, fn, out, progress=progress)
  table_path, figs = write_outputs(out, preset.episode_steps)
  return study_command.StudyResult.of_sweep(out, res, len(specs), t0, table_path=table_path, figures=figs)


# ------------------------------------------------------------------------------------------------
# CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.description = (
    "The paper's agents on generated control-suite data (docs/control.md). Presets: tiny (tests, "
    "under a minute, random-policy data), reduced (2 tasks x 8 agents x 3 noise levels x 2 seeds, "
    "5,000 updates; about 10 minutes on 2 CPU cores with Ray, datasets included), paper (12 agents, 5 seeds, "
    "500k updates)."
  )
  parser.add_argument("--preset", choices=sorted(PRESETS), default="reduced")
  parser.add_argument("--out", default=None, help="output directory (runs.csv, table.md, figures/)")
  parser.add_argument(
    "--launcher",
    choices=LAUNCHERS,
    default="local",
    help="local: one process; ray: Ray tasks (local Ray, or --ray-address)",
  )
  ray_sweep.add_ray_arguments(parser)
  parser.add_argument(
    "--tasks", nargs="+", default=None, help=f"control tasks (config names), default: the preset's ({' '.join(TASKS)})"
  )
  parser.add_argument("--methods", nargs="+", default=None, help=f"from {' '.join(METHODS)}")
  parser.add_argument("--epsilons", nargs="+", type=float, default=None)
  parser.add_argument("--seeds", nargs="+", type=int, default=None)
  parser.add_argument("--num-steps", type=int, default=None, help="override the preset's updates")
  parser.add_argument("--data-root", default=None, help="dataset cache root (default $RBVE_CACHE/datasets)")
  parser.add_argument("--list", action="store_true", help="print the run list and exit")
  parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
  preset = get_preset(args.preset)
  if args.num_steps is not None:
    preset = preset.replace(num_steps=int(args.num_steps))
  specs = make_runs(preset, tasks=args.tasks, methods=args.methods, epsilons=args.epsilons, seeds=args.seeds)
  if args.list:
    return study_command.print_run_list(specs)
  if not args.out:
    raise errors.ConfigError("--out: required unless --list (the study's output directory)")
  out = study_command.start(args.out, preset, args, specs)
  print(f"control study, preset {preset.name}: {len(specs)} runs -> {out}", flush=True)
  res = run_study(preset, specs, out, **study_command.launch_options(args), data_root=args.data_root)
  if res.table_path is not None:
    print(res.table_path.read_text())
    if (out / "aggregates.md").exists():
      print((out / "aggregates.md").read_text())
  figures = ", ".join(str(p) for p in res.figures)
  return study_command.finish(res, f"CSV {res.csv_path}, table {res.table_path}, figures {figures}")
