"""The analyses: appendix A's dynamics against closed forms, run lists, aggregation and figures."""

from __future__ import annotations

import argparse

import pytest

from rbve import errors
from rbve.studies import analyses, tables


@pytest.fixture(scope="module")
def appendix_a_rows(tmp_path_factory):
  out = tmp_path_factory.mktemp("appendix_a")
  csv_path, fig = analyses.appendix_a_study(out, steps=300, learning_rate=1e-2, record_every=20, gd_learning_rate=0.01)
  assert fig.exists() and fig.stat().st_size > 10_000
  return tables.read_rows(csv_path)


def _trace(rows, optimiser, method, key="w"):
  pts = [r for r in rows if r["optimiser"] == optimiser and r["method"] == method]
  return [int(r["step"]) for r in pts], [float(r[key]) for r in pts]


def test_appendix_a_gradient_descent_follows_eq_12(appendix_a_rows):
  # Q-learning: grad_w = (1 - gamma beta) w, so w_t = (1 + lr (gamma beta - 1))^t = 1.0098^t.
  steps, w = _trace(appendix_a_rows, "gd", "Q")
  assert steps[-1] == 300
  assert w[-1] == pytest.approx(1.0098**300, rel=1e-3)  # about 18.7: grows without bound
  # Its max over actions at s3 is beta w and Q(s1, a1) = u2 chases gamma w.
  _, q3 = _trace(appendix_a_rows, "gd", "Q", "max_q_s3")
  assert q3[-1] == pytest.approx(2 * w[-1], rel=1e-5)
  # B: s3 has no dataset action, the third tuple's target is 0 and grad_w = w: w_t = 0.99^t.
  _, wb = _trace(appendix_a_rows, "gd", "B")
  assert wb[-1] == pytest.approx(0.99**300, rel=1e-3)


def test_appendix_a_learner_q_diverges_while_b_and_qrr_stay_bounded(appendix_a_rows):
  _, wq = _trace(appendix_a_rows, "adam", "Q")
  assert all(b > a for a, b in zip(wq, wq[1:]))  # monotone growth under Adam
  assert wq[-1] > 3.0
  _, wb = _trace(appendix_a_rows, "adam", "B")
  assert abs(wb[-1]) < 0.05
  _, q3 = _trace(appendix_a_rows, "adam", "QRr", "max_q_s3")
  _, alpha = _trace(appendix_a_rows, "adam", "QRr", "alpha")
  assert max(abs(q) for q in q3) <= 1.0 + 1e-6  # |alpha tanh(.)| <= alpha <= 1
  assert alpha[0] == 1.0 and alpha[-1] < 1.0


def test_fraction_ranking_and_coverage_run_lists():
  preset = analyses.ANALYSIS_PRESETS["reduced"]
  frac = analyses.fraction_runs(preset)
  assert len(frac) == 4 * 4 * 2
  assert {r.load_fraction for r in frac} == {1.0, 0.5, 0.1, 0.01}
  assert {r.task for r in frac} == {"cartpole"}
  assert {r.method for r in frac} == {"DDQN", "B", "QR", "QRr"}
  assert len({r.run_id for r in frac}) == len(frac)
  assert {(r.method, r.coefficient) for r in frac} == {("DDQN", None), ("B", None), ("QR", 0.05), ("QRr", 0.05)}
  rank = analyses.ranking_runs(preset)
  assert sorted({r.coefficient for r in rank}) == [0.0, 0.005, 0.01, 0.05, 0.1, 1.0]
  assert rank[0].agent_overrides()["ranking_coef"] == 0.0
  with pytest.raises(errors.ConfigError, match="no ranking coefficient"):
    analyses.ranking_runs(preset, methods=["DDQN"])
  cov = analyses.coverage_runs(preset)
  assert {r.method for r in cov} == {"BC", "B", "BR", "DDQN"} and len(cov) == 4 * 2 * 3 * 2
  paper = analyses.coverage_runs(analyses.ANALYSIS_PRESETS["paper"])
  assert len(paper) == 4 * 3 * 6 * 5 and {r.num_steps for r in paper} == {2_000_000}


def _rows(by, values):
  out = []
  for method, x, seed, oe, score, gap in values:
    out.append(
      {
        "method": method,
        by: x,
        "seed": seed,
        "overestimation_error": oe,
        "score": score,
        "train_action_gap": gap,
        "task": "cartpole",
        "epsilon": 0.0,
      }
    )
  return out


def test_fraction_and_ranking_summaries_by_hand(tmp_path):
  rows = _rows(
    "load_fraction",
    [
      ("DDQN", 1.0, 0, 1.0, 10.0, 0),
      ("DDQN", 1.0, 1, 3.0, 20.0, 0),
      ("DDQN", 0.01, 0, 30.0, 1.0, 0),
      ("DDQN", 0.01, 1, 50.0, 3.0, 0),
      ("B", 0.01, 0, 0.5, 5.0, 0),
    ],
  )
  csv_path, fig = analyses.summarise_fraction(rows, tmp_path)
  points = {(p["method"], float(p["load_fraction"])): p for p in tables.read_rows(csv_path)}
  p = points[("DDQN", 0.01)]
  assert float(p["overestimation_error_mean"]) == 40.0
  assert float(p["overestimation_error_se"]) == 10.0
  assert float(points[("DDQN", 1.0)]["score_mean"]) == 15.0 and points[("B", 0.01)]["n"] == "1"
  assert fig.read_bytes()[:4] == b"\x89PNG"
  rows = _rows(
    "coefficient",
    [
      ("BR", 0.0, 0, 2.0, 1.0, 0.1),
      ("BR", 0.0, 1, 4.0, 1.0, 0.3),
      ("BR", 1.0, 0, 0.0, 1.0, 0.9),
      ("BR", 1.0, 1, 0.0, 1.0, 1.1),
    ],
  )
  csv_path, fig = analyses.summarise_ranking(rows, tmp_path)
  points = {float(p["coefficient"]): p for p in tables.read_rows(csv_path)}
  assert float(points[0.0]["train_action_gap_mean"]) == pytest.approx(0.2)
  assert float(points[1.0]["train_action_gap_mean"]) == pytest.approx(1.0)
  assert float(points[1.0]["train_action_gap_se"]) == pytest.approx(0.1)
  assert fig.exists()


def test_cli_parses_each_analysis():
  parser = argparse.ArgumentParser()
  analyses.add_arguments(parser)
  args = parser.parse_args(["fraction", "--out", "x", "--fractions", "1", "0.1", "--seeds", "0"])
  assert args.analysis == "fraction" and args.fractions == [1.0, 0.1] and args.preset == "reduced"
  with pytest.raises(SystemExit):
    parser.parse_args(["figure9", "--out", "x"])
