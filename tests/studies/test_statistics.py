"""rbve.studies.statistics against hand-computed values on tiny score sets (rliable's definitions)."""

import numpy as np
import pytest

from rbve.errors import ConfigError
from rbve.studies import statistics as st

# ------------------------------------------------------------------------------------------------
# Point estimates.


def test_iqm_of_known_arrays():
  assert st.iqm({"a": np.arange(1, 9)}) == 4.5  # drop 1, 2 and 7, 8: mean(3, 4, 5, 6)
  assert st.iqm(np.array([[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0]])) == 4.5  # pooled over runs x tasks
  assert st.iqm({"a": [0.0, 0.0, 1.0, 2.0, 3.0, 100.0]}) == 1.5  # n = 6: floor(1.5) = 1 from each end
  assert st.iqm({"a": [7.0]}) == 7.0
  scipy_stats = pytest.importorskip("scipy.stats")
  x = np.random.default_rng(0).normal(size=(7, 5))
  for n in range(1, 36):
    flat = x.reshape(-1)[:n]
    assert st.iqm({"a": flat}) == pytest.approx(scipy_stats.trim_mean(flat, 0.25), rel=1e-12)


def test_median_and_mean_are_over_task_means():
  scores = {"a": [1.0, 3.0], "b": [10.0, 20.0], "c": [0.0, 0.0]}  # task means 2, 15, 0
  assert st.median(scores) == 2.0
  assert st.mean(scores) == pytest.approx(17 / 3)
  metrics = st.aggregate_metrics(scores)
  assert metrics["median"] == 2.0 and metrics["mean"] == pytest.approx(17 / 3)
  assert metrics["IQM"] == 3.5  # pooled 0 0 1 3 10 20: cut 1 from each end -> (0 + 1 + 3 + 10) / 4


def test_optimality_gap_by_hand():
  # min(x, 1) = [0.5, 1, 0.2, 1]: mean 0.675, gap 0.325.
  assert st.optimality_gap({"a": [0.5, 1.5], "b": [0.2, 1.0]}) == pytest.approx(0.325)
  # Normalised Atari: gamma = 100; [50, 150, 100] -> mean(min) = 250 / 3.
  assert st.optimality_gap({"g": [50.0, 150.0, 100.0]}, gamma=100.0) == pytest.approx(100 - 250 / 3)
  assert st.optimality_gap({"a": [2.0, 3.0]}) == 0.0


def test_probability_of_improvement_mann_whitney_form():
  x, y = [1.0, 2.0, 3.0], [2.0, 2.0, 0.0]
  # 1 beats 0 (1); 2 beats 0 and ties two 2s (1 + 2 * 0.5); 3 beats all three: 6 / 9.
  assert st.probability_of_improvement({"t": x}, {"t": y}) == pytest.approx(2 / 3)
  assert st.probability_of_improvement({"t": y}, {"t": x}) == pytest.approx(1 / 3)
  # Mean over the common tasks; a task of one method only is left out.
  px = {"t": x, "u": [0.0], "only_x": [9.0]}
  assert st.probability_of_improvement(px, {"t": y, "u": [1.0]}) == pytest.approx((2 / 3 + 0) / 2)
  assert st.probability_of_improvement({"t": x}, {"t": x}) == 0.5
  scipy_stats = pytest.importorskip("scipy.stats")
  u = scipy_stats.mannwhitneyu(x, y, alternative="greater").statistic
  assert st.probability_of_improvement({"t": x}, {"t": y}) == pytest.approx(u / 9)


def test_bsuite_normalized_score():
  np.testing.assert_allclose(
    st.bsuite_normalized_score("catch", np.array([-1.0, 0.2, 1.0])), [0.0, 0.5, 1.0]
  )  # 1 - (1 - 0.2) / 1.6 = 0.5; -1 clips to 0
  assert st.bsuite_normalized_score("cartpole", 500.0) == 0.5
  np.testing.assert_allclose(
    st.bsuite_normalized_score("mountain_car", np.array([-100.0, -600.0, -1000.0])), [1.0, 0.5, 0.1]
  )
  with pytest.raises(ConfigError, match="deep_sea"):
    st.bsuite_normalized_score("deep_sea", 1.0)


