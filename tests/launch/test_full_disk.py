"""A full disk everywhere: writing a dataset, a run's logs, checkpoints and TensorBoard events, a study's
CSVs and figures, FQE's outputs and the compilation cache each give one line naming the path, leave nothing
half-written where a reader would take it for complete, and the same command completes once there is
space. On a real small filesystem (tmpfs, where this process may mount one) and by injecting ENOSPC."""

from __future__ import annotations

import contextlib
import errno
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rbve import io as rbve_io
from rbve import jax_runtime
from rbve.errors import DiskFullError
from rbve.experiments.logging import CsvLogger
from rbve.launch import local


@contextlib.contextmanager
def tmpfs(path: Path, size: str):
  """A tmpfs of `size` at `path` (skips the test where mounting is not allowed)."""
  path.mkdir(parents=True, exist_ok=True)
  proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
  if proc.returncode != 0:
    pytest.skip(f"cannot mount a small filesystem here ({proc.stderr.decode().strip()[:100]})")
  try:
    yield path
  finally:
    subprocess.run(["umount", "-l", str(path)], capture_output=True)


def _rbve(*argv: str, env_extra: dict | None = None) -> subprocess.CompletedProcess:
  """`rbve ARGV` in a new process; one given its own RBVE_CACHE gets the CLI's compilation-cache set-up
  there (the session's JAX cache variables, tests/conftest.py, are left out; other JAX_* settings stay)."""
  env = dict(os.environ, PYTHONUNBUFFERED="1", **(env_extra or {}))
  if "RBVE_CACHE" in (env_extra or {}):
    env = {k: v for k, v in env.items() if k not in jax_runtime.CACHE_VARIABLES}
  return subprocess.run([sys.executable, "-m", "rbve.cli", *argv], capture_output=True, text=True, env=env, timeout=600)


def _one_line_error(proc: subprocess.CompletedProcess, path: str) -> None:
  assert proc.returncode == 2, proc.stderr[-3000:]
  assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
  lines = [line for line in proc.stderr.splitlines() if line.startswith("rbve: error:")]
  assert len(lines) == 1 and path in lines[0], proc.stderr[-2000:]
  assert "no space left on the device" in lines[0].lower() or "free disk space" in lines[0], lines[0]


