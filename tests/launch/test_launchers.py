"""Launchers: the results store, resume after a kill, Ray, the evaluator's checkpoint polling."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from rbve import cli, errors
from rbve.commands import evaluator as evaluator_command
from rbve.experiments import restore, sweeps
from rbve.launch import evaluator as evaluator_lib
from rbve.launch import local
from rbve.studies import tables

_PRESET = sweeps.REDUCED.replace(num_steps=10, epsilons=(0.0, 0.5), seeds=(0, 1))


def _specs(methods=("DDQN", "BR")):
  return sweeps.make_runs(_PRESET, tasks=["catch"], methods=methods)


def synthetic_score(spec: sweeps.RunSpec) -> float:
  """A score known in advance: 10 * epsilon + seed + (1 for BR)."""
  return 10 * spec.epsilon + spec.seed + (1.0 if spec.method == "BR" else 0.0)


def _xla_threads() -> int:
  """The threads of XLA's CPU thread pool in this process (0 before its JAX client exists)."""
  names = []
  for tid in os.listdir("/proc/self/task"):
    try:
      names.append(Path(f"/proc/self/task/{tid}/comm").read_text().strip())
    except OSError:  # the thread has ended
      continue
  return names.count("tf_XLAEigen")


class CountingRun:
  """A picklable run function that logs each execution to a file (one line per start and end) and reports
  its process, CPUs and XLA threads."""

  def __init__(self, log: str, sleep: float = 0.0):
    self.log, self.sleep = log, sleep

  def __call__(self, spec: sweeps.RunSpec, run_dir: Path) -> dict:
    with open(self.log, "a") as f:
      f.write(f"start {spec.run_id}\n")
    time.sleep(self.sleep)
    with open(self.log, "a") as f:
      f.write(f"end {spec.run_id}\n")
    cpus = ",".join(map(str, sorted(os.sched_getaffinity(0))))
    row = {"score": synthetic_score(spec), "final_return": -1.0, "pid": os.getpid(), "cpus": cpus}
    return {**row, "xla_threads": _xla_threads()}


def _counts(log: Path, word: str) -> dict[str, int]:
  out: dict[str, int] = {}
  for line in log.read_text().splitlines():
    w, rid = line.split()
    if w == word:
      out[rid] = out.get(rid, 0) + 1
  return out


def test_local_sweep_writes_csv_rows_markers_and_table(tmp_path):
  specs = _specs()
  res = local.run_sweep(specs, CountingRun(str(tmp_path / "log")), tmp_path / "out", progress=False)
  assert len(res.rows) == len(specs) == 8 and res.skipped == 0 and not res.failures
  rows = tables.read_rows(tmp_path / "out" / "runs.csv")
  assert [r["run_id"] for r in rows] == [s.run_id for s in specs]
  assert list(rows[0])[:6] == ["run_id", "study", "method", "task", "epsilon", "seed"]
  for r, s in zip(rows, specs):
    assert float(r["score"]) == synthetic_score(s) and float(r["wall_time_s"]) >= 0
    marker = tmp_path / "out" / "runs" / s.run_id / "result.json"
    assert json.loads(marker.read_text())["run_id"] == s.run_id
  table = tables.markdown_table(rows, method_order=("BR", "DDQN"))
  # BR: seeds 0, 1 -> 1 + {0, 1}: 1.5 ± 0.5 at eps 0 and 6.5 ± 0.5 at eps 0.5.
  assert "| BR | 1.50 ± 0.50 | 6.50 ± 0.50 |" in table
  assert "| DDQN | 0.50 ± 0.50 | 5.50 ± 0.50 |" in table
  # A second call runs nothing.
  again = local.run_sweep(specs, CountingRun(str(tmp_path / "log")), tmp_path / "out", progress=False)
  assert again.rows == [] and again.skipped == 8
  assert set(_counts(tmp_path / "log", "start").values()) == {1}


def test_a_marker_without_a_csv_row_counts_as_finished_and_is_gathered(tmp_path):
  specs = _specs(("DDQN",))
  row = local.make_row(specs[1], {"score": 42.0}, 1.5, "local")
  local.finish_run(tmp_path, row)
  store = local.ResultsStore(tmp_path)
  pending = store.pending(specs)
  assert specs[1] not in pending and len(pending) == 3
  assert [r["run_id"] for r in store.rows()] == [specs[1].run_id]
  # A half-written (unreadable) marker does not count.
  store.marker(specs[2].run_id).parent.mkdir(parents=True)
  store.marker(specs[2].run_id).write_text('{"run_id": ')
  assert specs[2] in store.pending(specs)


