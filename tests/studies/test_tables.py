"""The results table and figures on a fixture CSV with means and standard errors worked by hand."""

from __future__ import annotations

import csv
import math

import pytest

from rbve import errors
from rbve.experiments import sweeps
from rbve.studies import figures, tables

# method, setting, task, epsilon, seed, score
_FIXTURE = [
  # DDQN, lr=0.0001: catch eps 0 -> 1, 2, 3 (mean 2, sd 1, se 1/sqrt 3);
  # eps 0.5 -> 10, 12 (mean 11, se 1)
  ("DDQN", "lr=0.0001", "catch", 0.0, 0, 1.0),
  ("DDQN", "lr=0.0001", "catch", 0.0, 1, 2.0),
  ("DDQN", "lr=0.0001", "catch", 0.0, 2, 3.0),
  ("DDQN", "lr=0.0001", "catch", 0.5, 0, 10.0),
  ("DDQN", "lr=0.0001", "catch", 0.5, 1, 12.0),
  # DDQN, lr=0.0003: eps 0 -> 4, 4, 7 (mean 5, sd sqrt 3, se 1); eps 0.5 -> 0, 2 (mean 1, se 1)
  ("DDQN", "lr=0.0003", "catch", 0.0, 0, 4.0),
  ("DDQN", "lr=0.0003", "catch", 0.0, 1, 4.0),
  ("DDQN", "lr=0.0003", "catch", 0.0, 2, 7.0),
  ("DDQN", "lr=0.0003", "catch", 0.5, 0, 0.0),
  ("DDQN", "lr=0.0003", "catch", 0.5, 1, 2.0),
  # BRr, one setting, one seed per cell: no standard error
  ("BRr", "lr=0.0001 coef=0.05", "catch", 0.0, 0, 3.0),
  ("BRr", "lr=0.0001 coef=0.05", "catch", 0.5, 0, -1.5),
]


def _write(path, rows=_FIXTURE):
  with path.open("w", newline="") as f:
    w = csv.writer(f)
    w.writerow(["run_id", "method", "setting", "task", "epsilon", "seed", "score", "wall_time_s"])
    for i, r in enumerate(rows):
      w.writerow([f"run{i}", *r, 1.0])
  return path


def test_mean_and_standard_error_by_hand():
  assert tables.mean_stderr([1.0, 2.0, 3.0]) == pytest.approx((2.0, 1 / math.sqrt(3)))
  assert tables.mean_stderr([4.0, 4.0, 7.0]) == pytest.approx((5.0, 1.0))
  mean, se = tables.mean_stderr([3.0])
  assert mean == 3.0 and math.isnan(se)


def test_cell_stats_and_best_setting_per_cell(tmp_path):
  rows = tables.read_rows(_write(tmp_path / "runs.csv"))
  stats = {(s.method, s.setting, s.task, s.epsilon): s for s in tables.cell_stats(rows)}
  s = stats[("DDQN", "lr=0.0003", "catch", 0.0)]
  assert s.n == 3 and s.mean == pytest.approx(5.0) and s.stderr == pytest.approx(1.0)
  assert s.scores == (4.0, 4.0, 7.0)
  chosen = tables.best_settings(list(stats.values()), "cell")
  assert chosen[("DDQN", "catch", 0.0)].setting == "lr=0.0003"  # 5 > 2
  assert chosen[("DDQN", "catch", 0.5)].setting == "lr=0.0001"  # 11 > 1
  # One setting per task: lr=0.0001 averages (2 + 11) / 2 = 6.5 > lr=0.0003's (5 + 1) / 2 = 3.
  per_task = tables.best_settings(list(stats.values()), "task")
  assert {k: v.setting for k, v in per_task.items() if k[0] == "DDQN"} == {
    ("DDQN", "catch", 0.0): "lr=0.0001",
    ("DDQN", "catch", 0.5): "lr=0.0001",
  }


def test_markdown_table_reports_the_best_setting_with_mean_and_stderr(tmp_path):
  csv_path = _write(tmp_path / "runs.csv")
  text = tables.write_table(csv_path, tmp_path / "table.md", method_order=("BRr", "DDQN"))
  lines = text.splitlines()
  assert lines[0] == "| method | catch ε=0 | catch ε=0.5 |"
  assert lines[2] == "| BRr | 3.00 | -1.50 |"  # single seed: no ± part
  assert lines[3] == "| DDQN | 5.00 ± 1.00 | 11.00 ± 1.00 |"
  assert "| DDQN | lr=0.0003 | lr=0.0001 |" in text  # the chosen settings table
  assert (tmp_path / "table.md").read_text() == text
  per_task = tables.markdown_table(tables.read_rows(csv_path), select="task", digits=3)
  assert "| DDQN | 2.000 ± 0.577 | 11.000 ± 1.000 |" in per_task


