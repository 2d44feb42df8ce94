"""`rbve experiment atari`: runs on a generated Pong dataset of the RLU layout, resume, skip, tables."""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import pytest

import rbve.agents  # noqa: F401  # before TensorFlow (dataset generation imports it)
from rbve import cli
from rbve.errors import ConfigError, DatasetError
from rbve.experiments import run as run_lib
from rbve.studies import atari_scores, atari_table


def _args(*argv: str) -> argparse.Namespace:
  parser = argparse.ArgumentParser()
  atari_table.add_arguments(parser)
  return parser.parse_args(list(argv))


def _rows(path: Path) -> list[dict[str, str]]:
  with path.open(newline="") as f:
    return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
  from rbve.datasets import atari_generation

  root = tmp_path_factory.mktemp("rlu")
  # Two random-policy episodes of at most 400 frames (100 steps each): rlu_atari/Pong_run_1/1.3.0.
  atari_generation.generate_dataset("pong", root, episodes=2, max_frames=400, seed=0)
  return root


def test_run_list_follows_games_agents_runs_and_the_preset():
  _, specs = atari_table.specs_from_args(
    _args("--game-set", "online", "--agents", "QRr", "CQL", "--runs", "1", "3", "--data-dir", "d", "--out", "o")
  )
  assert len(specs) == 9 * 2 * 2
  assert {s.game for s in specs} == set(atari_table.select_games(None, "online"))
  assert "MsPacman" in {s.game for s in specs}
  first = specs[0]
  assert (first.agent, first.run, first.num_steps, first.eval_episodes, first.max_eval_frames) == (
    "QRr",
    1,
    2_000_000,
    100,
    108_000,
  )
  assert first.eval_envs == 10  # 100 episodes played 10 at a time
  assert first.overrides == () and first.setting == "table5"
  assert len({s.run_id for s in specs}) == len(specs)

  _, tiny = atari_table.specs_from_args(
    _args("--preset", "tiny", "--games", "ms_pacman", "PONG", "--data-dir", "d", "--out", "o")
  )
  assert [(s.game, s.agent) for s in tiny] == [
    ("MsPacman", "BRr"),
    ("MsPacman", "DDQN"),
    ("Pong", "BRr"),
    ("Pong", "DDQN"),
  ]
  assert tiny[0].overrides == (("batch_size", 8),) and tiny[0].num_steps == 4
  # Every setting that changes a result changes the run id (so no run directory is reused).
  _, more = atari_table.specs_from_args(
    _args("--preset", "tiny", "--games", "ms_pacman", "PONG", "--eval-episodes", "2", "--data-dir", "d", "--out", "o")
  )
  assert {s.run_id for s in more}.isdisjoint(s.run_id for s in tiny)
  assert (
    atari_table.specs_from_args(_args("--preset", "tiny", "--games", "pong", "--data-dir", "x", "--out", "y"))[1][
      0
    ].run_id
    == tiny[2].run_id
  )


@pytest.mark.parametrize(
  "argv, match",
  [
    (("--games", "pongg"), "unknown Atari game"),
    (("--agents", "DQN"), "unknown agent"),
    (("--runs", "6"), "expected values in"),
    (("--set", "no_such_field=1"), "unknown field"),
    (("--fraction", "0"), "fraction"),
    (("--eval-envs", "0"), "--eval-envs 0"),
  ],
)
def test_bad_arguments_are_config_errors(argv, match):
  with pytest.raises(ConfigError, match=match):
    atari_table.specs_from_args(_args("--preset", "tiny", *argv, "--data-dir", "d", "--out", "o"))


def test_cadences_must_divide_the_steps():
  assert atari_table.cadences(2_000_000, 100_000, 10_000) == (100_000, 10_000)
  assert atari_table.cadences(4, 100_000, 10_000) == (4, 4)
  with pytest.raises(ConfigError, match="does not divide --steps 1000"):
    atari_table.cadences(1000, 300, 100)


def test_a_missing_local_dataset_fails_before_training(tmp_path):
  _, specs = atari_table.specs_from_args(_args("--preset", "tiny", "--runs", "2", "--data-dir", "d", "--out", "o"))
  with pytest.raises(DatasetError, match=r"Pong_run_2.*rbve dataset atari"):
    atari_table.run_table(
      specs, tmp_path / "out", data_dir=str(tmp_path), checkpoint_every=2, log_every=2, progress=False
    )
  assert not (tmp_path / "out" / "runs.csv").exists()


