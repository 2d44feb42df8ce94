"""A bsuite study preset end to end, today's path against the compiled path, measured in one run.

  python benchmarks/preset_benchmark.py [--preset reduced] [--launcher local|ray] [--num-cpus N]
      [--tasks ...] [--methods ...] [--workers N] [--skip-serial] [--with-fused] [--warm-rerun] [--out DIR]

1. The preset's datasets are generated first (timed on their own; both paths then read the same cache).
2. The one-by-one path: `rbve experiment bsuite --preset P --launcher L --no-fuse --eval-backend python`
   (one run after another, evaluation in bsuite's Python environments), in a fresh process.
3. The compiled path, the default: `rbve experiment bsuite --preset P --launcher L` (each grid, a method's seeds x
   epsilons x settings on one task, as one program, the evaluations in-graph), in a fresh process:
   first one grid at a time (`--workers 1`, "compiled_serial"; local launcher only), then with the
   CLI's default of concurrent grids (the cores, each grid in a worker process pinned to one core,
   docs/decisions/0115 and 0117; or --workers N); with
   --with-fused also `--eval-backend jax-fused` (the evaluations compiled with the updates before them).
Each path starts with an empty persistent compilation cache of its own (rbve.jax_runtime: programs of
equal HLO compile once within the path, none is carried over from another path or an earlier run; with
--warm-rerun the compiled path runs once more with the cache its first run filled, as a study run again
on the same machine), and writes its own runs.csv; the script prints each path's wall time and CPU
time, the ratio, and how far the two score columns are apart (catch is exact; cartpole and mountain_car
agree within float rounding of the batched matrix products, which can flip a greedy action late in a run).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

RBVE = [sys.executable, "-m", "rbve.cli"]


def child_cpu_s() -> float:
  """CPU seconds (user + system) of this process's finished children so far."""
  r = resource.getrusage(resource.RUSAGE_CHILDREN)
  return r.ru_utime + r.ru_stime


def run(cmd: list[str], log: Path, xla_cache: Path, fresh: bool = True) -> tuple[float, float]:
  """Runs cmd with its output in `log` and the compilation cache at `xla_cache`, emptied first when
  `fresh` (the path compiles from nothing, as on a fresh machine); (wall seconds, CPU seconds)."""
  if fresh:
    shutil.rmtree(xla_cache, ignore_errors=True)
  env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "RBVE_COMPILE_CACHE")}
  env.update(PYTHONUNBUFFERED="1", RBVE_COMPILE_CACHE=str(xla_cache))
  t0, c0 = time.perf_counter(), child_cpu_s()
  with log.open("w") as f:
    proc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env)
  wall, cpu = time.perf_counter() - t0, child_cpu_s() - c0
  if proc.returncode != 0:
    raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}); see {log}")
  return wall, cpu


def scores(path: Path) -> dict[str, float]:
  with path.open() as f:
    return {r["run_id"]: float(r["score"]) for r in csv.DictReader(f)}


