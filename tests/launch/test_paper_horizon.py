"""benchmarks/paper_horizon.py's readings: what each changes, for which methods, and where its data lives."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def horizon():
  spec = importlib.util.spec_from_file_location("paper_horizon", REPO / "benchmarks" / "paper_horizon.py")
  module = importlib.util.module_from_spec(spec)
  sys.modules.setdefault("paper_horizon", module)
  spec.loader.exec_module(module)
  return module


def _args(horizon, *argv):
  import argparse

  defaults = dict(methods=["DDQN", "BRr"], seeds=[0, 1], tasks=["cartpole"], epsilons=[0.0], readings=["as-coded"])
  defaults.update(num_steps=2_000_000, eval_every=25_000, eval_episodes=20)
  ns = argparse.Namespace(**defaults)
  for k, v in zip(argv[::2], argv[1::2]):
    setattr(ns, k, v)
  return ns


def test_readings_change_what_they_name_for_the_methods_they_apply_to(horizon):
  assert horizon.reading_changes("qhat", "DDQN") is None  # a reparametrised agents' reading
  assert horizon.reading_changes("qhat", "BRr") == ({"ranking_values": "qhat"}, {})
  assert horizon.reading_changes("eq14+target-100", "BRr") == ({"ranking_beta": 1.0, "target_update_period": 100}, {})
  assert horizon.reading_changes("coef-0.005", "BRr") == ({}, {"coefficient": 0.005})
  assert horizon.reading_changes("coef-0.005", "DDQN") is None  # no ranking coefficient
  assert horizon.reading_changes("all-data@DDQN", "BRr") is None
  assert horizon.reading_changes("all-data@DDQN", "DDQN") == ({}, {"dataset_fraction": 1.0})
  with pytest.raises(SystemExit, match="unknown reading 'nope'"):
    horizon.reading_changes("nope", "BRr")


def test_a_shorter_trained_online_agent_gets_its_own_dataset_of_the_same_size(horizon):
  from rbve.studies import bsuite_study

  pairs = horizon.make_specs(_args(horizon, "readings", ["as-coded", "online-300"]))
  assert [label for label, _ in pairs] == ["as-coded"] * 4 + ["online-300"] * 4
  default, short = pairs[0][1], pairs[4][1]
  assert (default.dataset_episodes, default.dataset_fraction) == (None, 0.1)
  assert short.dataset_episodes == 300 and 300 * short.dataset_fraction == pytest.approx(100)  # 10% of 1000
  assert (short.num_steps, short.eval_every, short.eval_episodes) == (2_000_000, 25_000, 20)
  assert short.run_id != default.run_id
  key = bsuite_study.dataset_key(short)
  assert bsuite_study.dataset_path(key, "root").parts[:2] == ("root", "bsuite-ep300-frac0.333333")
  assert bsuite_study.dataset_path(bsuite_study.dataset_key(default), "root") != bsuite_study.dataset_path(key, "root")


def test_the_readings_list_needs_no_study_directory(horizon, capsys):
  assert horizon.main(["--list-readings"]) == 0
  listed = [line.split()[0] for line in capsys.readouterr().out.splitlines()]
  assert listed == list(horizon.READINGS)
  with pytest.raises(SystemExit):
    horizon.main([])
  assert "--out is required" in capsys.readouterr().err