def test_a_dataset_written_onto_a_full_filesystem(tmp_path):
  with tmpfs(tmp_path / "small", "100k") as small:  # 60 episodes of catch are about 150 kB
    proc = _rbve(
      "dataset", "bsuite", "--task", "catch", "--episodes", "60", "--fraction", "1", "--out", str(small / "catch")
    )
    _one_line_error(proc, str(small / "catch"))
    assert not (small / "catch").exists() and not list(small.glob(".catch.tmp-*"))  # nothing taken for a dataset
  with tmpfs(tmp_path / "small", "20m") as roomy:  # space again: the same command completes
    proc = _rbve(
      "dataset", "bsuite", "--task", "catch", "--episodes", "60", "--fraction", "1", "--out", str(roomy / "catch")
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    from rbve.datasets.verify import verify_dataset

    assert verify_dataset(roomy / "catch").ok


def test_a_run_whose_disk_fills_resumes_once_there_is_space(tmp_path):
  from rbve.datasets import testing as helpers_rlds

  data = helpers_rlds.write_episodes(tmp_path / "ds", helpers_rlds.random_episodes(16, seed=4, obs_shape=(50,)))
  argv = ["train", "--agent", "DDQN", "--dataset", str(data), "--steps", "3000", "--eval-every", "1000"]
  argv += ["--checkpoint-every", "500", "--updates-per-call", "100", "--eval-episodes", "1", "--no-progress"]
  with tmpfs(tmp_path / "small", "400k") as small:
    proc = _rbve(*argv, "--workdir", str(small / "run"))  # TensorBoard events, CSVs and checkpoints fill it
    _one_line_error(proc, str(small / "run"))
    from rbve.experiments import checkpointing

    kept = checkpointing.latest_checkpoint(small / "run" / "checkpoints")
    if kept is not None:
      assert checkpointing.restore(kept).step % 500 == 0  # what is there is whole
    rows = (
      (small / "run" / "logs" / "train.csv").read_text().splitlines()
      if (small / "run" / "logs" / "train.csv").exists()
      else []
    )
    assert all(len(r.split(",")) == len(rows[0].split(",")) for r in rows)  # no partial row
    subprocess.run(["cp", "-a", str(small / "run"), str(tmp_path / "run")], check=True)
  proc = _rbve(*argv, "--workdir", str(tmp_path / "run"))  # the same run where there is space
  assert proc.returncode == 0, proc.stderr[-2000:]
  steps = [r.split(",")[0] for r in (tmp_path / "run" / "logs" / "train.csv").read_text().splitlines()[1:]]
  assert steps == ["1000", "2000", "3000"]  # every row once, none partial


def _failing_writes(monkeypatch, target: str):
  """os.write and os.replace onto paths containing `target` fail with ENOSPC."""
  real_write, real_replace = os.write, os.replace
  fds: set[int] = set()
  real_open = os.open

  def fake_open(path, flags, *args, **kwargs):
    fd = real_open(path, flags, *args, **kwargs)
    if target in str(path):
      fds.add(fd)
    return fd

  def fake_write(fd, data):
    if fd in fds:
      raise OSError(errno.ENOSPC, "No space left on device")
    return real_write(fd, data)

  def fake_replace(src, dst):
    if target in str(dst):
      raise OSError(errno.ENOSPC, "No space left on device", str(dst))
    return real_replace(src, dst)

  monkeypatch.setattr(os, "open", fake_open)
  monkeypatch.setattr(os, "write", fake_write)
  monkeypatch.setattr(os, "replace", fake_replace)


def test_csv_logs_and_a_studys_rows_keep_every_whole_row(tmp_path, monkeypatch):
  log = CsvLogger(tmp_path / "logs" / "train.csv")
  log.write({"step": 1, "loss": 0.5})
  store = local.ResultsStore(tmp_path)
  store.append({"run_id": "a", "score": 1.0})
  with monkeypatch.context() as m:
    _failing_writes(m, "train.csv")
    with pytest.raises(DiskFullError, match=r"writing .*train\.csv \(its rows before this one are kept\)"):
      log.write({"step": 2, "loss": 0.25})
  assert (tmp_path / "logs" / "train.csv").read_text() == "step,loss\n1,0.5\n"
  with monkeypatch.context() as m:
    _failing_writes(m, "runs.csv")
    with pytest.raises(DiskFullError, match="runs.csv"):
      store.append({"run_id": "b", "score": 2.0})
  assert [r["run_id"] for r in store.rows()] == ["a"]
  log.write({"step": 2, "loss": 0.25})  # space again
  store.append({"run_id": "b", "score": 2.0})
  assert [r["run_id"] for r in store.rows()] == ["a", "b"] and len(log.read()) == 2


def test_figures_and_fqe_outputs_are_replaced_whole_or_not_at_all(tmp_path, monkeypatch):
  from rbve.studies import figures

  fig_path = tmp_path / "fig.png"
  figures.line_figure(fig_path, {"a": ([0, 1], [0, 1], None)}, xlabel="x", ylabel="y")
  before = fig_path.read_bytes()
  with monkeypatch.context() as m:
    _failing_writes(m, "fig.png")
    with pytest.raises(DiskFullError, match=r"fig\.png \(the file as it was before is kept\)"):
      figures.line_figure(fig_path, {"b": ([0, 1], [1, 0], None)}, xlabel="x", ylabel="y")
  assert fig_path.read_bytes() == before and not list(tmp_path.glob(".fig.png.tmp-*"))
  with monkeypatch.context() as m:
    _failing_writes(m, "fqe.json")
    with pytest.raises(DiskFullError, match="fqe.json"):
      rbve_io.atomic_write_json(tmp_path / "fqe.json", {"estimate": 1.0})
  assert not (tmp_path / "fqe.json").exists()


def test_a_full_compilation_cache_warns_and_the_run_completes(tmp_path):
  from rbve.datasets import testing as helpers_rlds

  data = helpers_rlds.write_episodes(tmp_path / "ds", helpers_rlds.random_episodes(8, seed=2, obs_shape=(50,)))
  with tmpfs(tmp_path / "cache", "64k") as cache:
    (cache / "filler").write_bytes(b"x" * 60_000)
    proc = _rbve(
      "train",
      "--agent",
      "DDQN",
      "--dataset",
      str(data),
      "--steps",
      "200",
      "--eval-every",
      "200",
      "--updates-per-call",
      "100",
      "--eval-episodes",
      "1",
      "--no-progress",
      "--no-tensorboard",
      "--workdir",
      str(tmp_path / "run"),
      env_extra={"RBVE_CACHE": str(cache)},
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "compilation cache" in proc.stderr and str(cache) in proc.stderr  # one warning names it
    assert "the decoded dataset is not kept" in proc.stderr  # the episode cache's one warning (0125)
  assert np.isfinite(float((tmp_path / "run" / "logs" / "eval.csv").read_text().splitlines()[1].split(",")[1]))
