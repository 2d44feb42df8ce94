"""`rbve dataset stats`: table-2 columns of a known dataset, JSON output, clean errors."""

import json

import pytest

from rbve import cli  # noqa: E402
from rbve.datasets import testing as helpers_rlds


@pytest.fixture(scope="module")
def standard_path(tmp_path_factory):
  return helpers_rlds.write_standard(tmp_path_factory.mktemp("std") / "ds")


def test_stats_text(standard_path, capsys):
  assert cli.main(["dataset", "stats", str(standard_path)]) == 0
  out = capsys.readouterr().out
  # episode returns 10, 60, 5; lengths 4, 3, 1 transitions
  assert f"dataset: {standard_path} (split train)" in out
  assert "episodes: 3 (2 terminal, 1 truncated)" in out
  assert "transitions: 8" in out
  assert "mean episode length: 2.67 transitions (min 1, max 4)" in out
  assert "return: min 5  mean 25  median 10  max 60  std 24.83" in out
  assert "task: hand" in out and "num_actions: 3" in out


def test_stats_json(standard_path, capsys):
  assert cli.main(["dataset", "stats", str(standard_path), "--json"]) == 0
  stats = json.loads(capsys.readouterr().out)
  assert stats["episodes"] == 3 and stats["transitions"] == 8
  assert stats["mean_episode_length"] == pytest.approx(8 / 3)
  assert stats["return"]["median"] == 10 and stats["return"]["q25"] == pytest.approx(7.5)
  assert stats["metadata"]["task"] == "hand"


def test_stats_error_is_one_line_without_traceback(tmp_path, capsys):
  assert cli.main(["dataset", "stats", str(tmp_path / "missing")]) != 0
  err = capsys.readouterr().err
  assert err.startswith("rbve: error: ") and "does not exist" in err and "Traceback" not in err
  eps = helpers_rlds.standard_episodes()
  eps[0]["steps"]["reward"][1] = float("nan")
  bad = helpers_rlds.write_episodes(tmp_path / "nan", eps)
  assert cli.main(["dataset", "stats", str(bad)]) == 2
  assert "episode 0 (5 steps): reward at step 1 is nan" in capsys.readouterr().err
