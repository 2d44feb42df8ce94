"""`rbve dataset atari`: play ALE with the RLU protocol and write an RLDS dataset of the RLU Atari schema.

  rbve dataset atari --game pong --episodes 20 --out DIR                      (uniform random policy)
  rbve dataset atari --game pong --episodes 20 --out DIR --policy checkpoint RUN --epsilon 0.01

RUN is a run directory (`rbve train --workdir`), its checkpoints/ or one ckpt_<step>: the agent is
rebuilt from its run record (rbve.experiments.restore) and plays greedily, epsilon-greedy on top.

The dataset lands in DIR/<variant>/<Game>_run_<run>/<version>/ and reads as a directory or as
`rlu_atari/Pong_run_1` with data_dir=DIR.
"""

from __future__ import annotations

import argparse
import sys

from rbve.datasets import atari_generation as gen
from rbve.datasets.rlds_writer import read_metadata
from rbve.environments import atari_envs
from rbve.errors import ConfigError
from rbve.experiments import restore


def add_arguments(parser: argparse.ArgumentParser) -> None:

  parser.add_argument("--game", required=True, help="RLU game, CamelCase or snake_case (pong, MsPacman, ...)")
  parser.add_argument("--episodes", type=int, required=True, help="episodes per checkpoint id")
  parser.add_argument("--out", required=True, help="data_dir root the dataset is written under")
  parser.add_argument(
    "--policy",
    nargs="+",
    default=["random"],
    metavar="random|checkpoint PATH",
    help="behaviour policy: 'random' or 'checkpoint RUN' (a run directory or one of its checkpoints)",
  )
  parser.add_argument(
    "--epsilon", type=float, default=0.01, help="epsilon-greedy noise on a checkpoint policy (default 0.01)"
  )
  parser.add_argument("--seed", type=int, default=0, help="ALE and policy seed")
  parser.add_argument("--run", type=int, default=1, help="run number of the config name <Game>_run_<run>")
  parser.add_argument(
    "--checkpoint-id", type=int, nargs="+", default=[0], help="checkpoint_id value(s); N episodes are played for each"
  )
  parser.add_argument(
    "--variant",
    default="rlu_atari",
    choices=sorted(gen.VERSIONS),
    help="TFDS dataset layout: one 'train' split, or one split per checkpoint",
  )
  parser.add_argument("--max-frames", type=int, default=108_000, help="per-episode frame cap (protocol: 108000)")
  parser.add_argument(
    "--action-set",
    default="minimal",
    choices=("minimal", "full"),
    help="agent actions index the game's minimal ALE action set (as RLU) or all 18",
  )
  parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
  parser.add_argument("--quiet", action="store_true", help="no per-episode progress lines")


def _policy(args: argparse.Namespace, num_actions: int):

  kind, *rest = args.policy
  if kind == "random" and not rest:
    return None
  if kind == "checkpoint" and len(rest) == 1:
    protocol = atari_envs.AtariConfig()
    return restore.checkpoint_policy(
      rest[0],
      observation_shape=(protocol.screen_size, protocol.screen_size, protocol.frame_stack),
      num_actions=num_actions,
      seed=args.seed,
    )
  raise ConfigError(f"--policy: expected 'random' or 'checkpoint PATH', found {' '.join(args.policy)!r}")


def run(args: argparse.Namespace) -> int:

  game = atari_envs.canonical_game(args.game)
  policy = _policy(args, atari_envs.num_actions(game, args.action_set))
  say = None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
  path = gen.generate_dataset(
    game,
    args.out,
    episodes=args.episodes,
    policy=policy,
    epsilon=args.epsilon,
    seed=args.seed,
    run=args.run,
    checkpoint_ids=tuple(args.checkpoint_id),
    variant=args.variant,
    max_frames=args.max_frames,
    action_set=args.action_set,
    overwrite=args.overwrite,
    progress=say,
    metadata={"command": "rbve dataset atari " + " ".join(sys.argv[3:])},
  )
  meta = read_metadata(path)
  scores = [s for v in meta.get("unclipped_scores", {}).values() for s in v]
  steps = sum(n for v in meta.get("episode_lengths", {}).values() for n in v)
  mean = sum(scores) / max(1, len(scores))
  print(f"wrote {len(scores)} episodes ({steps} transitions, mean score {mean:g}) of {game} to {path}")
  name = f"{args.variant}/{gen.config_name(game, args.run)}"
  print(f"read it as {path} or as '{name}' with data_dir={args.out}")
  return 0
