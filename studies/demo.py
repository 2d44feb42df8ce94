"""`rbve demo`: the README's main job.

Uses the embedded default dataset (bsuite catch recorded from an online DQN's training, 10% of its
episodes, generated on first use and cached by bsuite_generation.ensure_dataset), trains
B, BR, BRr, QRr, DDQN, CQL and BC on it briefly and prints their evaluation scores beside a random
policy's, with the over-estimation error of section 3.2, as a table. The table is also written to
<workdir>/demo_results.csv and .md; every number in it comes from the runs' eval.csv rows.

Each agent's run lives in <workdir>/<agent>_seed<seed>_steps<steps>/, so running the demo again
reuses finished runs (and resumes interrupted ones) instead of training again.
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from rbve import environments
from rbve import io as rbve_io
from rbve.agents.actors import EvaluatorActor, random_policy
from rbve.agents.config import AGENTS, agent_config
from rbve.datasets import bsuite_generation
from rbve.errors import ConfigError
from rbve.experiments.config import ExperimentConfig
from rbve.experiments.evaluation import evaluation_seed
from rbve.experiments.run import run_experiment

DEFAULT_AGENTS: tuple[str, ...] = ("B", "BR", "BRr", "QRr", "DDQN", "CQL", "BC")
DEFAULT_STEPS = 5_000
DEFAULT_EVALS = 5  # evaluations per run (every steps / 5 updates)
DEFAULT_SCORE_WINDOW = 0.4  # score: mean over the evaluations in the last 40% of training
COLUMNS = ("agent", "score", "final_return", "overestimation_error", "value_error", "updates", "wall_s")


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument(
    "--steps", type=int, default=DEFAULT_STEPS, help=f"learner updates per agent (default {DEFAULT_STEPS})"
  )
  parser.add_argument(
    "--agents", default=",".join(DEFAULT_AGENTS), help=f"comma-separated agents (default {','.join(DEFAULT_AGENTS)})"
  )
  parser.add_argument("--workdir", default="runs/demo", help="runs, logs and the result table")
  parser.add_argument("--task", default="catch", help="bsuite task of the default dataset (catch)")
  parser.add_argument("--eval-episodes", type=int, default=20, help="episodes per evaluation")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def parse_agents(text: str) -> list[str]:

  agents = [a.strip() for a in text.split(",") if a.strip()]
  if not agents:
    raise ConfigError(f"--agents {text!r}: give at least one of {', '.join(AGENTS)}")
  for a in agents:
    agent_config(a)  # raises ConfigError naming the valid agents
  return agents


def random_baseline(task: str, seed: int, steps: Sequence[int], episodes: int) -> dict[str, Any]:
  """A uniformly random policy evaluated with the same seeds as the agents' scored evaluations."""

  factory = environments.environment_factory(task)
  num_actions = int(factory(0).action_spec().num_values)
  actor = EvaluatorActor(random_policy(num_actions), factory)
  returns = [actor.run_episodes(None, episodes, seed=evaluation_seed(seed, s)).mean_return for s in steps]
  return {
    "agent": "random",
    "score": sum(returns) / len(returns),
    "final_return": returns[-1],
    "overestimation_error": float("nan"),
    "value_error": float("nan"),
    "updates": 0,
    "wall_s": float("nan"),
  }


def _cell(value: Any) -> str:
  if isinstance(value, float):
    if value != value:  # NaN
      return "-"
    return f"{value:.3f}" if abs(value) < 1e4 else f"{value:.3g}"
  return str(value)


def format_table(rows: Sequence[dict[str, Any]]) -> str:
  """A plain-text table (also valid Markdown) of the demo rows."""
  header = ["agent", "score", "final return", "over-estimation", "value error", "updates", "wall s"]
  body = [[_cell(r[c]) for c in COLUMNS] for r in rows]
  widths = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(header)]
  line = lambda cells: (
    "| " + " | ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths))) + " |"
  )
  sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
  return "\n".join([line(header), sep] + [line(b) for b in body])


