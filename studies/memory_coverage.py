"""The coverage study of the paper's figure 8, on the memory-chain testbed (rbve.environments.memory_envs).

  rbve experiment memory-coverage --out DIR [--agents BC R2D2 CQL B BR] [--epsilons 0 0.01 0.1 0.25]
      [--seeds 0 1 2] [--memory-length 10] [--episodes 1000] [--updates 2000] [--eval-every 500]
      [--eval-episodes 100] [--learning-rate 1e-3] [--batch-size 8] [--hidden 64]

For every epsilon and seed a dataset of the scripted memory policy run epsilon-greedy is generated
(cached), and every agent trains on it with the shared learner on whole-episode sequences (table 6:
minibatch 8 episodes, n = 5, target period 400, value rescaling; an MLP + LSTM network, the same for
all agents) and is evaluated in the noise-free environment (evaluation epsilon 0.4**8). A run's score
is the mean return of its last evaluation. Each run is a run of rbve.experiments.plan (a plan of one
member) with its run directory under DIR/runs/<agent>_eps<e>_seed<s> (run.json, logs, checkpoints:
`rbve evaluator`, `restore_agent` and a policy export read it). Outputs under DIR:
  runs.csv     one row per (agent, epsilon, seed): score, final loss, wall time
  curves.csv   one row per evaluation: agent, epsilon, seed, update, mean return
  coverage.png score against epsilon per agent (mean +- standard error over seeds)
  study.json   the arguments
A rerun skips the (agent, epsilon, seed) rows already in runs.csv.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any, Sequence

from rbve.agents import recurrent_agents as ra
from rbve.datasets import memory_generation
from rbve.environments import MEMORY_PREFIX
from rbve.errors import ConfigError
from rbve.experiments import plan as plan_lib
from rbve.experiments.config import ExperimentConfig
from rbve.experiments.logging import CsvLogger
from rbve.io import read_csv
from rbve.studies.figures import line_figure

DEFAULTS = dict(
  agents=("BC", "R2D2", "CQL", "B", "BR"),
  epsilons=(0.0, 0.01, 0.1, 0.25),
  seeds=(0, 1, 2),
  memory_length=10,
  episodes=1000,
  updates=2000,
  eval_every=500,
  eval_episodes=100,
  learning_rate=1e-3,
  batch_size=8,
  hidden=64,
  discount=0.99,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
  d = DEFAULTS
  parser.add_argument("--out", required=True, help="output directory")
  parser.add_argument("--agents", nargs="+", default=list(d["agents"]))
  parser.add_argument("--epsilons", nargs="+", type=float, default=list(d["epsilons"]))
  parser.add_argument("--seeds", nargs="+", type=int, default=list(d["seeds"]))
  parser.add_argument("--memory-length", type=int, default=d["memory_length"])
  parser.add_argument("--episodes", type=int, default=d["episodes"], help="episodes per dataset")
  parser.add_argument("--updates", type=int, default=d["updates"], help="learner updates per run")
  parser.add_argument("--eval-every", type=int, default=d["eval_every"])
  parser.add_argument("--eval-episodes", type=int, default=d["eval_episodes"])
  parser.add_argument("--learning-rate", type=float, default=d["learning_rate"])
  parser.add_argument("--batch-size", type=int, default=d["batch_size"])
  parser.add_argument("--hidden", type=int, default=d["hidden"], help="MLP, LSTM and head width")
  parser.add_argument("--discount", type=float, default=d["discount"])
  parser.add_argument("--data-root", default=None, help="dataset cache (default: the rbve cache)")


def run(args: argparse.Namespace) -> int:
  result = run_study(**{k: v for k, v in vars(args).items() if k in _KEYS})
  print(f"wrote {result['runs']} and {result['figure']}")
  return 0


_KEYS = (
  "out",
  "agents",
  "epsilons",
  "seeds",
  "memory_length",
  "episodes",
  "updates",
  "eval_every",
  "eval_episodes",
  "learning_rate",
  "batch_size",
  "hidden",
  "discount",
  "data_root",
)


def run_study(
  out: str | Path,
  *,
  agents: Sequence[str] = DEFAULTS["agents"],
  epsilons: Sequence[float] = DEFAULTS["epsilons"],
  seeds: Sequence[int] = DEFAULTS["seeds"],
  memory_length: int = DEFAULTS["memory_length"],
  episodes: int = DEFAULTS["episodes"],
  updates: int = DEFAULTS["updates"],
  eval_every: int = DEFAULTS["eval_every"],
  eval_episodes: int = DEFAULTS["eval_episodes"],
  learning_rate: float = DEFAULTS["learning_rate"],
  batch_size: int = DEFAULTS["batch_size"],
  hidden: int = DEFAULTS["hidden"],
  discount: float = DEFAULTS["discount"],
  data_root: str | None = None,
) -> dict[str, Path]:
  """Runs the study (see the module docstring); returns the paths it wrote."""
  for name in agents:
    if name not in ra.RECURRENT_AGENTS:
      raise ConfigError(
        f"--agents: unknown recurrent agent {name!r}; expected some of {', '.join(ra.RECURRENT_AGENTS)}"
      )
  if updates < 1 or eval_every < 1 or eval_episodes < 1:
    raise ConfigError("--updates, --eval-every and --eval-episodes must be >= 1")
  out = Path(out)
  out.mkdir(parents=True, exist_ok=True)
  settings = dict(
    agents=list(agents),
    epsilons=[float(e) for e in epsilons],
    seeds=[int(s) for s in seeds],
    memory_length=memory_length,
    episodes=episodes,
    updates=updates,
    eval_every=eval_every,
    eval_episodes=eval_episodes,
    learning_rate=learning_rate,
    batch_size=batch_size,
    hidden=hidden,
    discount=discount,
  )
  (out / "study.json").write_text(json.dumps(settings, indent=2))
  runs = CsvLogger(out / "runs.csv")
  curves = CsvLogger(out / "curves.csv")
  done = {(r["agent"], float(r["epsilon"]), int(r["seed"])) for r in runs.read()}
  overrides = dict(
    learning_rate=learning_rate,
    batch_size=batch_size,
    discount=discount,
    network="mlp_lstm",
    hidden_sizes=(hidden,),
    lstm_size=hidden,
  )
  for name in agents:
    for epsilon in epsilons:
      for seed in seeds:
        if (name, float(epsilon), int(seed)) in done:
          continue
        start = time.time()
        path = memory_generation.ensure_dataset(
          float(epsilon), int(seed), episodes=episodes, memory_length=memory_length, root=data_root
        )
        # One run is a plan of one member (rbve.experiments.plan), in its own run directory: its record,
        # logs and checkpoints (a killed study resumes the run it was in).
        config = ExperimentConfig(
          agent=name,
          dataset=str(path),
          task=f"{MEMORY_PREFIX}{memory_length}",
          loader="sequences",
          num_steps=int(updates),
          agent_overrides=overrides,
          eval_every=int(eval_every),
          eval_episodes=int(eval_episodes),
          seed=int(seed),
          workdir=str(out / "runs" / f"{name}_eps{float(epsilon):g}_seed{int(seed)}"),
          score_window=1e-9,
          progress=False,
          print_evaluations=False,
          tensorboard=False,
        )
        result = plan_lib.run(config)[0]
        for e in result.evaluations:
          curves.write(
            {
              "step": e["step"],
              "agent": name,
              "epsilon": float(epsilon),
              "seed": int(seed),
              "mean_return": e["mean_return"],
            }
          )
        train = read_csv(Path(config.workdir) / "logs" / "train.csv")
        runs.write(
          {
            "step": int(updates),
            "agent": name,
            "epsilon": float(epsilon),
            "seed": int(seed),
            "score": result.evaluations[-1]["mean_return"],
            "loss": float(train[-1]["loss"]) if train else None,
            "wall_s": round(time.time() - start, 2),
          }
        )

  rows = runs.read()
  series: dict[str, Any] = {}
  for name in agents:
    xs, ys, es = [], [], []
    for epsilon in epsilons:
      scores = [float(r["score"]) for r in rows if r["agent"] == name and float(r["epsilon"]) == float(epsilon)]
      if scores:
        xs.append(float(epsilon))
        ys.append(sum(scores) / len(scores))
        es.append(_standard_error(scores))
    series[name] = (xs, ys, es)
  figure = line_figure(
    out / "coverage.png",
    series,
    xlabel="epsilon of the behaviour policy",
    ylabel="mean evaluation return",
    symlogx=0.01,
    title=f"memory chain (L={memory_length}): coverage vs score",
  )
  return {"runs": runs.path, "curves": curves.path, "figure": figure, "study": out / "study.json"}


def _standard_error(values: Sequence[float]) -> float:
  n = len(values)
  if n < 2:
    return 0.0
  mean = sum(values) / n
  return math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1) / n)
