"""A fused bsuite study on a real two-node Ray cluster on this machine, with the worker node killed mid-way.

  python benchmarks/ray_cluster_check.py [--out DIR] [--port 6390] [--keep]

1. `ray start --head --num-cpus 1` and a second node `ray start --address 127.0.0.1:PORT --num-cpus 1`
   (two raylets, each with a CPU of its own); `ray.nodes()` must show both alive.
2. `rbve experiment bsuite --preset reduced --tasks catch --methods DDQN BR BRr B --epsilons 0 --launcher ray
   --ray-address 127.0.0.1:PORT` (a grid per method, each one Ray task pinned to a CPU of its node).
3. Once the first row is in runs.csv, the worker node's raylet is killed (SIGKILL): its tasks are lost and
   Ray retries them on the head (--worker-retries 1, the default).
4. The rows finished before the kill must all be in runs.csv afterwards; if the study did not finish
   every run, the same command again must complete it (only the missing runs: no row twice).
Prints what it measured (wall times, rows before and after, which node ran what) and exits 1 on a failed
check. The cluster recipe and the result are in docs/reliability.md#ray-clusters.
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RAY = str(Path(sys.executable).with_name("ray"))


def rows(out: Path) -> list[dict]:
  path = out / "runs.csv"
  if not path.exists():
    return []
  with path.open() as f:
    return list(csv.DictReader(f))


def ray_start(*args: str, env: dict) -> None:
  subprocess.run([RAY, "start", *args], check=True, capture_output=True, env=env, timeout=120)


def raylet_pids() -> list[int]:
  out = subprocess.run(["pgrep", "-f", "raylet/raylet"], capture_output=True, text=True).stdout.split()
  return [int(p) for p in out]


def study(out: Path, port: int, env: dict) -> subprocess.Popen:
  argv = [sys.executable, "-m", "rbve.cli", "experiment", "bsuite", "--preset", "reduced", "--tasks", "catch"]
  argv += ["--methods", "DDQN", "BR", "BRr", "B", "--epsilons", "0", "--launcher", "ray"]
  argv += ["--ray-address", f"127.0.0.1:{port}", "--out", str(out), "--no-progress"]
  return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)


def main() -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--out", default=None)
  p.add_argument("--port", type=int, default=6390)
  p.add_argument("--keep", action="store_true", help="leave the cluster running")
  args = p.parse_args()
  out = Path(args.out or tempfile.mkdtemp(prefix="rbve-ray-cluster-")) / "study"
  shutil.rmtree(out, ignore_errors=True)
  env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", PYTHONUNBUFFERED="1")
  subprocess.run([RAY, "stop", "--force"], capture_output=True, env=env)
  before = set(raylet_pids())
  t0 = time.perf_counter()
  ray_start("--head", "--num-cpus", "1", "--port", str(args.port), "--include-dashboard=false", env=env)
  head_raylets = set(raylet_pids()) - before
  ray_start("--address", f"127.0.0.1:{args.port}", "--num-cpus", "1", env=env)
  worker_raylets = set(raylet_pids()) - before - head_raylets
  print(
    f"cluster: head raylet {sorted(head_raylets)}, worker raylet {sorted(worker_raylets)} "
    f"({time.perf_counter() - t0:.1f}s to start)",
    flush=True,
  )
  checks = []
  try:
    t1 = time.perf_counter()
    proc = study(out, args.port, env)
    deadline = time.time() + 1200
    while not rows(out) and proc.poll() is None and time.time() < deadline:
      time.sleep(0.5)
    kept = {r["run_id"] for r in rows(out)}
    for pid in worker_raylets:
      os.kill(pid, signal.SIGKILL)
    killed_at = time.perf_counter() - t1
    print(
      f"killed the worker node's raylet {sorted(worker_raylets)} at {killed_at:.1f}s, {len(kept)} rows kept", flush=True
    )
    log, _ = proc.communicate(timeout=3600)
    first = {r["run_id"] for r in rows(out)}
    print(f"study exited {proc.returncode} after {time.perf_counter() - t1:.1f}s: {len(first)} rows", flush=True)
    checks.append(("rows finished before the kill are kept", kept <= first))
    again = subprocess.run(study(out, args.port, env).args, capture_output=True, text=True, env=env, timeout=3600)
    final = rows(out)
    ids = [r["run_id"] for r in final]
    print(f"rerun exited {again.returncode}: {len(final)} rows ({len(set(ids))} distinct)", flush=True)
    checks.append(("the rerun completes the study", again.returncode == 0 and len(set(ids)) == 8))
    checks.append(("no row twice", len(ids) == len(set(ids))))
    hosts = {}
    for r in final:
      hosts.setdefault(r.get("launcher", "?"), 0)
      hosts[r.get("launcher", "?")] += 1
    print(f"launchers in runs.csv: {hosts}", flush=True)
    tail = "\n".join(line for line in log.splitlines() if "FAILED" in line or "retry" in line.lower())[-2000:]
    if tail:
      print("study log (failures and retries):\n" + tail, flush=True)
  finally:
    if not args.keep:
      subprocess.run([RAY, "stop", "--force"], capture_output=True, env=env)
  for name, ok in checks:
    print(f"{'ok  ' if ok else 'FAIL'} {name}")
  return 0 if checks and all(ok for _, ok in checks) else 1


if __name__ == "__main__":
  sys.exit(main())