def _write_results(workdir: Path, rows: Sequence[dict[str, Any]], table: str, note: str) -> None:
  buffer = io.StringIO()
  writer = csv.DictWriter(buffer, fieldnames=list(COLUMNS), lineterminator="\n")
  writer.writeheader()
  for r in rows:
    writer.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items() if k in COLUMNS})
  files = (("demo_results.csv", buffer.getvalue()), ("demo_results.md", table + "\n\n" + note + "\n"))
  for name, text in files:
    rbve_io.atomic_write(workdir / name, text)


def run(args: argparse.Namespace) -> int:
  # rbve.agents before TensorFlow: tfp (rlax -> distrax) breaks when TF was imported first.

  t0 = time.perf_counter()
  agents = parse_agents(args.agents)
  if args.steps < DEFAULT_EVALS or args.steps % DEFAULT_EVALS:
    raise ConfigError(
      f"--steps {args.steps}: must be a positive multiple of {DEFAULT_EVALS} (one "
      f"evaluation every steps/{DEFAULT_EVALS} updates), e.g. --steps 5000"
    )
  workdir = Path(args.workdir)
  workdir.mkdir(parents=True, exist_ok=True)
  progress = not args.no_progress
  print(f"rbve demo: the default {args.task} dataset (generated on first use, then cached)", flush=True)
  t_data = time.perf_counter()
  dataset = bsuite_generation.ensure_dataset(args.task, progress=progress)
  print(f"rbve demo: dataset {dataset} ready in {time.perf_counter() - t_data:.1f}s", flush=True)

  eval_every = args.steps // DEFAULT_EVALS
  rows: list[dict[str, Any]] = []
  scored_steps: list[int] = []
  for agent in agents:
    config = ExperimentConfig(
      agent=agent,
      dataset=str(dataset),
      task=args.task,
      num_steps=args.steps,
      eval_every=eval_every,
      eval_episodes=args.eval_episodes,
      score_window=DEFAULT_SCORE_WINDOW,
      seed=args.seed,
      workdir=str(workdir / f"{agent}_seed{args.seed}_steps{args.steps}"),
      progress=progress,
      print_evaluations=False,
      tensorboard=False,
    )
    t_agent = time.perf_counter()
    result = run_experiment(config)
    wall = time.perf_counter() - t_agent
    start = (1.0 - DEFAULT_SCORE_WINDOW) * args.steps - 1e-9
    scored = [e for e in result.evaluations if e["step"] >= start]
    scored_steps = [int(e["step"]) for e in scored]
    rows.append(
      {
        "agent": agent,
        "score": result.final_score,
        "final_return": result.evaluations[-1]["mean_return"],
        "overestimation_error": result.final_overestimation,
        "value_error": sum(e["value_error"] for e in scored) / len(scored),
        "updates": result.final_step,
        "wall_s": wall,
      }
    )
    print(
      f"rbve demo: {agent:<5} score {result.final_score:+.3f}  over-estimation "
      f"{_cell(result.final_overestimation)}  ({wall:.1f}s)",
      flush=True,
    )
  rows.append(random_baseline(args.task, args.seed, scored_steps, args.eval_episodes))

  table = format_table(rows)
  note = (
    f"{args.task}, default dataset {dataset}; {args.steps} updates per agent, seed "
    f"{args.seed}; score = mean return of the evaluations ({args.eval_episodes} episodes "
    f"each, evaluation epsilon 0.4**8) at steps {', '.join(map(str, scored_steps))}; "
    f"over-estimation error = mean over steps of max(Q - G, 0)^2 (section 3.2), value error "
    f"= mean Q - G; random: a uniformly random policy on the same evaluation seeds."
  )
  _write_results(workdir, rows, table, note)
  print()
  print(table)
  print()
  print(note)
  print(
    f"rbve demo: done in {time.perf_counter() - t0:.1f}s; table in "
    f"{workdir / 'demo_results.md'} and {workdir / 'demo_results.csv'}, per-run logs in "
    f"{workdir}/<agent>_*/logs/",
    flush=True,
  )
  sys.stdout.flush()
  return 0