# ------------------------------------------------------------------------------------------------
# Stratified bootstrap intervals.


def test_interval_of_two_runs_by_hand():
  # One task, runs {0, 1}: a replicate's mean is 0, 0.5 or 1 with probabilities 1/4, 1/2, 1/4,
  # so the 95% percentile interval is [0, 1] around the point estimate 0.5.
  est = st.aggregate_intervals({"t": [0.0, 1.0]}, reps=4000, seed=3)
  assert (est["mean"].value, est["mean"].low, est["mean"].high) == (0.5, 0.0, 1.0)
  # A 50% interval keeps the middle value only.
  assert st.aggregate_intervals({"t": [0.0, 1.0]}, reps=4000, confidence=0.5)["mean"].low == 0.5


def test_bootstrap_is_stratified_over_runs_within_tasks():
  # Runs agree within each task: every replicate keeps each task's value, so intervals have zero
  # width, however different the tasks are (resampling tasks or pooled runs would not).
  est = st.aggregate_intervals({"a": [1.0, 1.0, 1.0], "b": [5.0, 5.0, 5.0]}, gamma=10.0)
  for name in st.METRICS:
    assert est[name].low == est[name].value == est[name].high
  assert est["mean"].value == 3.0
  # One run per task: nothing to resample, the interval is the point.
  one = st.aggregate_intervals({"a": [0.2], "b": [0.9]})["IQM"]
  assert one.low == one.high == one.value


def test_intervals_contain_the_estimate_shrink_with_runs_and_are_seeded():
  rng = np.random.default_rng(0)

  def scores(runs):
    return {f"t{t}": rng.normal(loc=t / 4, scale=0.3, size=runs) for t in range(4)}

  few, many = scores(5), scores(80)
  widths = {}
  for name, s in (("few", few), ("many", many)):
    est = st.aggregate_intervals(s, reps=1000, seed=1)
    for metric in st.METRICS:
      assert est[metric].low <= est[metric].value <= est[metric].high
    widths[name] = {m: est[m].high - est[m].low for m in st.METRICS}
  for metric in ("IQM", "median", "mean", "optimality_gap"):
    assert widths["many"][metric] < 0.5 * widths["few"][metric], metric
  assert st.aggregate_intervals(few, reps=500, seed=7) == st.aggregate_intervals(few, reps=500, seed=7)
  assert st.aggregate_intervals(few, reps=500, seed=7) != st.aggregate_intervals(few, reps=500, seed=8)


def test_probability_of_improvement_interval():
  x, y = {"t": [1.0, 2.0, 3.0], "u": [5.0, 6.0]}, {"t": [2.0, 2.0, 0.0], "u": [0.0, 7.0]}
  est = st.probability_of_improvement_interval(x, y, reps=2000, seed=0)
  assert est.value == pytest.approx((2 / 3 + 0.5) / 2)
  assert 0.0 <= est.low <= est.value <= est.high <= 1.0 and est.high > est.low
  assert est == st.probability_of_improvement_interval(x, y, reps=2000, seed=0)
  # Clear separation in every run: P = 1 in every replicate.
  sure = st.probability_of_improvement_interval({"t": [5.0, 6.0]}, {"t": [0.0, 1.0]})
  assert (sure.value, sure.low, sure.high) == (1.0, 1.0, 1.0)
  with pytest.raises(ConfigError, match="share no task"):
    st.probability_of_improvement({"a": [1.0]}, {"b": [1.0]})