def test_a_rerun_row_of_the_same_seed_replaces_the_old_one_and_empty_scores_are_skipped(tmp_path):
  rows = _FIXTURE + [
    ("DDQN", "lr=0.0003", "catch", 0.0, 2, 4.0),  # seed 2 again: 4, 4, 4 -> 4 ± 0
    ("DDQN", "lr=0.0003", "catch", 0.5, 5, ""),
  ]
  stats = {
    (s.method, s.setting, s.task, s.epsilon): s
    for s in tables.cell_stats(tables.read_rows(_write(tmp_path / "r.csv", rows)))
  }
  s = stats[("DDQN", "lr=0.0003", "catch", 0.0)]
  assert (s.n, s.mean, s.stderr) == (3, 4.0, 0.0)
  assert stats[("DDQN", "lr=0.0003", "catch", 0.5)].n == 2


def test_setting_is_derived_from_lr_and_coefficient_and_bad_input_is_named(tmp_path):
  spec = sweeps.RunSpec(
    study="t", method="BR", task="catch", epsilon=0.1, seed=3, learning_rate=3e-4, coefficient=0.05, num_steps=10
  )
  row = {**spec.to_dict(), "score": 1.0}
  row.pop("setting", None)
  (stat,) = tables.cell_stats([row])
  assert stat.setting == "lr=0.0003 coef=0.05" == spec.setting
  with pytest.raises(errors.ConfigError, match="missing columns \\['seed'\\]"):
    tables.cell_stats([{"method": "B", "task": "catch", "epsilon": 0, "score": 1}])
  with pytest.raises(errors.ConfigError, match="does not exist"):
    tables.read_rows(tmp_path / "nope.csv")
  with pytest.raises(errors.ConfigError, match="select"):
    tables.best_settings([], "best")


def test_score_vs_epsilon_series_and_figure(tmp_path):
  rows = tables.read_rows(_write(tmp_path / "runs.csv"))
  series = figures.score_vs_epsilon_series(rows, "catch")
  eps, means, ses = series["DDQN"]
  assert eps == [0.0, 0.5]
  assert means == pytest.approx([5.0, 11.0]) and ses == pytest.approx([1.0, 1.0])
  (path,) = figures.score_vs_epsilon(rows, tmp_path / "figs")
  assert path.name == "score_vs_epsilon_catch.png"
  assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 5000


def test_sweep_grid_sizes_and_stable_run_ids():
  paper = sweeps.make_runs(sweeps.PAPER)
  # 6 methods with a coefficient x 15 settings + 5 without x 3; x 3 tasks x 6 epsilons x 5 seeds.
  assert len(paper) == (6 * 15 + 5 * 3) * 3 * 6 * 5
  assert len({r.run_id for r in paper}) == len(paper)
  assert all(r.num_steps == 2_000_000 and r.batch_size == 128 for r in paper)
  one = [r for r in paper if r.method == "CQL" and r.coefficient == 0.1][0]
  assert one.agent_overrides() == {"learning_rate": 8e-5, "batch_size": 128, "cql_coef": 0.1}
  again = sweeps.RunSpec.from_dict({k: str(v) for k, v in one.to_dict().items()})
  assert again == one and again.run_id == one.run_id
  assert one.run_id.startswith("CQL_cartpole_eps0_seed0_lr8e-05_coef0.1_")
  reduced = sweeps.make_runs(sweeps.REDUCED, methods=["BRr", "DDQN"], tasks=["catch"])
  assert {(r.method, r.coefficient) for r in reduced} == {("BRr", 0.05), ("DDQN", None)}
  assert len(sweeps.group_by_seeds(reduced)) == 2 * 3  # (method x epsilon) cells, 2 seeds each
  with pytest.raises(errors.ConfigError, match="--tasks"):
    sweeps.make_runs(sweeps.REDUCED, tasks=["pong"])


def test_protocol_score_averages_the_final_window():
  history = [(0, 0.0), (250, 1.0), (500, 2.0), (750, 4.0), (1000, 6.0)]
  assert sweeps.protocol_score(history, 1000, 0.25) == pytest.approx(5.0)  # steps 750 and 1000
  assert sweeps.protocol_score(history, 1000, 0.1) == pytest.approx(6.0)
  assert sweeps.protocol_score([(100, 3.0)], 1000, 0.1) == 3.0  # none inside: the last one
  with pytest.raises(errors.ConfigError):
    sweeps.protocol_score([], 1000, 0.1)
