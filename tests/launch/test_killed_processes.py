"""Processes killed mid-way: a dataset writer, a training run (kill -9, then a bitwise resume), a Ray
worker of a sweep."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from rbve import cli  # noqa: E402
from rbve.datasets import testing as helpers_rlds
from rbve.datasets.rlds_reader import open_source  # noqa: E402
from rbve.datasets.verify import verify_dataset  # noqa: E402
from rbve.errors import DatasetError  # noqa: E402
from rbve.experiments import checkpointing, sweeps  # noqa: E402
from rbve.launch import local  # noqa: E402

TESTS = str(Path(__file__).parent)

# ---------------------------------------------------------------------------------- a killed writer

_WRITER = r"""
import os, signal, sys
from rbve.datasets import testing as helpers_rlds
from rbve.datasets import rlds_writer
out, when = sys.argv[2], sys.argv[3]
real_dumps = rlds_writer.json.dumps

def dumps(obj, **kwargs):  # write_rlds' metadata: every shard and dataset_info.json are written
  if when == "before-rename" and kwargs.get("default") is rlds_writer._json_default:
    os.kill(os.getpid(), signal.SIGKILL)
  return real_dumps(obj, **kwargs)

rlds_writer.json.dumps = dumps
episodes = [{"steps": e["steps"]} for e in helpers_rlds.random_episodes(8, seed=0, min_len=2, max_len=4)]

def stream():
  for i, episode in enumerate(episodes):
    if when == "mid-episodes" and i == 5:
      os.kill(os.getpid(), signal.SIGKILL)
    yield episode