def load_average() -> str:
  try:
    return " ".join(f"{x:.1f}" for x in os.getloadavg())
  except OSError:
    return "n/a"


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  parser.add_argument("--preset", default="reduced")
  parser.add_argument("--launcher", choices=("local", "ray"), default="local")
  parser.add_argument("--num-cpus", type=int, default=None, help="Ray CPUs (launcher ray)")
  parser.add_argument("--tasks", nargs="+", default=None)
  parser.add_argument("--methods", nargs="+", default=None)
  parser.add_argument("--out", default="results/preset-benchmark")
  parser.add_argument("--with-fused", action="store_true", help="also time --eval-backend jax-fused")
  parser.add_argument(
    "--workers", type=int, default=None, help="concurrent grids of the compiled path (default: the CLI's, the cores)"
  )
  parser.add_argument(
    "--skip-serial", action="store_true", help="leave out the compiled path one grid at a time (--workers 1)"
  )
  parser.add_argument(
    "--warm-rerun",
    action="store_true",
    help="then run the compiled path again with the compilation cache its first run filled",
  )
  args = parser.parse_args()
  out = Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  common = ["experiment", "bsuite", "--preset", args.preset, "--launcher", args.launcher, "--no-progress"]
  if args.num_cpus:
    common += ["--num-cpus", str(args.num_cpus)]
  if args.tasks:
    common += ["--tasks", *args.tasks]
  if args.methods:
    common += ["--methods", *args.methods]
  facts: dict[str, object] = {"preset": args.preset, "launcher": args.launcher, "cpu_count": os.cpu_count()}

  # 1. the datasets, in this process (the study's own generation, in parallel under Ray)
  from rbve.experiments import sweeps
  from rbve.studies import bsuite_study

  print(f"datasets of preset {args.preset} (load average {load_average()}) ...", flush=True)
  specs = sweeps.make_runs(sweeps.get_preset(args.preset), tasks=args.tasks, methods=args.methods)
  t0 = time.perf_counter()
  if args.launcher == "ray":
    from rbve.launch import ray_sweep

    ray_sweep.init_ray(None, args.num_cpus)
  bsuite_study.prepare_datasets(specs, launcher=args.launcher, data_root=None, progress=False)
  if args.launcher == "ray":
    import ray

    ray.shutdown()
  facts["datasets_s"] = time.perf_counter() - t0
  from rbve.launch import local

  on_ray = args.launcher == "ray"  # Ray runs its tasks in parallel on its own workers: no --workers
  workers = [] if args.workers is None or on_ray else ["--workers", str(args.workers)]
  facts["workers"] = None if on_ray else args.workers if args.workers is not None else local.default_workers()
  paths = {
    "today": ["--no-fuse", "--eval-backend", "python"],  # one run after another, bsuite's Python envs
    "compiled_serial": ["--fuse", "--eval-backend", "jax", "--workers", "1"],  # one grid at a time
    "compiled": ["--fuse", "--eval-backend", "jax", *workers],
    "compiled_fused": ["--fuse", "--eval-backend", "jax-fused", *workers],
  }
  if not args.with_fused:
    del paths["compiled_fused"]
  if args.skip_serial or on_ray:
    del paths["compiled_serial"]
  if args.warm_rerun:
    paths["compiled_warm"] = paths["compiled"]
  walls, cpus = {}, {}
  for name, extra in paths.items():
    before = load_average()
    cmd = RBVE + common + extra + ["--out", str(out / name)]
    cache = out / "xla-cache" / ("compiled" if name == "compiled_warm" else name)
    walls[name], cpus[name] = run(cmd, out / f"{name}.log", cache, fresh=name != "compiled_warm")
    print(
      f"{name}: {walls[name]:.0f} s, {cpus[name]:.0f} CPU-s ({cpus[name] / walls[name]:.2f} cores busy; "
      f"load average before {before}, after {load_average()})",
      flush=True,
    )
  facts.update({f"{k}_s": v for k, v in walls.items()})
  facts.update({f"{k}_cpu_s": v for k, v in cpus.items()})
  a = scores(out / "today" / "runs.csv")
  line = f"result preset={args.preset} launcher={args.launcher} runs={len(a)} datasets_s={facts['datasets_s']:.0f}"
  line += f" today_s={walls['today']:.0f}"
  for name in [p for p in paths if p != "today"]:
    b = scores(out / name / "runs.csv")
    if set(a) != set(b):
      raise SystemExit(f"{name} ran other runs than today's path: {sorted(set(a) ^ set(b))[:5]} ...")
    diffs = [abs(a[k] - b[k]) for k in a]
    facts[f"{name}_ratio"] = walls["today"] / walls[name]
    facts[f"{name}_equal_scores"] = sum(d == 0 for d in diffs)
    facts[f"{name}_max_score_difference"] = max(diffs)
    line += (
      f" {name}_s={walls[name]:.0f} {name}_ratio={facts[f'{name}_ratio']:.2f}x"
      f" {name}_equal_scores={facts[f'{name}_equal_scores']}/{len(a)}"
    )
  facts["runs"] = len(a)
  print(line)
  (out / "preset_benchmark.json").write_text(json.dumps(facts, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
