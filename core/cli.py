"""The `rbve` command line.

Each command lives in its own module exposing `add_arguments(parser)` and `run(args) -> int`. Modules
are imported only when their command runs, so `rbve --help` stays fast (JAX and TensorFlow load lazily).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

import rbve
from rbve import errors, jax_runtime

# (command words) -> (module, one-line help)
COMMANDS: dict[tuple[str, ...], tuple[str, str]] = {
  ("demo",): ("rbve.studies.demo", "main job: train the paper's agents on the default bsuite dataset"),
  ("train",): ("rbve.commands.train", "train one agent on an RLDS dataset"),
  ("dataset", "stats"): ("rbve.datasets.stats", "print table-2 statistics of an RLDS dataset"),
  ("dataset", "verify"): (
    "rbve.commands.dataset_verify",
    "read every record of an RLDS dataset; list each bad shard (exit 1 if any)",
  ),
  ("dataset", "bsuite"): ("rbve.commands.dataset_bsuite", "generate one bsuite dataset (appendix C.1)"),
  ("dataset", "bsuite-grid"): ("rbve.commands.dataset_bsuite_grid", "generate the whole bsuite grid, resumable"),
  ("dataset", "atari"): ("rbve.commands.dataset_atari", "play ALE and write an RLDS dataset of the RLU schema"),
  ("dataset", "control"): (
    "rbve.commands.dataset_control",
    "play dm-control and write a dataset of the rlu_control_suite schema",
  ),
  ("experiment", "bsuite"): ("rbve.studies.bsuite_study", "the paper's bsuite study (appendix D.1)"),
  ("experiment", "analysis"): ("rbve.studies.analyses", "the paper's analyses (appendix A, figs 6, 8, 11, 12)"),
  ("experiment", "memory-coverage"): (
    "rbve.studies.memory_coverage",
    "coverage study (fig. 8) on the partially observable memory testbed",
  ),
  ("experiment", "atari"): ("rbve.studies.atari_table", "the RL Unplugged Atari table"),
  ("experiment", "control"): ("rbve.studies.control_study", "the paper's agents on generated control-suite data"),
  ("evaluator",): ("rbve.commands.evaluator", "evaluate a learner's checkpoints as they appear"),
  ("evaluate-offline",): (
    "rbve.commands.evaluate_offline",
    "estimate a run's policy value from a dataset (fitted Q evaluation)",
  ),
}


def _top_level_help() -> str:
  lines = ["usage: rbve COMMAND [SUBCOMMAND] [options]", "", "commands:"]
  for words, (_, text) in COMMANDS.items():
    lines.append(f"  {' '.join(words):<22} {text}")
  lines.append("")
  lines.append("Run `rbve COMMAND [SUBCOMMAND] --help` for a command's options.")
  return "\n".join(lines)


def _find(argv: list[str]) -> tuple[tuple[str, ...], list[str]] | None:
  for n in (2, 1):
    words = tuple(argv[:n])
    if words in COMMANDS:
      return words, argv[n:]
  return None


def main(argv: list[str] | None = None) -> int:
  argv = list(sys.argv[1:] if argv is None else argv)
  if not argv or argv[0] in ("-h", "--help"):
    print(_top_level_help())
    return 0
  if argv[0] == "--version":
    print(rbve.__version__)
    return 0
  found = _find(argv)
  if found is None:
    group = [" ".join(w) for w in COMMANDS if w[0] == argv[0]]
    hint = f" (did you mean one of: {', '.join(group)}?)" if group else ""
    print(f"rbve: unknown command {' '.join(argv[:2])!r}{hint}\n\n{_top_level_help()}", file=sys.stderr)
    return 2
  words, rest = found
  module_name, text = COMMANDS[words]
  os.environ.update(jax_runtime.compilation_cache_environment(os.environ))  # before JAX is imported
  try:
    module = importlib.import_module(module_name)
  except ModuleNotFoundError as e:
    if e.name and e.name.startswith(module_name):
      print(f"rbve: command {' '.join(words)!r} is not available in this build", file=sys.stderr)
      return 2
    raise
  parser = argparse.ArgumentParser(prog=f"rbve {' '.join(words)}", description=text)
  module.add_arguments(parser)
  args = parser.parse_args(rest)
  try:
    return int(module.run(args) or 0)
  except errors.RbveError as e:
    print(f"rbve: error: {e}", file=sys.stderr)
    return 2
  except KeyboardInterrupt:
    print("rbve: interrupted", file=sys.stderr)
    return 130


if __name__ == "__main__":
  sys.exit(main())