def test_a_failed_run_is_reported_and_retried_on_the_next_call(tmp_path):
  specs = _specs(("DDQN",))
  calls = []

  def flaky(spec, run_dir):
    calls.append(spec.run_id)
    if spec is specs[0] and len(calls) == 1:
      raise RuntimeError("boom")
    return {"score": 1.0}

  res = local.run_sweep(specs, flaky, tmp_path, progress=False)
  assert [f[0] for f in res.failures] == [specs[0].run_id] and "boom" in res.failures[0][1]
  assert len(res.rows) == 3
  res = local.run_sweep(specs, flaky, tmp_path, progress=False)
  assert [r["run_id"] for r in res.rows] == [specs[0].run_id] and res.skipped == 3


def test_units_on_several_worker_threads_run_at_once_and_every_row_arrives(tmp_path):
  """workers=2, pool='threads': two units are inside group_fn together (a two-party barrier that would
  time out otherwise); a failed unit is recorded while the others finish, and runs again on the next call."""
  specs = _specs()  # 4 cells of 2 seeds: 4 units
  meet = threading.Barrier(2, timeout=60)
  threads, calls = set(), []

  def group(unit, dirs):
    calls.append(unit[0].run_id)
    threads.add(threading.current_thread().name)
    meet.wait()
    if unit[0] is specs[2] and calls.count(unit[0].run_id) == 1:
      raise RuntimeError("boom")
    return [{"score": synthetic_score(s)} for s in unit]

  res = local.run_sweep(
    specs, CountingRun(str(tmp_path / "log")), tmp_path, group_fn=group, workers=2, pool="threads", progress=False
  )
  assert len(threads) == 2 and all(t.startswith("rbve-unit") for t in threads)
  assert sorted(f[0] for f in res.failures) == sorted(s.run_id for s in specs[2:4])
  rows = tables.read_rows(tmp_path / "runs.csv")
  assert sorted(r["run_id"] for r in rows) == sorted(s.run_id for s in specs[:2] + specs[4:])
  for r in rows:
    spec = next(s for s in specs if s.run_id == r["run_id"])
    assert float(r["score"]) == synthetic_score(spec)
  meet = threading.Barrier(1)  # one unit left: it runs alone
  again = local.run_sweep(
    specs, CountingRun(str(tmp_path / "log")), tmp_path, group_fn=group, workers=2, pool="threads", progress=False
  )
  assert sorted(r["run_id"] for r in again.rows) == sorted(s.run_id for s in specs[2:4]) and again.skipped == 6
  with pytest.raises(errors.ConfigError, match="workers must be >= 1"):
    local.run_sweep(specs, CountingRun(str(tmp_path / "log")), tmp_path / "x", workers=0, progress=False)


@pytest.fixture
def importable_tests(monkeypatch):
  """Spawned worker processes unpickle this module's functions by name, with this process's sys.path:
  append the repository root, so `tests.launch.test_launchers` imports there (pytest's importlib
  mode does not put it on sys.path; appended, it shadows no installed package)."""
  root = str(Path(__file__).resolve().parents[2])
  monkeypatch.setattr(sys, "path", [*sys.path, root])


class MeetingGroup:
  """A picklable group function for worker processes: each call leaves `<run id>.<pid>` (holding its
  CPUs) in `rendezvous` and waits (up to a minute) until `meet` calls have arrived, fails once for
  `fail_id`, and reports its process and CPUs."""

  def __init__(self, rendezvous: str, meet: int, fail_id: str = ""):
    self.rendezvous, self.meet, self.fail_id = rendezvous, meet, fail_id

  def __call__(self, unit, dirs):
    folder = Path(self.rendezvous)
    cpus = ",".join(map(str, sorted(os.sched_getaffinity(0))))
    (folder / f"{unit[0].run_id}.{os.getpid()}").write_text(cpus)
    deadline = time.monotonic() + 60
    while len(list(folder.iterdir())) < self.meet:
      if time.monotonic() > deadline:
        raise TimeoutError("the other worker never arrived: units did not run at once")
      time.sleep(0.01)
    if unit[0].run_id == self.fail_id and not (folder / "failed").exists():
      (folder / "failed").write_text("")
      raise RuntimeError("boom")
    return [{"score": synthetic_score(s), "pid": os.getpid(), "cpus": cpus} for s in unit]


