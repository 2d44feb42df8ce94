"""A sweep as Ray tasks: a local Ray by default (num_cpus from the machine) or an existing cluster.

Each unfinished run is one task (`num_cpus=cpus_per_run`); the task runs `execute_run` (the code
the local launcher runs), which writes the run's done marker in its run directory; the driver
gathers the returned rows into the sweep's runs.csv as they finish. A rerun skips runs whose row
is in the CSV or whose done marker exists. Overall progress is a tqdm bar on the driver; each run
prints start/done lines (and run_experiment its evaluations) that Ray forwards from the workers.

A worker process that dies mid-run (killed, out of memory, its node lost) is retried up to
`worker_retries` times (default 1); the retry resumes the run from its newest checkpoint in its run
directory, so nothing finished is repeated. A run whose retries also die is reported in
`SweepResult.failures` as a dead worker, the other runs go on, and rerunning the sweep runs it again
(and only it, with the runs that failed).

On a cluster, `out_dir` must be on a filesystem every node sees (the markers and run directories are
written by the workers), and rbve must be importable on every node.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

from rbve import errors, locks
from rbve.experiments.sweeps import RunSpec, group_by_seeds
from rbve.launch import local

# The workers' environment: no XLA_FLAGS of ours (they would enter JAX's compilation-cache key, and a worker
# would then never load a program that a local run of the same config compiled). A CPU task's programs run
# on one core through its pinning (_ray_execute).
_WORKER_ENV = {
  "TF_CPP_MIN_LOG_LEVEL": "2",
}


def init_ray(
  address: str | None = None, num_cpus: int | None = None, *, worker_env: dict[str, str] | None = None
) -> bool:
  """Starts (address None) or joins Ray; True when this call started it (and should stop it)."""
  try:
    import ray
  except ImportError as e:
    raise errors.ConfigError("the Ray launcher needs ray: pip install 'rbve[ray]' (or pip install ray)") from e
  if ray.is_initialized():
    return False
  env = dict(_WORKER_ENV if worker_env is None else worker_env)
  runtime_env = {"env_vars": env} if env else None
  if address:
    ray.init(address=address, runtime_env=runtime_env, log_to_driver=True)
  else:
    ray.init(
      num_cpus=num_cpus or os.cpu_count() or 1, include_dashboard=False, runtime_env=runtime_env, log_to_driver=True
    )
  return True


def _ray_execute(unit: list[RunSpec], run_fn: Any, out_dir: str, grouped: bool, pin: bool) -> list[dict[str, Any]]:
  """One Ray task: a single run (run_fn), or a group of runs as one program (run_fn a GroupRunFn). A grid,
  and a single run that reserved one CPU and no GPU (`pin`), pins itself to a CPU of its node that no other
  task holds (local.pinned_to_a_free_cpu); the worker's JAX client is created inside, so XLA sizes its
  thread pool to that one CPU, as in the local launcher's pinned worker processes (0117)."""
  grid = grouped and len(unit) > 1
  if not (grid or pin):
    return [local.execute_run(unit[0], run_fn, out_dir, launcher="ray")]
  with local.pinned_to_a_free_cpu():
    local.create_jax_client()
    if grid:
      return local.execute_group(unit, run_fn, out_dir, launcher="ray-group")
    return [local.execute_run(unit[0], run_fn, out_dir, launcher="ray")]


def _apply(fn: Callable[[Any], Any], item: Any) -> Any:
  return fn(item)


def _worker_died(e: Exception) -> bool:
  """Whether a ray.get error means the worker process was lost (not an exception of the run)."""
  import ray.exceptions  # optional heavy dependency, imported only when a sweep runs on Ray

  lost = tuple(
    getattr(ray.exceptions, n)
    for n in ("WorkerCrashedError", "NodeDiedError", "OutOfMemoryError", "LocalRayletDiedError")
    if hasattr(ray.exceptions, n)
  )
  return isinstance(e, lost)


def add_ray_arguments(parser: Any) -> None:
  """--ray-address and --num-cpus, shared by every command that can launch on Ray."""
  parser.add_argument(
    "--ray-address",
    default=None,
    help="existing Ray cluster (e.g. auto or ray://host:10001); default: start a local Ray",
  )
  parser.add_argument("--num-cpus", type=int, default=None, help="local Ray CPUs (default: all)")


