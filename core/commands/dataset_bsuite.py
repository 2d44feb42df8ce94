"""`rbve dataset bsuite`: generate one bsuite dataset (appendix C.1)."""

from __future__ import annotations

import argparse
import json

from rbve.datasets import bsuite_generation
from rbve.datasets.rlds_writer import read_metadata
from rbve.environments import bsuite_envs


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--task", required=True, choices=bsuite_envs.TASKS, help="bsuite task ('/0' settings)")
  parser.add_argument(
    "--epsilon",
    type=float,
    default=0.0,
    help="probability that the environment executes a uniform random action (default 0)",
  )
  parser.add_argument("--seed", type=int, default=0, help="seed of the environment, noise, agent and subsampling")
  parser.add_argument("--out", required=True, help="dataset directory to create (TFDS/RLDS files)")
  parser.add_argument(
    "--episodes",
    type=int,
    default=None,
    help="training episodes (default: 1000 cartpole, 2000 catch, 500 mountain_car)",
  )
  parser.add_argument(
    "--fraction",
    type=float,
    default=0.1,
    help="fraction of the training episodes kept, uniformly at random (default 0.1)",
  )
  parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
  parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:

  path = bsuite_generation.generate_dataset(
    args.task,
    args.epsilon,
    args.seed,
    args.out,
    episodes=args.episodes,
    fraction=args.fraction,
    overwrite=args.overwrite,
    progress=not args.no_progress,
  )
  meta = read_metadata(path)
  summary = {
    k: meta.get(k)
    for k in (
      "task",
      "epsilon",
      "seed",
      "episodes_generated",
      "episodes_kept",
      "kept_transitions",
      "env_steps",
      "wall_seconds",
      "env_steps_per_second",
      "mean_return_all",
    )
  }
  print(f"wrote {path}")
  print(json.dumps(summary))
  return 0