def test_units_in_worker_processes_run_at_once_each_pinned_to_one_cpu(tmp_path, importable_tests):
  """workers=2, pool='processes': two spawned processes run units at once (a two-party rendezvous),
  each pinned to one CPU (distinct ones where there are two); a failed unit is recorded and runs again
  on the next call; a run function that does not pickle is refused with the fix."""
  specs = _specs()  # 4 cells of 2 seeds: 4 units
  meeting = tmp_path / "meet"
  meeting.mkdir()
  group = MeetingGroup(str(meeting), 2, fail_id=specs[2].run_id)
  res = local.run_sweep(
    specs, CountingRun(str(tmp_path / "log")), tmp_path, group_fn=group, workers=2, pool="processes", progress=False
  )
  assert sorted(f[0] for f in res.failures) == sorted(s.run_id for s in specs[2:4])
  assert "RuntimeError: boom" in res.failures[0][1]
  # Which process runs the units after the first two is a race (the one that failed may take none), so
  # the processes and their CPUs are read from the rendezvous, where every unit left its mark.
  cpus = {int(f.name.rsplit(".", 1)[1]): f.read_text() for f in meeting.iterdir() if f.name != "failed"}
  assert len(cpus) == 2 and os.getpid() not in cpus
  assert {r["pid"] for r in res.rows} <= set(cpus)
  assert all("," not in c for c in cpus.values())  # one CPU each
  if len(local.usable_cpus()) >= 2:
    assert len(set(cpus.values())) == 2
  for r in tables.read_rows(tmp_path / "runs.csv"):
    spec = next(s for s in specs if s.run_id == r["run_id"])
    assert float(r["score"]) == synthetic_score(spec)
  again = local.run_sweep(
    specs, CountingRun(str(tmp_path / "log")), tmp_path, group_fn=group, workers=2, pool="processes", progress=False
  )
  assert sorted(r["run_id"] for r in again.rows) == sorted(s.run_id for s in specs[2:4]) and again.skipped == 6
  with pytest.raises(errors.ConfigError, match="does not pickle.*pool='threads'"):
    local.run_sweep(
      specs, CountingRun(str(tmp_path / "log")), tmp_path / "y", group_fn=lambda u, d: [], workers=2, progress=False
    )
  with pytest.raises(errors.ConfigError, match="pool must be one of"):
    local.run_sweep(specs, CountingRun(str(tmp_path / "log")), tmp_path / "z", workers=2, pool="fibers", progress=False)


class DyingGroup:
  """A picklable group function whose worker process SIGKILLs itself on the unit of `die_id`."""

  def __init__(self, die_id: str):
    self.die_id = die_id

  def __call__(self, unit, dirs):
    if unit[0].run_id == self.die_id:
      os.kill(os.getpid(), 9)
    return [{"score": synthetic_score(s)} for s in unit]


def test_a_dead_worker_process_is_reported_and_a_rerun_runs_what_is_left(tmp_path, importable_tests):
  specs = _specs()  # 4 units
  group = DyingGroup(specs[6].run_id)  # the last unit
  res = local.run_sweep(
    specs, CountingRun(str(tmp_path / "log")), tmp_path, group_fn=group, workers=2, pool="processes", progress=False
  )
  failed = {f[0] for f in res.failures}
  assert {specs[6].run_id, specs[7].run_id} <= failed and len(res.rows) + len(failed) == len(specs)
  assert all("a worker process died" in f[1] and "run the same command again" in f[1] for f in res.failures)
  kept = {r["run_id"] for r in tables.read_rows(tmp_path / "runs.csv")}
  assert kept == {r["run_id"] for r in res.rows} and not kept & failed  # every finished row is kept
  again = local.run_sweep(
    specs, CountingRun(str(tmp_path / "log")), tmp_path, group_fn=DyingGroup(""), workers=2, progress=False
  )
  # the rerun runs what is left (a unit whose worker wrote its done markers as the pool broke counts as done)
  assert {r["run_id"] for r in again.rows} <= failed and again.skipped + len(again.rows) == len(specs)
  assert not again.failures
  assert sorted(r["run_id"] for r in tables.read_rows(tmp_path / "runs.csv")) == sorted(s.run_id for s in specs)


_KILLED_SWEEP = r"""
import os, signal, sys, time
from rbve.experiments import restore, sweeps
from rbve.launch import local
out, log, kill_after = sys.argv[1], sys.argv[2], int(sys.argv[3])
preset = sweeps.REDUCED.replace(num_steps=10, epsilons=(0.0, 0.5), seeds=(0, 1))
specs = sweeps.make_runs(preset, tasks=["catch"], methods=["DDQN", "BR"])

def run(spec, run_dir):
  with open(log, "a") as f:
    f.write(f"start {spec.run_id}\n")
  ended = sum(1 for line in open(log) if line.startswith("end"))
  if kill_after >= 0 and ended == kill_after:
    os.kill(os.getpid(), signal.SIGKILL)  # killed in the middle of a run
  with open(log, "a") as f:
    f.write(f"end {spec.run_id}\n")
  return {"score": 10 * spec.epsilon + spec.seed}

local.run_sweep(specs, run, out, progress=False)
"""


