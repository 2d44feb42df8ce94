"""`rbve dataset control`: play a dm-control suite task and write a dataset of the rlu_control_suite schema.

--policy random   uniform random actions in the action bounds, --episodes episodes, all written;
--policy dqn      appendix C.1's recipe (rbve.datasets.control_behaviour): an online DQN on the joint action
                  bins trained in the noise-free task, its --checkpoints played greedily, --episodes in all,
                  a seeded --fraction of them written (default 0.1).
--policy checkpoint RUN
                  a trained float-action agent (the decoupled discretised Q agents, TD3BC, CRR) rebuilt from
                  RUN (a run directory with run.json, its checkpoints/ or one ckpt_<step>; --step N picks a
                  checkpoint) by rbve.experiments.restore and played greedily; every episode written.
All with the action noise --epsilon / --gaussian-std (docs/control.md; --policy dqn: --epsilon only).
"""

from __future__ import annotations

import argparse
import dataclasses
import json

from rbve.datasets import control_behaviour, control_generation
from rbve.datasets.rlds_writer import read_metadata
from rbve.environments import control_envs
from rbve.errors import ConfigError
from rbve.experiments import restore


def add_arguments(parser: argparse.ArgumentParser) -> None:
  reduced = control_behaviour.REDUCED
  parser.add_argument("--domain", required=True, help="dm_control.suite domain (e.g. cartpole)")
  parser.add_argument("--task", required=True, help="the domain's task (e.g. swingup)")
  parser.add_argument(
    "--episodes",
    type=int,
    required=True,
    help="episodes to play (random, checkpoint: all written; dqn: split evenly over the checkpoints)",
  )
  parser.add_argument(
    "--policy",
    nargs="+",
    default=["random"],
    metavar="random|dqn|checkpoint RUN",
    help="behaviour policy: uniform random actions (default), an online DQN's checkpoints, or "
    "'checkpoint RUN': a trained float-action run (a run directory or one of its checkpoints) played greedily",
  )
  parser.add_argument(
    "--step", type=int, default=None, help="checkpoint RUN: the checkpoint at this step (default: the newest)"
  )
  parser.add_argument(
    "--epsilon",
    type=float,
    default=0.0,
    help="probability that a step executes a uniform random action instead (default 0)",
  )
  parser.add_argument(
    "--gaussian-std",
    type=float,
    default=0.0,
    help="std of the Gaussian noise added to the policy's action, then clipped (default 0)",
  )
  parser.add_argument("--seed", type=int, default=0, help="seed of the environment, policy and noise")
  parser.add_argument(
    "--episode-steps",
    type=int,
    default=control_envs.EPISODE_STEPS,
    help=f"steps per episode (default {control_envs.EPISODE_STEPS}, the suite's protocol)",
  )
  parser.add_argument(
    "--fraction", type=float, default=None, help="dqn: fraction of the played episodes written (default 0.1)"
  )
  parser.add_argument(
    "--training-episodes",
    type=int,
    default=reduced.training_episodes,
    help=f"dqn: online training episodes (default {reduced.training_episodes})",
  )
  parser.add_argument(
    "--checkpoints",
    type=int,
    default=reduced.checkpoints,
    help=f"dqn: checkpoints kept over training and played (default {reduced.checkpoints})",
  )
  parser.add_argument(
    "--bins", type=int, default=reduced.bins, help=f"dqn: bins per action dimension (default {reduced.bins})"
  )
  parser.add_argument("--out", required=True, help="dataset directory to create (TFDS/RLDS files)")
  parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
  parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _policy(args: argparse.Namespace) -> tuple[str, str | None]:
  """(kind, RUN) of --policy: ('random', None), ('dqn', None) or ('checkpoint', RUN)."""
  kind, *rest = args.policy
  if kind in ("random", "dqn") and not rest:
    return kind, None
  if kind == "checkpoint" and len(rest) == 1:
    return kind, rest[0]
  raise ConfigError(f"--policy: expected 'random', 'dqn' or 'checkpoint RUN', found {' '.join(args.policy)!r}")