rlds_writer.write_rlds(out, stream(), observation=((3,), "float32"), max_examples_per_shard=2)
"""


@pytest.mark.parametrize("when", ["before-rename"])  # the worst moment: every file written, not renamed
def test_a_writer_killed_mid_way_leaves_nothing_taken_for_a_dataset(tmp_path, when):
  out = tmp_path / "data" / "ds"
  proc = subprocess.run([sys.executable, "-c", _WRITER, TESTS, str(out), when], capture_output=True, timeout=120)
  assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
  assert not out.exists()
  leftovers = [p for p in (tmp_path / "data").iterdir()]
  assert leftovers and all(p.name.startswith(".ds.tmp-") for p in leftovers)
  if when == "before-rename":  # the hidden folder holds a whole dataset_info.json: still ignored
    assert list(leftovers[0].glob("**/dataset_info.json"))
  with pytest.raises(DatasetError, match="path does not exist"):
    open_source(out)
  with pytest.raises(DatasetError, match="is not a TFDS dataset directory"):
    open_source(tmp_path / "data")
  assert not verify_dataset(out).ok
  # writing again succeeds; the sound dataset is read and the leftover is still ignored
  helpers_rlds.write_episodes(out, helpers_rlds.random_episodes(3, seed=1), overwrite=False)
  assert open_source(tmp_path / "data").name == str(tmp_path / "data")
  assert verify_dataset(out).ok


# -------------------------------------------------------------------------------- a killed training run


def _leaves_equal(a, b) -> None:
  for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
      x, y = jax.random.key_data(x), jax.random.key_data(y)
    assert np.asarray(x).tobytes() == np.asarray(y).tobytes()


def test_training_killed_at_random_points_resumes_bitwise(tmp_path):
  """rbve train is SIGKILL-ed twice at random moments after a checkpoint; the same command then ends
  with the learner state of an uninterrupted run, bit for bit."""
  episodes = helpers_rlds.random_episodes(16, seed=4, min_len=3, max_len=9, obs_shape=(50,))
  ds = helpers_rlds.write_episodes(tmp_path / "ds", episodes, metadata={"num_actions": 3})

  def argv(workdir):
    return [
      "train",
      "--agent",
      "DDQN",
      "--dataset",
      str(ds),
      "--steps",
      "4000",
      "--eval-every",
      "2000",
      "--checkpoint-every",
      "200",
      "--updates-per-call",
      "100",
      "--eval-episodes",
      "1",
      "--set",
      "batch_size=32",
      "--no-progress",
      "--no-tensorboard",
      "--workdir",
      str(workdir),
    ]

  assert cli.main(argv(tmp_path / "whole")) == 0
  rng = random.Random(0)
  ckpts = tmp_path / "killed" / "checkpoints"

  def latest_step() -> int:
    latest = checkpointing.latest_checkpoint(ckpts)
    return 0 if latest is None else checkpointing.step_of(latest)

  killed_at = []
  # each kill follows a checkpoint drawn at random (a drawn step, not a drawn delay: on a fast CPU the
  # 4000 updates take half a second, and a delay would outlast the run), a random few ms later
  for target in sorted(rng.sample(range(200, 3400, 200), 2)):
    proc = subprocess.Popen(
      [sys.executable, "-m", "rbve.cli", *argv(tmp_path / "killed")],
      stdout=subprocess.DEVNULL,
      stderr=subprocess.DEVNULL,
    )
    try:
      deadline = time.time() + 90
      while latest_step() < target and proc.poll() is None and time.time() < deadline:
        time.sleep(0.002)
      time.sleep(rng.uniform(0.0, 0.005))
    finally:
      proc.send_signal(signal.SIGKILL)
      proc.wait()
    latest = checkpointing.latest_checkpoint(ckpts)
    killed_at.append(None if latest is None else checkpointing.restore(latest).step)
  assert killed_at[0] is not None and killed_at[0] <= killed_at[1] < 4000, killed_at
  assert cli.main(argv(tmp_path / "killed")) == 0
  whole = checkpointing.restore(tmp_path / "whole" / "checkpoints")
  resumed = checkpointing.restore(ckpts)
  assert whole.step == resumed.step == 4000
  _leaves_equal(whole.tree["learner"], resumed.tree["learner"])


# ------------------------------------------------------------------------------------ a dead Ray worker


class DyingRun:
  """A picklable run function whose worker process is SIGKILL-ed in the first `deaths` attempts of
  the run `victim`; every start and end is logged to a file."""

  def __init__(self, log: str, victim: str, deaths: int):
    self.log, self.victim, self.deaths = log, victim, deaths

  def __call__(self, spec: sweeps.RunSpec, run_dir: Path) -> dict:
    with open(self.log, "a") as f:
      f.write(f"start {spec.run_id}\n")
    if spec.run_id == self.victim:
      tries = Path(self.log + ".deaths")
      died = len(tries.read_text()) if tries.exists() else 0
      if died < self.deaths:
        tries.write_text("x" * (died + 1))
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(0.2)
    with open(self.log, "a") as f:
      f.write(f"end {spec.run_id}\n")
    return {"score": float(spec.seed), "final_return": 0.0, "pid": os.getpid()}


def _counts(log: Path, word: str) -> dict[str, int]:
  out: dict[str, int] = {}
  for line in log.read_text().splitlines():
    w, rid = line.split()
    if w == word:
      out[rid] = out.get(rid, 0) + 1
  return out


@pytest.mark.xdist_group("ray")
def test_ray_sweep_survives_a_dead_worker(tmp_path):
  pytest.importorskip("ray")
  import ray.cloudpickle

  from rbve.launch import ray_sweep

  ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
  preset = sweeps.REDUCED.replace(num_steps=10, epsilons=(0.0,), seeds=(0, 1))
  specs = sweeps.make_runs(preset, tasks=["catch"], methods=("DDQN", "BR"))
  victim = specs[1].run_id
  started = ray_sweep.init_ray(num_cpus=2)
  try:
    # retried: the worker dies once, the retry finishes the run
    log = tmp_path / "log1"
    res = ray_sweep.run_sweep(specs, DyingRun(str(log), victim, 1), tmp_path / "out1", progress=False)
    assert not res.failures and len(res.rows) == len(specs)
    assert _counts(log, "start")[victim] == 2 and _counts(log, "end") == {s.run_id: 1 for s in specs}
    # not retried: the dead worker is reported, the others finish, a rerun completes only it
    log = tmp_path / "log2"
    res = ray_sweep.run_sweep(specs, DyingRun(str(log), victim, 1), tmp_path / "out2", progress=False, worker_retries=0)
    assert [f[0] for f in res.failures] == [victim] and "worker process died" in res.failures[0][1]
    assert len(res.rows) == len(specs) - 1
    res = ray_sweep.run_sweep(specs, DyingRun(str(log), victim, 1), tmp_path / "out2", progress=False, worker_retries=0)
    assert res.skipped == len(specs) - 1 and [r["run_id"] for r in res.rows] == [victim]
    assert _counts(log, "end") == {s.run_id: 1 for s in specs}
    assert sorted(r["run_id"] for r in local.ResultsStore(tmp_path / "out2").rows()) == sorted(s.run_id for s in specs)
  finally:
    if started:
      ray.shutdown()