def test_a_killed_sweep_resumes_without_rerunning_finished_cells(tmp_path):
  out, log = tmp_path / "out", tmp_path / "log"
  killed = subprocess.run([sys.executable, "-c", _KILLED_SWEEP, str(out), str(log), "3"])
  assert killed.returncode == -9
  starts = _counts(log, "start")
  assert sum(_counts(log, "end").values()) == 3 and len(starts) == 4
  assert len(local.ResultsStore(out).rows()) == 3
  resumed = subprocess.run([sys.executable, "-c", _KILLED_SWEEP, str(out), str(log), "-1"])
  assert resumed.returncode == 0
  specs = _specs()
  starts, ends = _counts(log, "start"), _counts(log, "end")
  assert ends == {s.run_id: 1 for s in specs}  # every run finished exactly once
  assert sorted(starts.values()) == [1] * 7 + [2]  # only the killed run started twice
  rows = local.ResultsStore(out).rows()
  assert sorted(r["run_id"] for r in rows) == sorted(s.run_id for s in specs)


@pytest.fixture(scope="module")
def local_ray():
  """One local Ray with 2 CPUs for this module's Ray tests (run_sweep leaves a Ray it did not
  start running)."""
  ray = pytest.importorskip("ray")
  from rbve.launch import ray_sweep

  started = ray_sweep.init_ray(num_cpus=2)
  yield ray
  if started:
    ray.shutdown()


@pytest.mark.xdist_group("ray")
def test_ray_sweep_on_a_local_two_cpu_ray_skips_finished_runs(tmp_path, local_ray):
  import ray.cloudpickle

  ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
  from rbve.launch import ray_sweep

  assert local_ray.cluster_resources()["CPU"] == 2
  specs = _specs()
  log = tmp_path / "log"
  local.run_sweep(specs[:3], CountingRun(str(log)), tmp_path / "out", progress=False)
  res = ray_sweep.run_sweep(specs, CountingRun(str(log), sleep=0.5), tmp_path / "out", num_cpus=2, progress=False)
  assert res.skipped == 3 and len(res.rows) == 5 and not res.failures
  assert {r["launcher"] for r in res.rows} == {"ray"}
  assert len({r["pid"] for r in res.rows}) == 2  # two workers ran in parallel
  # each single-run task (one CPU, no GPU) ran pinned to a CPU of its own, and its worker's XLA on one thread
  assert all("," not in r["cpus"] and r["xla_threads"] == 1 for r in res.rows), res.rows
  if len(local.usable_cpus()) >= 2:
    assert len({r["cpus"] for r in res.rows}) == 2
  assert _counts(log, "end") == {s.run_id: 1 for s in specs}
  rows = tables.read_rows(tmp_path / "out" / "runs.csv")
  assert sorted(r["run_id"] for r in rows) == sorted(s.run_id for s in specs)
  assert "| BR | 1.50 ± 0.50 | 6.50 ± 0.50 |" in tables.markdown_table(rows)
  # map_tasks (the dataset phase) takes any picklable callable, results in input order.
  import functools

  assert ray_sweep.map_tasks(functools.partial(pow, 2), [3, 1, 2], progress=False) == [8, 2, 4]
  # The workers see this process's XLA flags, none of their own: XLA_FLAGS enters JAX's compilation-cache key,
  # so the same key lets a worker load the programs that local runs compiled.
  assert ray_sweep.map_tasks(os.getenv, ["XLA_FLAGS"], progress=False) == [os.getenv("XLA_FLAGS")]


# ------------------------------------------------------------------------------------------------
# Evaluator polling (the layout of rbve.experiments.checkpointing: ckpt_<step>/ with COMPLETE)


def _complete_checkpoint(root: Path, step: int) -> Path:
  path = root / f"ckpt_{step:010d}"
  path.mkdir(parents=True)
  (path / "value.txt").write_text(str(step * 10))
  (path / "COMPLETE").write_text("")
  return path


def _read_value(path: Path, step: int) -> dict:
  return {"mean_return": float((path / "value.txt").read_text()) + 0.5}


def test_evaluator_skips_a_checkpoint_being_written_and_picks_it_up_once_complete(tmp_path):
  root = tmp_path / "checkpoints"
  _complete_checkpoint(root, 100)
  temp = root / ".tmp-ckpt_0000000200-77-abcd"  # a writer's temp directory
  temp.mkdir()
  (temp / "value.txt").write_text("garbage")
  partial = root / "ckpt_0000000300"  # a step directory without COMPLETE
  partial.mkdir()
  (partial / "value.txt").write_text("")
  seen = []
  ev = evaluator_lib.Evaluator(
    root, lambda p, s: (seen.append(s), _read_value(p, s))[1], tmp_path / "eval.csv", log=lambda m: None
  )
  assert [r["step"] for r in ev.poll_once()] == [100]
  assert ev.poll_once() == []  # nothing new: nothing evaluated twice
  (partial / "value.txt").write_text("3000")
  (partial / "COMPLETE").write_text("")
  os.replace(temp, root / "ckpt_0000000200")
  (root / "ckpt_0000000200" / "value.txt").write_text("2000")
  (root / "ckpt_0000000200" / "COMPLETE").write_text("")
  assert [r["step"] for r in ev.poll_once()] == [200, 300]
  assert seen == [100, 200, 300]
  rows = ev.rows()
  assert [(int(r["step"]), float(r["mean_return"])) for r in rows] == [(100, 1000.5), (200, 2000.5), (300, 3000.5)]
  # A restarted evaluator continues: it does not evaluate the same checkpoints again.
  again = evaluator_lib.Evaluator(root, lambda p, s: pytest.fail("re-evaluated"), tmp_path / "eval.csv")
  assert again.poll_once() == []


