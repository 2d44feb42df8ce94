"""`rbve dataset stats PATH`: the paper's table-2 columns (and the return distribution) of an RLDS dataset.

Episode length counts transitions (steps with an action), not the final observation step, so that
transitions = episodes x mean episode length as in table 2.
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Any

import numpy as np

from rbve.datasets.action_bins import dataset_binning
from rbve.datasets.rlds_reader import read_episodes
from rbve.datasets.transforms import episode_returns

_QUANTILES = (0.05, 0.25, 0.75, 0.95)
_STATS_FIELDS = ("reward", "is_last", "is_terminal")


def dataset_stats(
  source: str | os.PathLike, *, data_dir: str | os.PathLike | None = None, split: str = "train"
) -> dict[str, Any]:
  """Episodes, transitions, mean episode length, terminal/truncated counts and the return distribution."""
  episodes = read_episodes(
    source, data_dir=data_dir, split=split, step_fields=_STATS_FIELDS, episode_fields=(), required=("reward", "is_last")
  )
  lengths = episodes.lengths - 1
  returns = episode_returns(episodes)
  if "is_terminal" in episodes.steps:
    terminal = int(episodes.steps["is_terminal"][episodes.offsets[1:] - 1].astype(bool).sum())
  else:
    terminal = 0
  distribution = {
    "min": float(returns.min()),
    "mean": float(returns.mean()),
    "median": float(np.median(returns)),
    "max": float(returns.max()),
    "std": float(returns.std()),
  }
  for q in _QUANTILES:
    distribution[f"q{int(round(q * 100)):02d}"] = float(np.quantile(returns, q))
  return {
    "source": episodes.source,
    "split": split,
    "episodes": int(episodes.num_episodes),
    "transitions": int(lengths.sum()),
    "mean_episode_length": float(lengths.mean()),
    "min_episode_length": int(lengths.min()),
    "max_episode_length": int(lengths.max()),
    "terminal_episodes": terminal,
    "truncated_episodes": int(episodes.num_episodes - terminal),
    "return": distribution,
    "action_binning": dataset_binning(source, data_dir=data_dir, split=split),  # float actions only
    "metadata": episodes.metadata,
  }


def format_stats(stats: dict[str, Any]) -> str:
  r = stats["return"]
  quantiles = "  ".join(f"{k}={r[k]:.4g}" for k in r if k.startswith("q"))
  lines = [
    f"dataset: {stats['source']} (split {stats['split']})",
    f"episodes: {stats['episodes']} ({stats['terminal_episodes']} terminal, {stats['truncated_episodes']} truncated)",
    f"transitions: {stats['transitions']}",
    f"mean episode length: {stats['mean_episode_length']:.2f} transitions "
    f"(min {stats['min_episode_length']}, max {stats['max_episode_length']})",
    f"return: min {r['min']:.4g}  mean {r['mean']:.4g}  median {r['median']:.4g}  max {r['max']:.4g}  "
    f"std {r['std']:.4g}",
    f"return quantiles: {quantiles}",
  ]
  binning = stats.get("action_binning")
  if binning:
    lines.append(
      f"float actions [{binning['action_size']}], bounds from {binning['bounds_from']}; binning error "
      f"|a - nearest bin| per K bins per dimension:"
    )
    for k, e in binning["bins"].items():
      lines.append(f"  K={k}: mean {e['mean_abs']:.4g}  rms {e['rms']:.4g}  max {e['max_abs']:.4g}")
  if stats["metadata"]:
    lines.append("metadata:")
    for key in sorted(stats["metadata"]):
      value = stats["metadata"][key]
      text = json.dumps(value, sort_keys=True, default=str) if isinstance(value, (dict, list)) else str(value)
      lines.append(f"  {key}: {text}")
  return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("path", help="TFDS directory (as written by rbve) or registered TFDS name")
  parser.add_argument("--data-dir", default=None, help="TFDS data_dir for a registered name (may be gs://)")
  parser.add_argument("--split", default="train", help="split to read (default: train)")
  parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def run(args: argparse.Namespace) -> int:
  stats = dataset_stats(args.path, data_dir=args.data_dir, split=args.split)
  print(json.dumps(stats, indent=2, sort_keys=True, default=str) if args.json else format_stats(stats))
  return 0
