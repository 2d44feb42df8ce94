"""What every study command (`rbve experiment bsuite|control|atari`, `rbve analysis`) does around its runs:
list them, record how the study was started, hand the launcher its options, and say how it ended."""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import Any, Sequence

from rbve.studies import tables


@dataclasses.dataclass
class StudyResult:
  """How a study's sweep ended (what `finish` reports) and what the study wrote: runs.csv, then its table
  and figures (bsuite, control) or its named outputs (the Atari table)."""

  csv_path: Path
  num_runs: int
  ran: int
  skipped: int
  failures: list[tuple[str, str]]
  wall_time_s: float
  table_path: Path | None = None
  figures: list[Path] = dataclasses.field(default_factory=list)
  outputs: dict[str, Any] = dataclasses.field(default_factory=dict)

  @classmethod
  def of_sweep(cls, out: str | Path, sweep: Any, num_runs: int, started: float, **written: Any) -> "StudyResult":
    """The result of a study whose `local.run_sweep`-like `sweep` (rows, skipped, failures) began at
    time.perf_counter() `started` and wrote OUT/runs.csv."""
    elapsed = time.perf_counter() - started
    return cls(Path(out) / "runs.csv", num_runs, len(sweep.rows), sweep.skipped, sweep.failures, elapsed, **written)


def print_run_list(specs: Sequence[Any]) -> int:
  """`--list`: every run id, then the count; the command's exit code (0)."""
  for s in specs:
    print(s.run_id)
  print(f"{len(specs)} runs")
  return 0


def start(out: str | Path, preset: Any, args: argparse.Namespace, specs: Sequence[Any], **extra: Any) -> Path:
  """Creates OUT and writes OUT/sweep.json (tables.write_sweep_record, with `extra` fields); returns OUT."""
  out = Path(out)
  out.mkdir(parents=True, exist_ok=True)
  tables.write_sweep_record(out, preset, args, len(specs), **extra)
  return out


def launch_options(args: argparse.Namespace) -> dict[str, Any]:
  """The launcher's keywords every study command takes the same way (--launcher, --ray-address,
  --num-cpus, --no-progress)."""
  return {
    "launcher": args.launcher,
    "ray_address": args.ray_address,
    "num_cpus": args.num_cpus,
    "progress": not args.no_progress,
  }


def finish(res: Any, outputs: str) -> int:
  """The last lines of a study command (how many runs ran, were skipped and failed, the wall time and
  `outputs`, then each failure); its exit code."""
  print(
    f"{res.ran} runs ran, {res.skipped} already finished, {len(res.failures)} failed; "
    f"{res.wall_time_s:.0f} s. {outputs}"
  )
  for rid, err in res.failures:
    print(f"  FAILED {rid}: {err}")
  return 1 if res.failures else 0