def test_evaluator_runs_until_the_learner_is_done_evaluating_each_checkpoint_once(tmp_path):
  root = tmp_path / "checkpoints"
  done = tmp_path / "LEARNER_DONE"

  def learner():
    for step in (10, 20, 30, 40):
      time.sleep(0.15)
      _complete_checkpoint(root, step)
    done.write_text("")

  thread = threading.Thread(target=learner)
  thread.start()
  ev = evaluator_lib.Evaluator(root, _read_value, tmp_path / "eval.csv", log=lambda m: None)
  rows = ev.run(done=done.exists, poll_interval=0.05, timeout=30)
  thread.join()
  assert [r["step"] for r in rows] == [10, 20, 30, 40]
  assert [int(r["step"]) for r in ev.rows()] == [10, 20, 30, 40]


def test_evaluator_stops_at_the_final_step_and_on_timeout(tmp_path):
  root = tmp_path / "checkpoints"
  for step in (5, 10):
    _complete_checkpoint(root, step)
  ev = evaluator_lib.Evaluator(root, _read_value, tmp_path / "a.csv", log=lambda m: None)
  assert [r["step"] for r in ev.run(final_step=10, poll_interval=0.01, timeout=5)] == [5, 10]
  ev = evaluator_lib.Evaluator(root, _read_value, tmp_path / "b.csv", log=lambda m: None)
  t0 = time.monotonic()
  assert len(ev.run(final_step=99, poll_interval=0.05, timeout=0.3)) == 2
  assert time.monotonic() - t0 < 5


# ------------------------------------------------------------------------------------------------
# Tiny real sweeps (run_experiment on a small catch dataset) through each launcher.

_TINY = sweeps.REDUCED.replace(
  num_steps=100,
  eval_every=50,
  eval_episodes=2,
  score_window=0.5,
  epsilons=(0.0,),
  seeds=(0, 1),
  dataset_episodes={"catch": 20},
)


def _tiny_specs(methods=("DDQN", "BR")):
  return sweeps.make_runs(_TINY, tasks=["catch"], methods=methods)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
  from rbve.studies import bsuite_study

  root = tmp_path_factory.mktemp("data")
  bsuite_study.prepare_datasets(_tiny_specs(), launcher="local", data_root=str(root), progress=False)
  return str(root)


@pytest.fixture(scope="module")
def local_study(tmp_path_factory, data_root):
  from rbve.studies import bsuite_study

  out = tmp_path_factory.mktemp("local")
  # the one-by-one path (no fusing, bsuite's Python environments): the reference the compiled path is checked against
  res = bsuite_study.run_study(
    _tiny_specs(), out, launcher="local", data_root=data_root, progress=False, fuse=False, eval_backend="python"
  )
  return out, res


def _eval_rows(run_dir: Path) -> list[dict]:
  return tables.read_rows(run_dir / "logs" / "eval.csv")


def test_tiny_local_sweep_writes_the_protocol_csv_table_and_figure(local_study):
  out, res = local_study
  assert res.ran == 4 and not res.failures and res.skipped == 0
  rows = tables.read_rows(out / "runs.csv")
  assert sorted(r["method"] for r in rows) == ["BR", "BR", "DDQN", "DDQN"]
  for r in rows:
    evals = _eval_rows(out / "runs" / r["run_id"])
    assert [int(e["step"]) for e in evals] == [50, 100]
    # score_window 0.5 of 100 steps: the evaluations at steps >= 50, averaged.
    assert float(r["score"]) == pytest.approx(sum(float(e["mean_return"]) for e in evals) / 2)
    assert float(r["wall_time_s"]) > 0 and r["evaluator"] == "in-process"
  table = (out / "table.md").read_text()
  assert table.startswith("| method | catch ε=0 |") and "| DDQN |" in table and "| BR |" in table
  assert (out / "figures" / "score_vs_epsilon_catch.png").stat().st_size > 5000


def test_vmapped_seeds_reproduce_the_sequential_runs(tmp_path, data_root, local_study):
  from rbve.studies import bsuite_study

  out, _ = local_study
  specs = _tiny_specs(("DDQN",))
  res = bsuite_study.run_study(
    specs,
    tmp_path,
    launcher="local",
    data_root=data_root,
    progress=False,
    final_episodes=0,
    vmap_seeds=True,
    outputs=False,
  )
  assert res.ran == 2 and not res.failures
  seq = {r["run_id"]: r for r in tables.read_rows(out / "runs.csv")}
  for r in tables.read_rows(tmp_path / "runs.csv"):
    assert r["launcher"] == "local-vmap" and r["group_size"] == "2"
    assert float(r["score"]) == float(seq[r["run_id"]]["score"])
    want = float(seq[r["run_id"]]["overestimation_error"])
    assert float(r["overestimation_error"]) == pytest.approx(want, rel=1e-4)