def map_tasks(
  fn: Callable[[Any], Any], items: Sequence[Any], *, num_cpus: float = 1.0, desc: str = "tasks", progress: bool = True
) -> list[Any]:
  """Runs fn(item) for every item as Ray tasks (Ray already initialised); results in input order.

  fn may be any picklable callable (a functools.partial, an instance with __call__).
  """
  import ray

  remote = ray.remote(num_cpus=num_cpus, max_retries=0)(_apply)
  fn_ref = ray.put(fn)
  refs = [remote.remote(fn_ref, x) for x in items]
  bar = local.progress_bar(len(refs), 0, desc, progress, unit="task")
  left = list(refs)
  while left:
    ready, left = ray.wait(left, num_returns=1)
    if bar:
      bar.update(len(ready))
  if bar:
    bar.close()
  return ray.get(refs)


def run_sweep(
  specs: Sequence[RunSpec],
  run_fn: local.RunFn,
  out_dir: str | Path,
  *,
  address: str | None = None,
  num_cpus: int | None = None,
  cpus_per_run: float = 1.0,
  gpus_per_run: float = 0.0,
  progress: bool = True,
  shutdown: bool = True,
  worker_env: dict[str, str] | None = None,
  worker_retries: int = 1,
  group_fn: local.GroupRunFn | None = None,
  group_by: Callable[[Sequence[RunSpec]], list[list[RunSpec]]] | None = None,
) -> local.SweepResult:
  """Runs every unfinished spec as a Ray task; rows go to <out_dir>/runs.csv as tasks finish.

  With group_fn, each group that `group_by` forms (default sweeps.group_by_seeds) is one task
  running group_fn (a whole grid as one program, `--fuse`); a group of one runs run_fn.
  Each task reserves `cpus_per_run` CPUs and `gpus_per_run` GPUs (1 on a GPU cluster, so runs never
  share an accelerator). A task whose worker process dies is run again up to `worker_retries` times
  (an exception raised by the run itself is not retried: it is reported in `failures`).
  """
  if worker_retries < 0:
    raise errors.ConfigError(f"worker_retries={worker_retries}: expected >= 0")
  with locks.DirectoryLock(out_dir, what="study output"):
    store = local.ResultsStore(out_dir)
    pending = store.pending(specs)
    skipped = len(specs) - len(pending)
    rows: list[dict[str, Any]] = []
    failures: list[tuple[str, str]] = []
    if not pending:
      return local.SweepResult(rows, skipped, failures)
    started = init_ray(address, num_cpus, worker_env=worker_env)
    import ray

    try:
      # max_retries counts system failures only (a dead worker), not exceptions of the run
      remote = ray.remote(
        num_cpus=cpus_per_run, num_gpus=gpus_per_run, max_retries=worker_retries, retry_exceptions=False
      )(_ray_execute)
      run_ref, group_ref = ray.put(run_fn), ray.put(group_fn)
      units = (group_by or group_by_seeds)(pending) if group_fn else [[s] for s in pending]
      pin = cpus_per_run <= 1 and not gpus_per_run
      out = str(Path(out_dir).resolve())
      refs = {}
      for unit in units:
        grouped = group_fn is not None and len(unit) > 1
        refs[remote.remote(unit, group_ref if grouped else run_ref, out, grouped, pin)] = unit
      bar = local.progress_bar(len(specs), skipped, "sweep (ray)", progress)
      while refs:
        ready, _ = ray.wait(list(refs), num_returns=1)
        for ref in ready:
          unit = refs.pop(ref)
          try:
            new = ray.get(ref)
          except Exception as e:  # noqa: BLE001 - RayTaskError wraps the run's exception
            text = f"{type(e).__name__}: {e}"
            if _worker_died(e):
              text = (
                f"its worker process died ({type(e).__name__}) {worker_retries + 1} time(s): killed, "
                f"out of memory or its node lost; the finished runs are kept and rerunning the sweep "
                f"resumes this one from its newest checkpoint"
              )
            for spec in unit:
              failures.append((spec.run_id, text))
              print(f"[ray] FAILED {spec.run_id}: {text}", file=sys.stderr, flush=True)
          else:
            for row in new:
              store.append(row)
              rows.append(row)
              msg = f"[ray] {row['run_id']} score={float(row['score']):.3f} wall={row['wall_time_s']:.1f}s"
              (bar.write(msg, file=sys.stderr) if bar else print(msg, flush=True))
          if bar:
            bar.update(len(unit))
      if bar:
        bar.close()
    finally:
      if started and shutdown:
        ray.shutdown()
    return local.SweepResult(rows, skipped, failures)
