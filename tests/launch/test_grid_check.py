"""benchmarks/grid_check.py (the whole-grid part of gpu_check.sh) in its tiny CPU mode."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def test_tiny_grid_check_times_one_program_and_projects_the_paper_preset(tmp_path):
  proc = subprocess.run(
    [
      sys.executable,
      str(REPO / "benchmarks/grid_check.py"),
      "--tiny",
      "--methods",
      "BRr",
      "DDQN",
      "--out",
      str(tmp_path),
    ],
    capture_output=True,
    text=True,
    timeout=600,
  )
  assert proc.returncode == 0, proc.stderr[-3000:]
  assert "projected paper preset" in proc.stdout
  out = json.loads((tmp_path / "grid_check.json").read_text())
  brr, ddqn = out["methods"]["BRr"], out["methods"]["DDQN"]
  assert (brr["runs"], brr["settings"], brr["traced"]) == (8, 4, ["learning_rate", "ranking_coef"])
  assert (ddqn["runs"], ddqn["settings"], ddqn["traced"]) == (4, 2, ["learning_rate"])
  for m in (brr, ddqn):
    assert m["seed_updates_per_s"] > 0 and m["calls"] >= 3 and m["eval_env_steps"] >= m["runs"] * 2
  # the projection is the paper grid at the measured rates: 9,450 runs of 2M updates, DDQN's runs at its
  # own rate, every other method's at the slower of the two
  p = out["paper_preset"]
  assert p["runs"] == 9450 and p["updates_per_run"] == 2_000_000
  slow = min(brr["seed_updates_per_s"], ddqn["seed_updates_per_s"])
  ddqn_runs, brr_runs = 3 * 3 * 6 * 5, 15 * 3 * 6 * 5  # lr x tasks x epsilons x seeds (x coefficients)
  others = 9450 - ddqn_runs - brr_runs
  want = 2e6 * (ddqn_runs / ddqn["seed_updates_per_s"] + brr_runs / brr["seed_updates_per_s"] + others / slow)
  assert p["update_hours"] == pytest.approx(want / 3600, rel=1e-9)
  assert p["hours"] == pytest.approx(p["update_hours"] + p["eval_hours"])