def test_vmapped_bc_seeds_report_no_value_errors_as_a_run_alone_does(tmp_path, data_root):
  """BC's policy reports logits, not action values: its value errors are NaN, vmapped or not."""
  from rbve.studies import bsuite_study

  specs = _tiny_specs(("BC",))
  for name, vmap in (("alone", False), ("vmapped", True)):
    res = bsuite_study.run_study(
      specs,
      tmp_path / name,
      launcher="local",
      data_root=data_root,
      progress=False,
      final_episodes=0,
      vmap_seeds=vmap,
      outputs=False,
    )
    assert res.ran == 2 and not res.failures
    for r in tables.read_rows(tmp_path / name / "runs.csv"):
      assert math.isnan(float(r["overestimation_error"])), (name, r["overestimation_error"])
      for e in _eval_rows(tmp_path / name / "runs" / r["run_id"]):
        assert math.isnan(float(e["value_error"])) and not math.isnan(float(e["mean_return"]))


@pytest.mark.parametrize("preset", sorted(sweeps.PRESETS))
def test_every_grid_a_fused_study_forms_is_one_plan(preset):
  """group_by_grid never puts together runs that prepare() refuses to train as one program: in every
  preset each group's configs share one plan key (BCQ's thresholds, which shape the policy, are grids of
  their own; the loss weights of the ranking and CQL terms vary within one)."""
  from rbve.experiments import plan
  from rbve.studies import bsuite_study

  specs = sweeps.make_runs(sweeps.get_preset(preset), tasks=["catch"], epsilons=[0.0], seeds=[0, 1])
  groups = bsuite_study.group_by_grid(specs)
  for group in groups:
    keys = {plan.plan_key(bsuite_study.experiment_config(s, Path(s.run_id), "data")) for s in group}
    assert len(keys) == 1, [s.run_id for s in group]
  methods = {s.method for s in specs}
  settings = {m: {s.setting for s in specs if s.method == m} for m in methods}
  grids = {m: sum(g[0].method == m for g in groups) for m in methods}
  # one grid per method, except BCQ: one per threshold
  assert grids == {m: len({x.split("coef=")[-1] for x in settings[m]}) if m == "BCQ" else 1 for m in methods}


def test_fused_grids_reproduce_the_sequential_runs(tmp_path, data_root, local_study):
  from rbve.studies import bsuite_study

  out, _ = local_study
  specs = sweeps.make_runs(_TINY.replace(learning_rates=(1e-4, 3e-4)), tasks=["catch"], methods=["BR"])
  assert [len(g) for g in bsuite_study.group_by_grid(specs)] == [4]
  res = bsuite_study.run_study(
    specs,
    tmp_path,
    launcher="local",
    data_root=data_root,
    progress=False,
    final_episodes=0,
    fuse=True,
    eval_backend="jax",
    outputs=False,
  )
  assert res.ran == 4 and not res.failures
  seq = {r["run_id"]: r for r in tables.read_rows(out / "runs.csv")}
  rows = tables.read_rows(tmp_path / "runs.csv")
  assert sorted(float(r["learning_rate"]) for r in rows) == [1e-4, 1e-4, 3e-4, 3e-4]
  compared = 0
  for r in rows:
    assert r["group_size"] == "4" and r["grid_size"] == "4"
    if r["run_id"] in seq:  # the settings the sequential study ran: the same scores (catch)
      compared += 1
      assert float(r["score"]) == float(seq[r["run_id"]]["score"])
      want = float(seq[r["run_id"]]["overestimation_error"])
      assert float(r["overestimation_error"]) == pytest.approx(want, rel=1e-3)
  assert compared == 2
  # every member of the fused grid is a run: its record and checkpoints, restored one by one, and the
  # separate evaluator, FQE and --select fqe's post-pass read it as a run alone
  assert not (tmp_path / "grids").exists()
  member = tmp_path / "runs" / rows[3]["run_id"]
  assert restore.read_record(member)["training"]["traced"] == ["learning_rate", "ranking_coef"]
  restored = restore.restore_agent(member)
  assert restored.step == _TINY.num_steps and restored.config.learning_rate == float(rows[3]["learning_rate"])
  assert cli.main(["evaluator", "--workdir", str(member), "--once"]) == 0
  ev = tables.read_rows(member / evaluator_lib.EVAL_CSV)
  inproc = {int(e["step"]): e for e in _eval_rows(member)}
  for e in ev:  # the separate evaluator's rows are the in-process ones at the checkpointed steps
    assert float(e["mean_return"]) == float(inproc[int(e["step"])]["mean_return"])
  assert cli.main(["evaluate-offline", "--run", str(member), "--dataset", "run", "--steps", "200"]) == 0
  assert (member / "fqe.json").is_file()
  from rbve.studies import fqe_selection

  assert fqe_selection.run_estimate(member, num_steps=200) is not None