def test_ray_tasks_reserve_one_gpu_when_the_cluster_has_gpus(monkeypatch, tmp_path):
  assert atari_table.task_resources({"CPU": 16.0, "GPU": 1.0}, 2) == {"num_cpus": 2.0, "num_gpus": 1.0}
  assert atari_table.task_resources({"CPU": 2.0}, 1) == {"num_cpus": 1.0, "num_gpus": 0.0}
  ray = pytest.importorskip("ray")
  from rbve.launch import ray_sweep

  monkeypatch.setattr(ray_sweep, "init_ray", lambda *a, **k: False)
  monkeypatch.setattr(ray, "cluster_resources", lambda: {"CPU": 8.0, "GPU": 2.0})
  seen = {}

  def with_gpus(specs, fn, out, *, progress=True, shutdown=True, cpus_per_run=1.0, gpus_per_run=0.0):
    seen.update(cpus_per_run=cpus_per_run, gpus_per_run=gpus_per_run, shutdown=shutdown)
    return "result"

  import inspect

  assert inspect.signature(ray_sweep.run_sweep).parameters["gpus_per_run"].default == 0.0
  monkeypatch.setattr(ray_sweep, "run_sweep", with_gpus)
  assert (
    atari_table._ray_sweep([], print, tmp_path, address=None, num_cpus=None, cpus_per_run=3, progress=False) == "result"
  )
  assert seen == {"cpus_per_run": 3.0, "gpus_per_run": 1.0, "shutdown": False}


def test_tiny_table_trains_evaluates_resumes_skips_and_writes_tables(tmp_path, data_dir, monkeypatch):
  real = run_lib.run_experiment
  calls: list[str] = []

  def killed_after_step_2(config, **kwargs):
    calls.append(config.agent)
    if config.agent == "DDQN":  # checkpoints step 2 and stops, as if the process died there
      return real(config, stop_after=2)
    return real(config, **kwargs)

  out = tmp_path / "out"
  argv = [
    "experiment",
    "atari",
    "--preset",
    "tiny",
    "--games",
    "pong",
    "--agents",
    "BRr",
    "DDQN",
    "--runs",
    "1",
    "--data-dir",
    str(data_dir),
    "--out",
    str(out),
    "--no-progress",
  ]
  monkeypatch.setattr(run_lib, "run_experiment", killed_after_step_2)
  assert cli.main(argv) == 1  # DDQN failed
  assert calls == ["BRr", "DDQN"]
  assert [r["agent"] for r in _rows(out / "runs.csv")] == ["BRr"]
  _, specs = atari_table.specs_from_args(_args(*argv[2:]))
  ddqn_dir = out / "runs" / specs[1].run_id
  assert (ddqn_dir / "checkpoints" / "ckpt_0000000002" / "COMPLETE").exists()
  assert not (ddqn_dir / "result.json").exists()

  # The rerun skips BRr and resumes DDQN from its step-2 checkpoint.
  calls.clear()
  monkeypatch.setattr(
    run_lib, "run_experiment", lambda config, **kw: (calls.append(config.agent), real(config, **kw))[1]
  )
  assert cli.main(argv) == 0
  assert calls == ["DDQN"]
  rows = _rows(out / "runs.csv")
  assert [(r["game"], r["agent"], r["run"]) for r in rows] == [("Pong", "BRr", "1"), ("Pong", "DDQN", "1")]
  for column in (
    "run_id",
    "raw_score",
    "normalized_score",
    "wall_time_s",
    "eval_episodes",
    "max_eval_frames",
    "num_steps",
    "episode_length",
    "updates_per_call",
  ):
    assert column in rows[0], column
  by_agent = {r["agent"]: r for r in rows}
  assert by_agent["BRr"]["resumed_from"] == "" and by_agent["DDQN"]["resumed_from"] == "2"

  ref = atari_scores.reference_data()["games"]["pong"]
  for r in rows:
    raw = float(r["raw_score"])
    assert float(r["normalized_score"]) == pytest.approx(
      100.0 * (raw - ref["random"]) / (ref["online_dqn"] - ref["random"])
    )
    assert float(r["normalized_score"]) == pytest.approx(atari_scores.normalized_score("pong", raw))
    assert float(r["wall_time_s"]) > 0
    # The final snapshot's evaluation: 1 episode, cut at 200 frames = 50 agent steps.
    assert (r["num_steps"], r["eval_episodes"], r["episodes"]) == ("4", "1", "1")
    assert float(r["episode_length"]) == 50.0
    with (out / "runs" / r["run_id"] / "logs" / "eval.csv").open(newline="") as f:
      evals = list(csv.DictReader(f))
    assert [int(float(e["step"])) for e in evals] == [4]
    assert float(evals[0]["mean_return"]) == raw

  # Tables: our agents beside the RLU baselines, the median normalised row over the one game.
  with (out / "tables" / "offline_selection.csv").open(newline="") as f:
    table = list(csv.reader(f))
  header = table[0]
  assert header[:3] == ["game", "BRr", "DDQN"] and "RLU DQN" in header
  pong = next(row for row in table if row[0] == "pong")
  assert float(pong[1]) == float(by_agent["BRr"]["raw_score"])
  assert float(pong[2]) == float(by_agent["DDQN"]["raw_score"])
  assert float(pong[header.index("RLU DQN")]) == ref["DQN"]
  median, lo, hi, n = (float(x) for x in table[-1][1].split(";"))
  assert n == 1 and median == lo == hi == pytest.approx(float(by_agent["BRr"]["normalized_score"]))
  with (out / "tables" / "online_selection.csv").open(newline="") as f:
    assert [row[1] for row in csv.reader(f)][1:-1] == [""] * 9  # no online-selection game ran
  assert (out / "tables" / "selected.md").read_text().count("| pong |") == 1
  summary = json.loads((out / "summary.json").read_text())
  assert summary["DDQN"]["median_normalized"] == pytest.approx(float(by_agent["DDQN"]["normalized_score"]))
  assert summary["BRr"]["games"] == 1 and summary["BRr"]["runs"] == 1

  # A third start trains nothing and leaves the CSV as it was.
  calls.clear()
  before = (out / "runs.csv").read_text()
  assert cli.main(argv) == 0
  assert calls == [] and (out / "runs.csv").read_text() == before


