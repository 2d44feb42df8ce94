"""rbve experiment control: the tiny preset end to end (local launcher, in process) and the run lists."""

import math

import pytest

pytest.importorskip("dm_control")

from rbve import cli
from rbve.studies import control_study, tables


def test_tiny_study_writes_outputs_and_resumes(tmp_path, capsys):
  out, data = tmp_path / "out", tmp_path / "data"
  argv = ["experiment", "control", "--preset", "tiny", "--out", str(out), "--data-root", str(data), "--no-progress"]
  assert cli.main(argv) == 0
  rows = tables.read_rows(out / "runs.csv")
  assert sorted(r["method"] for r in rows) == ["B", "BR"]
  assert {r["task"] for r in rows} == {"cartpole_swingup"}
  assert {float(r["epsilon"]) for r in rows} == {0.25}
  for r in rows:
    score = float(r["score"])
    assert math.isfinite(score) and 0.0 <= score <= 100.0  # a 100-step episode's return
    assert int(float(r["num_evaluations"])) == 2
    assert r["data_source"] == "random-ep6-T100"
  table = (out / "table.md").read_text()
  assert "cartpole_swingup ε=0.25" in table and "| BR |" in table
  assert (out / "aggregates.md").exists() and (out / "aggregates.csv").exists()
  assert (out / "figures" / "control_score_vs_epsilon_cartpole_swingup.png").stat().st_size > 0
  assert (out / "figures" / "aggregates_profile.png").stat().st_size > 0
  assert len(list(data.glob("control-random-ep6-T100/cartpole_swingup_eps0.25_seed0"))) == 1
  capsys.readouterr()

  assert cli.main(argv) == 0  # a rerun repeats nothing
  assert "0 runs ran, 2 already finished" in capsys.readouterr().out
  assert len(tables.read_rows(out / "runs.csv")) == 2


def test_list_counts(capsys):
  assert cli.main(["experiment", "control", "--preset", "reduced", "--list"]) == 0
  lines = capsys.readouterr().out.strip().splitlines()
  assert lines[-1] == "96 runs"  # 8 methods x 2 tasks x 3 epsilons x 2 seeds
  assert len(lines) == 97 and len(set(lines[:-1])) == 96
  assert cli.main(["experiment", "control", "--preset", "paper", "--list"]) == 0
  assert capsys.readouterr().out.strip().splitlines()[-1] == "360 runs"  # 12 x 2 x 3 x 5


def test_run_ids_depend_on_the_data_source():
  tiny = control_study.make_runs(control_study.TINY)
  longer = control_study.make_runs(control_study.TINY.replace(episode_steps=200))
  assert [s.method for s in tiny] == [s.method for s in longer]
  assert not {s.run_id for s in tiny} & {s.run_id for s in longer}
  with pytest.raises(Exception, match="float-action"):
    control_study.make_runs(control_study.TINY, methods=["REM"])


def test_the_actor_critics_run_at_their_papers_learning_rates():
  runs = control_study.make_runs(control_study.TINY, methods=["B", "CRR", "TD3BC"])
  assert {(s.method, s.learning_rate, s.coefficient) for s in runs} == {
    ("B", 1e-4, None),
    ("CRR", 1e-4, None),
    ("TD3BC", 3e-4, None),
  }
  assert {s.batch_size for s in runs} == {control_study.TINY.batch_size}
