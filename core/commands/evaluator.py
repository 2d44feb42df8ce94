"""`rbve evaluator`: evaluate a run's checkpoints as they appear (appendix D.1.1's evaluator process).

  rbve evaluator --workdir RUN [--once] [--poll-interval S] [--timeout S] [--final-step N]
      [--csv PATH] [--checkpoints DIR] [--task T] [--seed S] [--eval-episodes N] [--eval-envs N]
      [--agent NAME] [--set FIELD=VALUE ...]

The agent and the evaluation settings come from RUN/run.json (rbve.experiments.restore); --agent and
--set (rbve train's syntax) are checked against it, --task / --seed / --eval-episodes / --eval-envs
override the recorded evaluation settings. See rbve.launch.evaluator.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rbve.experiments import restore
from rbve.launch import evaluator as evaluator_lib
from rbve.overrides import parse_overrides


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--workdir", required=True, help="the learner's workdir (run_experiment's workdir)")
  parser.add_argument(
    "--checkpoints", default=None, help=f"checkpoint directory (default: WORKDIR/{evaluator_lib.CHECKPOINT_SUBDIR})"
  )
  parser.add_argument("--csv", default=None, help=f"evaluation CSV (default: WORKDIR/{evaluator_lib.EVAL_CSV})")
  parser.add_argument(
    "--agent", default=None, help="agent name: checked against WORKDIR/run.json, which the agent is rebuilt from"
  )
  parser.add_argument("--task", default=None, help="evaluation task (default: the run record's)")
  parser.add_argument("--seed", type=int, default=None, help="evaluation seed (default: the run's)")
  parser.add_argument(
    "--eval-episodes", type=int, default=None, help="episodes per evaluation (default: the run record's)"
  )
  parser.add_argument(
    "--eval-envs", type=int, default=None, help="environments played in lockstep (default: the run record's)"
  )
  parser.add_argument(
    "--set",
    action="append",
    default=[],
    metavar="FIELD=VALUE",
    help="AgentConfig field, the syntax of rbve train --set (repeatable): checked against the run record",
  )
  parser.add_argument("--poll-interval", type=float, default=2.0, help="seconds between polls")
  parser.add_argument("--timeout", type=float, default=None, help="stop after this many seconds")
  parser.add_argument("--final-step", type=int, default=None, help="stop once this step is evaluated")
  parser.add_argument("--once", action="store_true", help="evaluate what is there now and exit")


def run(args: argparse.Namespace) -> int:
  workdir = Path(args.workdir)
  overrides = parse_overrides(args.set)
  if not restore.record_path(workdir).is_file():
    restore.read_record(workdir)  # RunRecordError: which file is missing and what to do
  ckpt_dir = Path(args.checkpoints) if args.checkpoints else workdir / evaluator_lib.CHECKPOINT_SUBDIR
  csv_path = Path(args.csv) if args.csv else workdir / evaluator_lib.EVAL_CSV
  evaluate = evaluator_lib.checkpoint_evaluate_fn(
    workdir,
    task=args.task,
    seed=args.seed,
    eval_episodes=args.eval_episodes,
    eval_envs=args.eval_envs,
    agent=args.agent,
    overrides=overrides,
  )
  ev = evaluator_lib.Evaluator(ckpt_dir, evaluate, csv_path)
  if args.once:
    rows = ev.poll_once()
  else:
    rows = ev.run(
      done=lambda: (workdir / evaluator_lib.LEARNER_DONE).exists(),
      final_step=args.final_step,
      poll_interval=args.poll_interval,
      timeout=args.timeout,
    )
  print(f"evaluated {len(rows)} checkpoints -> {csv_path}")
  return 0