def checkpoint_behaviour(
  path: str, domain: str, task: str, *, step: int | None = None, seed: int = 0, episode_steps: int = 1000
) -> tuple[control_generation.Policy, dict]:
  """The greedy float-action policy of the run at `path` (rbve.experiments.restore) and the metadata
  naming what played, checked against domain/task's observation size and action dimension: a
  ConfigError naming the run, both shapes and the fix when it was trained on another task or on
  discrete actions."""
  restored = restore.restore_agent(path, step)
  env = control_envs.ControlEnvironment(domain, task, seed=seed, episode_steps=episode_steps)
  name = f"control/{env.domain}/{env.task}"
  fix = (
    f"Pass a run trained on float actions of {name} (rbve train --loader rlu_control --dataset DATA "
    f"--task {name} --workdir RUN, on data of that task)"
  )
  if not restored.spec.continuous:
    fix = f"The run plays discrete actions (bsuite or Atari), which dm-control does not take. {fix}"
  restore.check_environment(
    restored,
    observation_shape=tuple(env.observation_spec().shape),
    action_size=int(env.action_spec().shape[0]),
    environment=name,
    fix=fix,
  )
  played = {
    "run": str(restored.run_dir),
    "checkpoint": str(restored.checkpoint),
    "step": int(restored.step),
    "agent": restored.config.name,
    "head": restored.config.head,
    "trained_task": restored.record["evaluation"]["task"],
    "trained_dataset": restored.record["data"]["dataset"],
  }
  return restore.greedy_action_fn(restored, seed), played


def run(args: argparse.Namespace) -> int:
  kind, run_dir = _policy(args)
  if kind != "dqn" and args.fraction is not None:
    raise ConfigError(f"--fraction applies to --policy dqn; --policy {kind} writes every episode")
  if kind != "checkpoint" and args.step is not None:
    raise ConfigError("--step applies to --policy checkpoint RUN")
  if kind == "checkpoint":
    policy, played = checkpoint_behaviour(
      run_dir, args.domain, args.task, step=args.step, seed=args.seed, episode_steps=args.episode_steps
    )
    path = control_generation.generate_control_dataset(
      args.domain,
      args.task,
      args.episodes,
      args.out,
      policy=policy,
      policy_name="checkpoint",
      epsilon=args.epsilon,
      gaussian_std=args.gaussian_std,
      seed=args.seed,
      episode_steps=args.episode_steps,
      overwrite=args.overwrite,
      progress=not args.no_progress,
      extra_metadata={"checkpoint": played},
    )
  elif kind == "random":
    path = control_generation.generate_control_dataset(
      args.domain,
      args.task,
      args.episodes,
      args.out,
      policy="random",
      epsilon=args.epsilon,
      gaussian_std=args.gaussian_std,
      seed=args.seed,
      episode_steps=args.episode_steps,
      overwrite=args.overwrite,
      progress=not args.no_progress,
    )
  else:
    if args.gaussian_std:
      raise ConfigError("--gaussian-std: --policy dqn plays with --epsilon only (docs/decisions/0096)")
    if args.checkpoints < 1 or args.episodes % args.checkpoints:
      raise ConfigError(f"--episodes {args.episodes}: expected a multiple of --checkpoints {args.checkpoints}")
    settings = dataclasses.replace(
      control_behaviour.REDUCED,
      bins=args.bins,
      training_episodes=args.training_episodes,
      checkpoints=args.checkpoints,
      episodes_per_checkpoint=args.episodes // args.checkpoints,
      fraction=control_behaviour.DEFAULT_FRACTION if args.fraction is None else args.fraction,
      episode_steps=args.episode_steps,
    )
    (path,) = control_behaviour.generate_behaviour_datasets(
      args.domain,
      args.task,
      None,
      seed=args.seed,
      epsilons=(args.epsilon,),
      settings=settings,
      overwrite=args.overwrite,
      outs=[args.out],
    )
  meta = read_metadata(path)
  summary = {
    k: meta.get(k)
    for k in (
      "task",
      "policy",
      "checkpoint",
      "epsilon",
      "gaussian_std",
      "seed",
      "episodes",
      "episodes_played",
      "mean_return",
      "wall_seconds",
    )
  }
  print(f"wrote {path}")
  print(json.dumps(summary))
  return 0
