"""RL Unplugged Atari score normalisation, median with bootstrap interval, tables (hand-computed numbers)."""

from __future__ import annotations

import csv
import io
import warnings

import numpy as np
import pytest

from rbve.errors import ConfigError
from rbve.studies import atari_scores as s


def test_reference_data_is_shipped():
  data = s.reference_data()
  assert len(data["games"]) == 46
  assert len(s.games("online")) == 9 and len(s.games("offline")) == 37
  assert set(s.games("online")) | set(s.games("offline")) == set(s.games("all"))
  assert s.reference("Pong") == {
    "BC": 18.9,
    "BCQ": 16.5,
    "DQN": 12.9,
    "IQN": 19.2,
    "REM": 16.5,
    "online_dqn": 18.25,
    "random": -20.3,
  }


def test_normalised_score_on_known_numbers():
  # pong: random -20.3, online DQN 18.25 -> midpoint -1.025 is 50
  assert s.normalized_score("pong", -20.3) == pytest.approx(0.0)
  assert s.normalized_score("Pong", 18.25) == pytest.approx(100.0)
  assert s.normalized_score("pong", -1.025) == pytest.approx(50.0)
  # breakout: random 1.33, online DQN 157.86: 100 * (314 - 1.33) / 156.53 = 199.75084...
  assert s.normalized_score("breakout", 314.0) == pytest.approx(199.7508465, rel=1e-9)
  norm = s.normalized_scores({"MsPacman": [1.0, 2.0]})
  assert list(norm) == ["ms_pacman"] and norm["ms_pacman"].shape == (2,)


def test_median_and_bootstrap_interval_on_known_numbers():
  # Median of 5 games drawn with replacement from {0, 10, 20, 30, 40}:
  #   P(median <= 0)  = P(>= 3 of 5 draws are 0)     = 10*.2^3*.8^2 + 5*.2^4*.8 + .2^5 = 0.05792
  #   P(median <= 10) = P(>= 3 of 5 draws are <= 10) = 10*.4^3*.6^2 + 5*.4^4*.6 + .4^5 = 0.31744
  # so the 25th percentile of the bootstrap distribution is 10 and, by symmetry, the 75th is 30.
  med, lo, hi = s.median_with_interval([0.0, 10.0, 20.0, 30.0, 40.0], reps=4000, seed=0)
  assert (med, lo, hi) == (20.0, 10.0, 30.0)
  assert s.median_with_interval({"a": 0.0, "b": 10.0, "c": 20.0, "d": 30.0, "e": 40.0}, reps=4000, seed=1) == (
    20.0,
    10.0,
    30.0,
  )
  # runs x games: the median over games of the mean over runs
  assert s.median_score(np.array([[0.0, 10.0, 100.0], [2.0, 30.0, 100.0]])) == 20.0
  # stratified resampling of the runs of one game: the mean of 4 draws from runs {0, 0, 100, 100} is
  # 0, 25, 50, 75, 100 with probabilities 1/16, 4/16, 6/16, 4/16, 1/16 (CDF .0625, .3125, .6875, .9375),
  # so the interval is [25, 75]
  assert s.bootstrap_interval(np.array([[0.0], [0.0], [100.0], [100.0]]), reps=4000, seed=0) == (25.0, 75.0)
  assert s.bootstrap_interval([5.0, 5.0, 5.0]) == (5.0, 5.0)
  assert s.bootstrap_interval([1.0, 2.0, 9.0], seed=3) == s.bootstrap_interval([1.0, 2.0, 9.0], seed=3)


def test_the_vectorised_median_bootstrap_equals_one_replicate_at_a_time():
  """The default statistic's replicates are computed at once; any other statistic, one replicate at a
  time from the same draws: the median given as another callable gives the same interval, bit for bit."""
  rng = np.random.default_rng(0)
  with_nan = rng.normal(size=(3, 7))
  with_nan[1, 2] = np.nan
  one_at_a_time = lambda sample: s.median_score(sample)  # noqa: E731  (not `median_score` itself)
  for m in (rng.normal(size=26), rng.normal(size=(5, 26)), with_nan, np.array([[1.0, np.nan], [3.0, np.nan]])):
    for seed in (0, 4):
      with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # nanmean of a drawn game without a finite run
        want = s.bootstrap_interval(m, seed=seed, reps=500, statistic=one_at_a_time)
      got = s.bootstrap_interval(m, seed=seed, reps=500)
      assert np.array_equal(got, want, equal_nan=True), (m.shape, seed)


def test_tables_online_and_offline(tmp_path):
  # our agent scores exactly the online DQN on every online game: normalised 100 everywhere
  perfect = {g: s.reference(g)["online_dqn"] for g in s.games("online")}
  header, rows = s.score_table({"BRr": perfect, "Rand": {"pong": [-20.3, -20.3]}}, selection="online")
  assert header == ["game", "BRr", "Rand", "RLU BC", "RLU BCQ", "RLU DQN", "RLU IQN", "RLU REM"]
  assert [r[0] for r in rows[:-1]] == s.games("online") and len(rows) == 10
  by_game = {r[0]: r for r in rows[:-1]}
  assert by_game["beam_rider"][header.index("RLU DQN")] == 1810.0
  assert by_game["zaxxon"][header.index("Rand")] is None  # Rand has scores for pong only
  med, lo, hi, n = rows[-1][1]
  assert (med, n) == (pytest.approx(100.0), 9) and lo == pytest.approx(100.0) and hi == pytest.approx(100.0)
  assert rows[-1][2] is None
  # RLU DQN on the online games: median of its 9 normalised scores, computed from the JSON by hand
  dqn = sorted(
    100 * (s.reference(g)["DQN"] - s.reference(g)["random"]) / (s.reference(g)["online_dqn"] - s.reference(g)["random"])
    for g in s.games("online")
  )
  assert rows[-1][header.index("RLU DQN")][0] == pytest.approx(dqn[4])

  header, rows = s.score_table({"Rand": {"pong": [-20.3, -20.3]}}, selection="offline", normalized=True)
  by_game = {r[0]: r for r in rows[:-1]}
  assert len(by_game) == 37 and by_game["pong"][1] == pytest.approx(0.0)
  assert by_game["pong"][header.index("RLU DQN")] == pytest.approx(100 * (12.9 + 20.3) / 38.55)

  paths = s.write_tables({"BRr": perfect}, tmp_path, reps=200)
  assert sorted(p.name for p in paths.values()) == [
    "offline_selection.csv",
    "offline_selection.md",
    "online_selection.csv",
    "online_selection.md",
  ]
  md = paths["online_md"].read_text().splitlines()
  assert md[0].startswith("| game | BRr | RLU BC")
  assert md[-1].startswith("| median normalised [25, 75] | 100.0 [100.0, 100.0] (n=9)")
  table = list(csv.reader(io.StringIO(paths["online_csv"].read_text())))
  assert table[0][1] == "BRr" and len(table) == 11 and table[-1][1] == "100;100;100;9"


def test_bad_input():
  with pytest.raises(ConfigError, match="unknown Atari game"):
    s.normalized_score("tetris", 1.0)
  with pytest.raises(ConfigError, match="selection"):
    s.games("tuning")
