"""`rbve export`: a run's greedy policy for programs outside rbve (rbve.experiments.export).

rbve export --run RUN [--step N] --format stablehlo|savedmodel --out DIR [--platforms cpu cuda]
"""

from __future__ import annotations

import argparse
import json

from rbve.experiments import export


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--run", required=True, help="run directory (holds run.json and checkpoints/)")
  parser.add_argument("--step", type=int, default=None, help="checkpoint step (default: the newest)")
  parser.add_argument("--format", choices=export.FORMATS, default="stablehlo")
  parser.add_argument("--out", required=True, help="output directory (spec.json and the serialised policy)")
  parser.add_argument(
    "--platforms", nargs="+", default=["cpu"], help="platforms the StableHLO is lowered for (default cpu)"
  )


def run(args: argparse.Namespace) -> int:
  spec_path = export.export_policy(args.run, args.out, step=args.step, fmt=args.format, platforms=tuple(args.platforms))
  spec = json.loads(spec_path.read_text())
  shapes = ", ".join(f"{s['name']} {s['shape']} {s['dtype']}" for s in spec["inputs"])
  outs = ", ".join(f"{s['name']} {s['shape']} {s['dtype']}" for s in spec["outputs"])
  print(f"rbve export: {spec['agent']} of {args.run} at step {spec['step']} -> {args.out} ({args.format})")
  print(f"  inputs: {shapes}\n  outputs: {outs}\n  load: {spec['load']}")
  return 0