def test_concurrent_fused_grids_give_the_numbers_of_one_grid_at_a_time(tmp_path, data_root):
  """--fuse --workers 2: three grids (one per method), two at a time in worker processes pinned to one
  core each (the CPU default); every run's evaluations and score equal those of --workers 1 (in this
  process, XLA's threads), bit for bit."""
  from rbve.studies import bsuite_study

  specs = _tiny_specs(("DDQN", "BR", "BRr"))
  assert len(bsuite_study.group_by_grid(specs)) == 3
  for workers in (1, 2):
    res = bsuite_study.run_study(
      specs,
      tmp_path / f"w{workers}",
      launcher="local",
      data_root=data_root,
      progress=False,
      final_episodes=0,
      fuse=True,
      workers=workers,
      eval_backend="jax",
      outputs=False,
    )
    assert res.ran == 6 and not res.failures
  one = {r["run_id"]: r for r in tables.read_rows(tmp_path / "w1" / "runs.csv")}
  two = {r["run_id"]: r for r in tables.read_rows(tmp_path / "w2" / "runs.csv")}
  assert sorted(one) == sorted(two) == sorted(s.run_id for s in specs)
  for rid in one:
    assert (
      two[rid]["score"] == one[rid]["score"] and two[rid]["overestimation_error"] == one[rid]["overestimation_error"]
    )
    assert _eval_rows(tmp_path / "w2" / "runs" / rid) == _eval_rows(tmp_path / "w1" / "runs" / rid)
  for kwargs, match in (
    ({"workers": 2, "fuse": False}, "needs --fuse and --launcher local"),
    ({"workers": 2, "fuse": True, "launcher": "ray"}, "needs --fuse and --launcher local"),
    ({"workers": 0, "fuse": True}, "--workers must be >= 1"),
  ):
    with pytest.raises(errors.ConfigError, match=match):
      bsuite_study.run_study(
        specs, tmp_path / "x", data_root=data_root, progress=False, final_episodes=0, **{"launcher": "local", **kwargs}
      )


@pytest.mark.xdist_group("ray")
def test_fused_grids_on_ray_are_one_task_each_and_match_the_sequential_runs(
  tmp_path, data_root, local_study, local_ray
):
  from rbve.studies import bsuite_study

  out, _ = local_study
  specs = _tiny_specs(("DDQN", "BR"))
  res = bsuite_study.run_study(
    specs, tmp_path, launcher="ray", data_root=data_root, progress=False, fuse=True, eval_backend="jax", outputs=False
  )
  assert res.ran == 4 and not res.failures
  seq = {r["run_id"]: r for r in tables.read_rows(out / "runs.csv")}
  rows = tables.read_rows(tmp_path / "runs.csv")
  assert sorted(r["run_id"] for r in rows) == sorted(seq)
  for r in rows:  # one Ray task per grid (a method's two seeds), the sequential runs' scores
    assert r["launcher"] == "ray-group" and r["grid_size"] == "2"
    assert float(r["score"]) == float(seq[r["run_id"]]["score"])
  with pytest.raises(errors.ConfigError, match="--vmap-seeds is for --launcher local"):
    bsuite_study.run_study(specs, tmp_path / "x", launcher="ray", data_root=data_root, progress=False, vmap_seeds=True)


def test_learner_and_evaluator_processes_match_the_in_process_evaluation(tmp_path, data_root, local_study):
  from rbve.studies import bsuite_study

  out, _ = local_study
  spec = _tiny_specs(("DDQN",))[0]
  res = bsuite_study.run_study([spec], tmp_path, launcher="processes", data_root=data_root, progress=False)
  assert res.ran == 1 and not res.failures
  (row,) = tables.read_rows(tmp_path / "runs.csv")
  assert row["evaluator"] == "process"
  run_dir = tmp_path / "runs" / spec.run_id
  ev = tables.read_rows(run_dir / evaluator_lib.EVAL_CSV)
  assert [int(e["step"]) for e in ev] == [50, 100]  # each checkpoint evaluated exactly once
  assert (run_dir / evaluator_lib.LEARNER_DONE).exists()
  # The separate evaluator restores the same parameters and seeds episodes as run_experiment does.
  inproc = _eval_rows(out / "runs" / spec.run_id)
  for a, b in zip(ev, inproc):
    assert float(a["mean_return"]) == float(b["mean_return"])
    want = float(b["overestimation_error"])
    assert float(a["overestimation_error"]) == pytest.approx(want, rel=1e-6)
  seq = {r["run_id"]: r for r in tables.read_rows(out / "runs.csv")}
  assert float(row["score"]) == float(seq[spec.run_id]["score"])