def test_streaming_flag_reaches_the_experiment_config(tmp_path):
  args = _args(
    "--games",
    "pong",
    "--agents",
    "BRr",
    "--runs",
    "1",
    "--data-dir",
    "x",
    "--out",
    "y",
    "--preset",
    "tiny",
    "--streaming",
  )
  _, specs = atari_table.specs_from_args(args)
  assert specs[0].streaming
  plain = atari_table.specs_from_args(
    _args("--games", "pong", "--agents", "BRr", "--runs", "1", "--data-dir", "x", "--out", "y", "--preset", "tiny")
  )[1]
  assert plain[0].run_id != specs[0].run_id
  config = atari_table.experiment_config(specs[0], tmp_path, "x", {}, checkpoint_every=2, log_every=2)
  assert config.streaming


def test_checkpoint_variant_subsampled_by_checkpoints_trains_through_the_table(tmp_path):
  """--variant rlu_atari_checkpoints --subsample checkpoints --fraction 0.5 --streaming: the run reads
  its dataset with the RLU loader, one of the two checkpoint splits (seeded by the run), streamed."""
  from rbve.datasets import atari_generation, rlu_atari

  root = tmp_path / "rlu"
  atari_generation.generate_dataset(
    "pong", root, episodes=1, max_frames=200, seed=0, checkpoint_ids=(0, 1), variant="rlu_atari_checkpoints"
  )
  argv = [
    "--preset",
    "tiny",
    "--games",
    "pong",
    "--agents",
    "DDQN",
    "--runs",
    "1",
    "--data-dir",
    str(root),
    "--out",
    str(tmp_path / "out"),
    "--variant",
    "rlu_atari_checkpoints",
    "--subsample",
    "checkpoints",
    "--fraction",
    "0.5",
    "--streaming",
  ]
  _, specs = atari_table.specs_from_args(_args(*argv))
  spec = specs[0]
  assert (spec.variant, spec.subsample, spec.fraction) == ("rlu_atari_checkpoints", "checkpoints", 0.5)
  dataset, kwargs = atari_table.dataset_source(root, "pong", 1, spec.variant)
  config = atari_table.experiment_config(spec, tmp_path / "w", dataset, kwargs, checkpoint_every=2, log_every=2)
  assert config.loader == "rlu_atari" and config.streaming
  assert config.shuffle_buffer == atari_table.TINY.shuffle_buffer == 64  # the paper preset: 20,000
  assert dict(config.load_kwargs) == {"fraction": 0.5, "subsample": "checkpoints", "seed": 1}
  chosen = rlu_atari.plan(dataset, **config.load_kwargs).checkpoints
  assert len(chosen) == 1 and chosen[0] in (0, 1)
  assert cli.main(["experiment", "atari", *argv, "--no-progress"]) == 0
  rows = _rows(tmp_path / "out" / "runs.csv")
  assert [(r["agent"], r["variant"], r["subsample"]) for r in rows] == [
    ("DDQN", "rlu_atari_checkpoints", "checkpoints")
  ]
  binned = atari_table.specs_from_args(_args(*argv, "--return-bin", "above_mean"))[1][0]
  assert binned.run_id != spec.run_id
  assert (
    atari_table.experiment_config(binned, tmp_path / "b", dataset, kwargs, checkpoint_every=2, log_every=2).load_kwargs[
      "return_bin"
    ]
    == "above_mean"
  )
  with pytest.raises(DatasetError, match="rlu_atari/Pong_run_1"):  # only the checkpoint variant exists
    atari_table.check_datasets(atari_table.specs_from_args(_args(*argv[:-7]))[1], str(root))