def test_performance_profile_by_hand():
  profile = st.performance_profile({"a": [0.1, 0.5], "b": [0.9, 0.9]}, [0.0, 0.5, 0.9], reps=500)
  np.testing.assert_array_equal(profile.fraction, [1.0, 0.5, 0.0])  # strictly above tau
  assert np.all(profile.low <= profile.fraction) and np.all(profile.fraction <= profile.high)
  assert profile.low[0] == profile.high[0] == 1.0  # every run is above 0 in every replicate
  # Task a's runs straddle 0.5: a replicate has 0, 1 or 2 of its runs above 0.3 -> [0.5, 1].
  p = st.performance_profile({"a": [0.1, 0.5], "b": [0.9, 0.9]}, [0.3], reps=4000)
  assert (p.fraction[0], p.low[0], p.high[0]) == (0.75, 0.5, 1.0)


def test_bad_inputs_raise_config_errors():
  with pytest.raises(ConfigError, match="at least one run"):
    st.iqm({"a": []})
  with pytest.raises(ConfigError, match="non-finite"):
    st.iqm({"a": [1.0, float("nan")]})
  with pytest.raises(ConfigError, match="matrix"):
    st.iqm(np.ones(3))
  with pytest.raises(ConfigError, match="reps"):
    st.aggregate_intervals({"a": [1.0]}, reps=0)
  with pytest.raises(ConfigError, match="confidence"):
    st.aggregate_intervals({"a": [1.0]}, confidence=1.5)


# ------------------------------------------------------------------------------------------------
# Rows and reports.


def test_scores_from_rows_groups_methods_tasks_and_seeds():
  rows = [
    {"method": "B", "task": "catch", "epsilon": "0.1", "seed": "0", "score": "0.5"},
    {"method": "B", "task": "catch", "epsilon": "0.1", "seed": "1", "score": "0.7"},
    {"method": "B", "task": "catch", "epsilon": "0.1", "seed": "0", "score": "0.6"},  # rerun replaces
    {"method": "B", "task": "catch", "epsilon": "0.2", "seed": "0", "score": ""},  # unfinished
    {"method": "DDQN", "task": "cartpole", "epsilon": "0", "seed": "0", "score": "3"},
  ]
  out = st.scores_from_rows(rows, task_keys=("task", "epsilon"))
  assert sorted(out) == ["B", "DDQN"]
  assert list(out["B"]) == ["catch eps=0.1"]
  np.testing.assert_array_equal(out["B"]["catch eps=0.1"], [0.6, 0.7])
  np.testing.assert_array_equal(out["DDQN"]["cartpole eps=0"], [3.0])
  with pytest.raises(ConfigError, match="missing columns"):
    st.scores_from_rows([{"method": "B", "seed": 0}])


def test_write_report_writes_tables_pairs_and_the_profile_figure(tmp_path):
  per_method = {
    "BRr": {"t": [0.8, 0.9], "u": [0.6, 0.7]},
    "DDQN": {"t": [0.1, 0.2], "u": [0.5, 0.6]},
    "CQL": {"t": [0.4, 0.5]},
  }
  paths = st.write_report(tmp_path, per_method, reps=200, taus=[0.0, 0.5, 1.0])
  header, *rows = paths["aggregates_csv"].read_text().splitlines()
  assert header.split(",") == list(st.AGGREGATE_HEADER)
  assert [r.split(",")[:3] for r in rows] == [["BRr", "2", "4"], ["DDQN", "2", "4"], ["CQL", "1", "2"]]
  assert float(rows[0].split(",")[3]) == pytest.approx(0.75)  # IQM of 0.6 0.7 0.8 0.9
  improvement = paths["improvement_csv"].read_text().splitlines()
  # BRr beats DDQN in every run of t and in 3 of 4 pairs of u, ties 1 in 4 (0.6 = 0.6): (1 + 0.875) / 2.
  assert improvement[1].split(",")[:4] == ["BRr", "DDQN", "2", "0.9375"]
  assert improvement[2].split(",")[:3] == ["BRr", "CQL", "1"]  # the common task only
  assert len(improvement) == 3  # QRr vs DDQN: QRr did not run
  text = paths["aggregates_md"].read_text()
  assert "| BRr | DDQN | 2 | 0.938 [" in text and "| CQL | 1 | 2 |" in text
  profile = paths["profile_csv"].read_text().splitlines()
  assert len(profile) == 1 + 3 * 3 and profile[1].startswith("BRr,0,1,1,1")
  assert paths["profile_png"].stat().st_size > 1000


