"""`rbve dataset control`: play a dm-control suite task and write a dataset of the rlu_control_suite schema."""

from __future__ import annotations

import argparse
import json

from rbve.datasets import control_generation
from rbve.datasets.rlds_writer import read_metadata
from rbve.environments import control_envs


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--domain", required=True, help="dm_control.suite domain (e.g. cartpole)")
  parser.add_argument("--task", required=True, help="the domain's task (e.g. swingup)")
  parser.add_argument("--episodes", type=int, required=True, help="episodes to play and write")
  parser.add_argument("--policy", default="random", choices=("random",),
                      help="behaviour policy: uniform random actions in the action bounds (default)")
  parser.add_argument("--epsilon", type=float, default=0.0,
                      help="probability that a step executes a uniform random action instead (default 0)")
  parser.add_argument("--gaussian-std", type=float, default=0.0,
                      help="std of the Gaussian noise added to the policy's action, then clipped (default 0)")
  parser.add_argument("--seed", type=int, default=0, help="seed of the environment, policy and noise")
  parser.add_argument("--episode-steps", type=int, default=control_envs.EPISODE_STEPS,
                      help=f"steps per episode (default {control_envs.EPISODE_STEPS}, the suite's protocol)")
  parser.add_argument("--out", required=True, help="dataset directory to create (TFDS/RLDS files)")
  parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
  parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
  path = control_generation.generate_control_dataset(
      args.domain, args.task, args.episodes, args.out, policy=args.policy, epsilon=args.epsilon,
      gaussian_std=args.gaussian_std, seed=args.seed, episode_steps=args.episode_steps,
      overwrite=args.overwrite, progress=not args.no_progress)
  meta = read_metadata(path)
  summary = {k: meta.get(k) for k in ("task", "policy", "epsilon", "gaussian_std", "seed", "episodes",
                                      "mean_return", "wall_seconds")}
  print(f"wrote {path}")
  print(json.dumps(summary))
  return 0