@pytest.mark.xdist_group("ray")
def test_tiny_ray_sweep_with_two_cpus_matches_the_local_sweep(tmp_path, data_root, local_study, local_ray):
  from rbve.studies import bsuite_study

  out, _ = local_study
  specs = _tiny_specs(("BR",))
  res = bsuite_study.run_study(
    specs, tmp_path, launcher="ray", num_cpus=2, data_root=data_root, progress=False, final_episodes=0, fuse=False
  )
  assert res.ran == 2 and not res.failures
  rows = tables.read_rows(tmp_path / "runs.csv")
  seq = {r["run_id"]: r for r in tables.read_rows(out / "runs.csv")}
  assert sorted(r["run_id"] for r in rows) == sorted(s.run_id for s in specs)
  for r in rows:
    assert r["launcher"] == "ray" and float(r["score"]) == float(seq[r["run_id"]]["score"])
  assert "| BR |" in (tmp_path / "table.md").read_text()
  # A rerun finds everything finished and starts no Ray tasks.
  again = bsuite_study.run_study(
    specs, tmp_path, launcher="ray", num_cpus=2, data_root=data_root, progress=False, final_episodes=0, fuse=False
  )
  assert again.ran == 0 and again.skipped == 2


def test_evaluator_cli_evaluates_a_finished_runs_checkpoints_as_the_run_did(tmp_path, local_study):
  import argparse

  out, _ = local_study
  spec = _tiny_specs(("BR",))[1]
  run_dir = out / "runs" / spec.run_id
  parser = argparse.ArgumentParser()
  evaluator_command.add_arguments(parser)
  args = parser.parse_args(
    [
      "--workdir",
      str(run_dir),
      "--agent",
      "BR",
      "--task",
      "catch",
      "--seed",
      "1",
      "--eval-episodes",
      "2",
      "--csv",
      str(tmp_path / "eval.csv"),
      "--once",
      "--set",
      f"learning_rate={spec.learning_rate}",
      "--set",
      "ranking_coef=0.05",
    ]
  )
  assert evaluator_command.run(args) == 0
  ev = tables.read_rows(tmp_path / "eval.csv")
  inproc = _eval_rows(run_dir)
  assert [int(e["step"]) for e in ev] == [50, 100]
  assert [float(e["mean_return"]) for e in ev] == [float(e["mean_return"]) for e in inproc]
  assert evaluator_command.run(args) == 0 and len(tables.read_rows(tmp_path / "eval.csv")) == 2


def test_a_study_holds_its_out_and_each_unit_its_runs(tmp_path, data_root):
  """One process per directory inside a study: a study's OUT held by another live process refuses the whole
  study at once and writes nothing; a run directory held by another process fails only the grid that runs
  it (its error names the holder; the other grid's rows are written), and once the directory is free the
  same call runs that grid alone, each row once."""
  import socket

  from rbve import locks
  from rbve.studies import bsuite_study

  specs = _tiny_specs(("DDQN", "BR"))
  holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(300)"])
  lock = json.dumps({"pid": holder.pid, "host": socket.gethostname(), "started": time.time(), "command": "rbve x"})
  study = tmp_path / "study"

  def run():  # the grids one after another in this process: the locks are taken where each unit runs
    return bsuite_study.run_study(
      specs, study, launcher="local", data_root=data_root, progress=False, final_episodes=0, outputs=False, workers=1
    )

  try:
    study.mkdir()
    (study / locks.LOCK_FILE).write_text(lock)
    with pytest.raises(errors.LockedError, match=f"in use by pid {holder.pid}"):
      run()
    assert sorted(p.name for p in study.iterdir()) == [locks.LOCK_FILE]  # nothing written
    (study / locks.LOCK_FILE).unlink()
    held = study / "runs" / specs[0].run_id  # DDQN seed 0: its grid is DDQN's two seeds
    held.mkdir(parents=True)
    (held / locks.LOCK_FILE).write_text(lock)
    res = run()
    assert res.ran == 2 and sorted(rid for rid, _ in res.failures) == sorted(s.run_id for s in specs[:2])
    assert all(f"in use by pid {holder.pid}" in text for _, text in res.failures)
    assert sorted(r["method"] for r in tables.read_rows(study / "runs.csv")) == ["BR", "BR"]
    assert (held / locks.LOCK_FILE).read_text() == lock  # another's lock is left alone
  finally:
    holder.kill()
    holder.wait()
  (held / locks.LOCK_FILE).unlink()
  again = run()
  assert again.ran == 2 and again.skipped == 2 and not again.failures
  rows = tables.read_rows(study / "runs.csv")
  assert sorted(r["run_id"] for r in rows) == sorted(s.run_id for s in specs)  # each row once
  assert not (study / locks.LOCK_FILE).exists()