def _bsuite_rows():
  """Two methods x two learning rates x (catch eps 0, cartpole eps 0.1) x seeds 0, 1."""
  rows = []
  raw = {
    ("BRr", 1e-4): (0.2, 0.6, 500.0, 700.0),
    ("BRr", 3e-4): (-1.0, -1.0, 100.0, 100.0),
    ("DDQN", 1e-4): (-0.6, 0.2, 200.0, 300.0),
    ("DDQN", 3e-4): (-1.0, -0.2, 400.0, 400.0),
  }
  for (method, lr), (c0, c1, p0, p1) in raw.items():
    for task, eps, scores in (("catch", 0.0, (c0, c1)), ("cartpole", 0.1, (p0, p1))):
      for seed, score in enumerate(scores):
        rows.append(
          {
            "method": method,
            "learning_rate": str(lr),
            "coefficient": "",
            "task": task,
            "epsilon": str(eps),
            "seed": str(seed),
            "score": str(score),
          }
        )
  return rows


def test_bsuite_scores_take_the_table_setting_and_normalise():
  out = st.bsuite_scores(_bsuite_rows(), method_order=("DDQN", "BRr"))
  assert list(out) == ["DDQN", "BRr"]
  # catch: 1 - (1 - r) / 1.6; cartpole: r / 1000. BRr's best setting is lr 1e-4 on both cells.
  np.testing.assert_allclose(out["BRr"]["catch eps=0"], [0.5, 0.75])
  np.testing.assert_allclose(out["BRr"]["cartpole eps=0.1"], [0.5, 0.7])
  # DDQN: lr 1e-4 on catch (mean -0.2 > -0.6), lr 3e-4 on cartpole (400 > 250).
  np.testing.assert_allclose(out["DDQN"]["catch eps=0"], [0.0, 0.5])
  np.testing.assert_allclose(out["DDQN"]["cartpole eps=0.1"], [0.4, 0.4])
  # 'global': one setting per method over both cells (DDQN: lr 3e-4, mean of cell means 199.7 > 124.9).
  np.testing.assert_allclose(st.bsuite_scores(_bsuite_rows(), select="global")["DDQN"]["catch eps=0"], [0.0, 0.25])


def test_grouped_bsuite_scores_label_groups():
  out = st.grouped_bsuite_scores(_bsuite_rows(), ("learning_rate",))
  assert sorted(out) == [
    "BRr learning_rate=0.0001",
    "BRr learning_rate=0.0003",
    "DDQN learning_rate=0.0001",
    "DDQN learning_rate=0.0003",
  ]
  np.testing.assert_allclose(out["BRr learning_rate=0.0003"]["catch eps=0"], [0.0, 0.0])


# ------------------------------------------------------------------------------------------------
# The studies' reports (tiny synthetic runs.csv files).


def _write_csv(path, rows):
  import csv

  header = list(dict.fromkeys(k for r in rows for k in r))
  with open(path, "w", newline="") as f:
    w = csv.DictWriter(f, header)
    w.writeheader()
    w.writerows(rows)


