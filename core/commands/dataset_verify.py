"""`rbve dataset verify PATH`: read every record of every split and list each bad shard with the reason.

Exit status 0 if the dataset is sound, 1 if not (see rbve.datasets.verify for what is checked).
"""

from __future__ import annotations

import argparse
import json

from rbve.datasets.verify import verify_dataset


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("path", help="TFDS directory (as written by rbve) or registered TFDS name")
  parser.add_argument("--data-dir", default=None, help="TFDS data_dir for a registered name (may be gs://)")
  parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def run(args: argparse.Namespace) -> int:
  report = verify_dataset(args.path, data_dir=args.data_dir)
  if args.json:
    shards = [
      dict(
        path=s.path,
        split=s.split,
        first_episode=s.first_episode,
        expected=s.expected,
        records=s.records,
        ok=s.ok,
        problem=s.problem,
      )
      for s in report.shards
    ]
    print(
      json.dumps(
        dict(
          source=report.source, ok=report.ok, episodes=report.episodes, shards=shards, problems=list(report.problems)
        ),
        indent=2,
      )
    )
  else:
    print(report.format())
  return 0 if report.ok else 1
