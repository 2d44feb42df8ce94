"""`rbve dataset bsuite-grid`: the whole bsuite grid (tasks x epsilons x seeds), resumable.

Each dataset goes to ROOT/<task>/eps<E>/seed<S> (E with one decimal). A dataset whose final
directory holds its metadata file is finished and skipped; temporaries left by a killed run are
removed before that dataset is generated again. One process per ROOT at a time: the command locks ROOT
(rbve.locks; a second process exits at once naming the first).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Sequence

from rbve import locks
from rbve.datasets import bsuite_generation as gen
from rbve.environments import bsuite_envs

DEFAULT_EPSILONS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)
DEFAULT_SEEDS = (0, 1, 2, 3, 4)


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--out", required=True, help="grid root; datasets at ROOT/<task>/eps<E>/seed<S>")
  parser.add_argument("--tasks", nargs="+", default=list(bsuite_envs.TASKS), choices=bsuite_envs.TASKS)
  parser.add_argument("--epsilons", nargs="+", type=float, default=list(DEFAULT_EPSILONS))
  parser.add_argument("--seeds", nargs="+", type=int, default=list(DEFAULT_SEEDS))
  parser.add_argument("--fraction", type=float, default=0.1, help="fraction of episodes kept (default 0.1)")
  parser.add_argument(
    "--episodes",
    type=int,
    default=None,
    help="training episodes per dataset (default: the task's, 1000/2000/500)",
  )
  parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def generate_grid(
  root: str | Path,
  tasks: Sequence[str],
  epsilons: Sequence[float],
  seeds: Sequence[int],
  *,
  fraction: float = 0.1,
  episodes: int | None = None,
  progress: bool = True,
) -> dict[str, list[str]]:
  """Generates every missing dataset of the grid; returns {'generated': paths, 'skipped': paths}."""

  for t in tasks:
    bsuite_envs.check_task(t)
  for e in epsilons:
    bsuite_envs.check_epsilon(e)
  gen.check_fraction(fraction)
  root = Path(root)
  with locks.DirectoryLock(root, what="dataset root"):
    return _generate(root, tasks, epsilons, seeds, fraction=fraction, episodes=episodes, progress=progress)


def _generate(root, tasks, epsilons, seeds, *, fraction, episodes, progress) -> dict[str, list[str]]:
  jobs = [(t, float(e), int(s)) for t in tasks for e in epsilons for s in seeds]
  done: dict[str, list[str]] = {"generated": [], "skipped": []}
  bar = None
  if progress:
    from tqdm.auto import tqdm

    bar = tqdm(total=len(jobs), desc="bsuite grid", unit="dataset", position=0, dynamic_ncols=True)
  start = time.perf_counter()
  for task, eps, seed in jobs:
    path = root / gen.dataset_relpath(task, eps, seed)
    if gen.is_complete(path):
      done["skipped"].append(str(path))
    else:
      gen.remove_stale_temporaries(path)
      gen.generate_dataset(
        task,
        eps,
        seed,
        path,
        episodes=episodes,
        fraction=fraction,
        overwrite=path.exists(),
        progress=progress,
        progress_position=1 if progress else None,
      )
      done["generated"].append(str(path))
    if bar is not None:
      bar.set_postfix(last=f"{task}/eps{eps:.1f}/seed{seed}", refresh=False)
      bar.update(1)
  if bar is not None:
    bar.close()
  done["wall_seconds"] = [f"{time.perf_counter() - start:.1f}"]
  return done


def run(args: argparse.Namespace) -> int:
  done = generate_grid(
    args.out,
    args.tasks,
    args.epsilons,
    args.seeds,
    fraction=args.fraction,
    episodes=args.episodes,
    progress=not args.no_progress,
  )
  print(
    json.dumps(
      {
        "generated": len(done["generated"]),
        "skipped": len(done["skipped"]),
        "wall_seconds": float(done["wall_seconds"][0]),
        "root": str(args.out),
      }
    )
  )
  return 0
