"""The memory-chain coverage study (figure 8's protocol) end to end at a tiny scale."""

import argparse

from rbve.studies import memory_coverage


def test_study_writes_runs_curves_and_figure_and_resumes(tmp_path):
  parser = argparse.ArgumentParser()
  memory_coverage.add_arguments(parser)
  args = parser.parse_args(
    [
      "--out",
      str(tmp_path / "study"),
      "--agents",
      "BC",
      "BR",
      "--epsilons",
      "0",
      "0.25",
      "--seeds",
      "0",
      "--memory-length",
      "3",
      "--episodes",
      "40",
      "--updates",
      "20",
      "--eval-every",
      "10",
      "--eval-episodes",
      "4",
      "--batch-size",
      "4",
      "--hidden",
      "8",
      "--data-root",
      str(tmp_path / "data"),
    ]
  )
  assert memory_coverage.run(args) == 0
  out = tmp_path / "study"
  runs = (out / "runs.csv").read_text().splitlines()
  assert runs[0].split(",")[:5] == ["step", "agent", "epsilon", "seed", "score"]
  assert sorted(r.split(",")[1] + "@" + r.split(",")[2] for r in runs[1:]) == ["BC@0.0", "BC@0.25", "BR@0.0", "BR@0.25"]
  assert all(-1.0 <= float(r.split(",")[4]) <= 1.0 for r in runs[1:])
  assert len((out / "curves.csv").read_text().splitlines()) == 1 + 4 * 2  # evaluations at 10 and 20
  assert (out / "coverage.png").stat().st_size > 1000
  assert memory_coverage.run(args) == 0  # a rerun skips the finished runs
  assert (out / "runs.csv").read_text().splitlines() == runs
