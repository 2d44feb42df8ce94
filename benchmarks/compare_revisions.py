"""Runs a benchmark script on two revisions of rbve in one run and prints their ratio.

Each revision is exported (`git archive`) into a temporary rbve/ package tree laid out as it installs
(core/ -> rbve/, agents/ -> rbve/agents/, ...), and the benchmark script of the CURRENT checkout runs
against each tree in its own process, alternating base / head `--rounds` times so that both see the same
machine load. The benchmark must print lines `NAME ... VALUE updates/s` (learner_benchmark.py does);
the table gives, per line name, the median over rounds for each revision and head / base.

  python benchmarks/compare_revisions.py --base 1b7ff4a --head HEAD -- --agents B BRr DDQN --repeats 3
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("agents", "datasets", "experiments", "launch", "environments", "studies")


def export_tree(rev: str, out: Path) -> Path:
  """`rev` laid out as the installed package: out/rbve/{core files, agents/, datasets/, ...}."""
  src = out / "src"
  src.mkdir(parents=True)
  archive = subprocess.run(["git", "-C", str(REPO), "archive", rev], check=True, capture_output=True).stdout
  subprocess.run(["tar", "-x", "-C", str(src)], input=archive, check=True)
  pkg = out / "rbve"
  shutil.copytree(src / "core", pkg)
  for name in PACKAGES:
    if (src / name).is_dir():
      shutil.copytree(src / name, pkg / name)
  return out


def run_once(tree: Path, script: Path, args: list[str]) -> dict[str, float]:
  env = {**_base_env(), "PYTHONPATH": str(tree), "PATH": "/usr/bin:/bin"}
  done = subprocess.run(
    [sys.executable, "-u", str(script), *args], cwd=str(tree), env=env, capture_output=True, text=True
  )
  if done.returncode != 0:
    raise SystemExit(f"{script.name} failed on {tree}:\n{done.stderr[-3000:]}")
  values = {}
  for line in done.stdout.splitlines():
    if line.startswith("result "):
      for item in line.split()[1:]:
        name, value = item.rsplit("=", 1)
        values[name] = float(value)
  return values


def _base_env() -> dict[str, str]:
  keep = ("HOME", "OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE", "XLA_FLAGS", "JAX_PLATFORMS", "TMPDIR")
  return {k: os.environ[k] for k in keep if k in os.environ}


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--base", required=True, help="git revision to compare against")
  parser.add_argument("--head", default="HEAD", help="git revision under test (default HEAD)")
  parser.add_argument("--script", default=str(REPO / "benchmarks" / "learner_benchmark.py"))
  parser.add_argument("--rounds", type=int, default=3, help="alternating runs per revision")
  parser.add_argument("args", nargs="*", help="arguments after -- go to the benchmark script")
  a = parser.parse_args()
  results: dict[str, dict[str, list[float]]] = {"base": {}, "head": {}}
  with tempfile.TemporaryDirectory() as tmp:
    trees = {"base": export_tree(a.base, Path(tmp) / "base"), "head": export_tree(a.head, Path(tmp) / "head")}
    for r in range(a.rounds):
      for side in ("base", "head") if r % 2 == 0 else ("head", "base"):
        for name, value in run_once(trees[side], Path(a.script), a.args).items():
          results[side].setdefault(name, []).append(value)
        print(f"round {r + 1}/{a.rounds}: {side} done", file=sys.stderr)
  print(f"{'line':<40} {a.base:>12} {a.head:>12} {'head/base':>10}")
  for name in results["base"]:
    if name not in results["head"]:
      continue
    b, h = statistics.median(results["base"][name]), statistics.median(results["head"][name])
    print(f"{name:<40} {b:>12,.0f} {h:>12,.0f} {h / b:>10.3f}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