def test_bsuite_study_writes_aggregates_beside_the_table(tmp_path):
  from rbve.studies import bsuite_study

  _write_csv(tmp_path / "runs.csv", _bsuite_rows())
  table, figs = bsuite_study.write_outputs(tmp_path)
  assert table.exists() and tmp_path / "figures" / "aggregates_profile.png" in figs
  rows = {r["method"]: r for r in _csv_rows(tmp_path / "aggregates.csv")}
  # BRr's normalised runs 0.5, 0.75 (catch) and 0.5, 0.7 (cartpole): IQM mean(0.5, 0.7) = 0.6,
  # mean of task means (0.625 + 0.6) / 2, optimality gap 1 - 0.6125.
  assert float(rows["BRr"]["IQM"]) == pytest.approx(0.6)
  assert float(rows["BRr"]["mean"]) == pytest.approx(0.6125)
  assert float(rows["BRr"]["optimality_gap"]) == pytest.approx(0.3875)
  assert (rows["BRr"]["tasks"], rows["BRr"]["runs"]) == ("2", "4")
  # P(BRr > DDQN): catch 0.5, 0.75 vs 0, 0.5 -> 3.5 / 4; cartpole 0.5, 0.7 vs 0.4, 0.4 -> 1.
  (pair,) = _csv_rows(tmp_path / "aggregates_improvement.csv")
  assert (pair["X"], pair["Y"], float(pair["P(X>Y)"])) == ("BRr", "DDQN", 0.9375)
  assert "| BRr | DDQN | 2 |" in (tmp_path / "aggregates.md").read_text()


def _csv_rows(path):
  import csv

  with open(path, newline="") as f:
    return list(csv.DictReader(f))


def test_atari_table_reports_aggregates_of_normalised_scores(tmp_path):
  import json

  from rbve.studies import atari_scores, atari_table

  raw = {
    ("BRr", "Pong"): (10.0, 15.0),
    ("BRr", "Breakout"): (50.0, 80.0),
    ("DDQN", "Pong"): (-5.0, 0.0),
    ("DDQN", "Breakout"): (30.0, 20.0),
  }
  specs, rows = [], []
  for (agent, game), scores in raw.items():
    for run, score in enumerate(scores, start=1):
      spec = atari_table.AtariRun(game=game, agent=agent, run=run, num_steps=4, eval_episodes=1, max_eval_frames=100)
      specs.append(spec)
      rows.append({"run_id": spec.run_id, "agent": agent, "game": game, "run": run, "raw_score": score})
  _write_csv(tmp_path / "runs.csv", rows)
  paths = atari_table.write_outputs(tmp_path, specs, reps=200)
  assert paths["aggregates_md"] == tmp_path / "tables" / "aggregates.md"
  assert paths["profile_png"].stat().st_size > 1000
  normalized = {g: atari_scores.normalized_score(g, np.array(raw[("BRr", g)])) for g in ("Pong", "Breakout")}
  summary = json.loads((tmp_path / "summary.json").read_text())
  iqm = summary["BRr"]["aggregates"]["IQM"]
  assert iqm["value"] == pytest.approx(st.iqm(normalized))
  assert iqm["low"] <= iqm["value"] <= iqm["high"]
  assert summary["BRr"]["aggregates"]["optimality_gap"]["value"] == pytest.approx(
    st.optimality_gap(normalized, gamma=100.0)
  )
  (pair,) = _csv_rows(tmp_path / "tables" / "aggregates_improvement.csv")
  assert (pair["X"], pair["Y"], float(pair["P(X>Y)"])) == ("BRr", "DDQN", 1.0)


def test_coverage_analysis_reports_aggregates_and_pairs(tmp_path):
  from rbve.studies import analyses

  rows = [
    dict(r, method={"BRr": "BR", "DDQN": "BC"}[r["method"]]) for r in _bsuite_rows() if r["learning_rate"] == "0.0001"
  ]
  _, figs = analyses.summarise_coverage(rows, tmp_path)
  assert tmp_path / "coverage_aggregates_profile.png" in figs
  (pair,) = _csv_rows(tmp_path / "coverage_aggregates_improvement.csv")
  # BR's runs 0.5, 0.75 | 0.5, 0.7 against BC's 0, 0.5 | 0.2, 0.3: 3.5 / 4 and 1.
  assert (pair["X"], pair["Y"], float(pair["P(X>Y)"])) == ("BR", "BC", 0.9375)
