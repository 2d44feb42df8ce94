"""The local launcher (one process; concurrent units in pinned worker processes or threads), and the
results store every launcher shares.

A sweep's output directory holds
  runs.csv                  one row per finished run (its config, seed, score, wall time, metrics)
  runs/<run_id>/            the run's working directory (logs, checkpoints)
  runs/<run_id>/result.json the done marker: the run's row, written atomically when the run ends
A run is finished when its row is in runs.csv or its done marker exists (a marker without a row,
left by a sweep killed between the two writes, is gathered into the CSV on the next start). Reruns
skip both.
"""

from __future__ import annotations

import concurrent.futures
import concurrent.futures.process
import csv
import dataclasses
import functools
import io
import json
import os
import pickle
import socket
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from rbve import errors
from rbve import io as rbve_io
from rbve.agents.builders import EnvironmentSpec
from rbve.agents.learning import default_updates_per_call
from rbve.experiments import loop, restore
from rbve.experiments import run as run_lib
from rbve.experiments.logging import CsvLogger
from rbve.experiments.sweeps import RunSpec, group_by_seeds

# run_fn(spec, run_dir) -> metrics (with 'score'); group_fn(specs, run_dirs) -> metrics per spec.
RunFn = Callable[[RunSpec, Path], dict[str, Any]]
GroupRunFn = Callable[[Sequence[RunSpec], Sequence[Path]], list[dict[str, Any]]]

LEADING_COLUMNS = (
  "run_id",
  "study",
  "method",
  "task",
  "epsilon",
  "seed",
  "setting",
  "learning_rate",
  "coefficient",
  "score",
  "wall_time_s",
)


class ResultsStore:
  """runs.csv plus per-run done markers under one output directory (written by one driver)."""

  def __init__(self, out_dir: str | Path, csv_name: str = "runs.csv"):
    self.out_dir = Path(out_dir)
    self.csv_path = self.out_dir / csv_name
    self.runs_dir = self.out_dir / "runs"

  def run_dir(self, run_id: str) -> Path:
    return self.runs_dir / run_id

  def marker(self, run_id: str) -> Path:
    return self.run_dir(run_id) / "result.json"

  def rows(self) -> list[dict[str, str]]:
    return rbve_io.read_csv(self.csv_path)

  def done_ids(self) -> set[str]:
    return {r["run_id"] for r in self.rows()}

  def read_marker(self, run_id: str) -> dict[str, Any] | None:
    p = self.marker(run_id)
    if not p.exists():
      return None
    try:
      return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
      return None  # unreadable marker: the run counts as not finished

  def append(self, row: dict[str, Any]) -> None:
    """Adds one row; rewrites the file (atomically) only when the row brings new columns."""
    self.out_dir.mkdir(parents=True, exist_ok=True)
    header = rbve_io.read_csv_header(self.csv_path)
    new = [k for k in row if k not in header]
    if header and not new:
      with self.csv_path.open("a", newline="") as f:
        csv.DictWriter(f, header).writerow({k: _cell(row.get(k)) for k in header})
      return
    old = self.rows()
    keys = list(header) + new
    lead = [k for k in LEADING_COLUMNS if k in keys]
    keys = lead + [k for k in keys if k not in lead]
    lines = [keys] + [[r.get(k, "") for k in keys] for r in old]
    lines.append([_cell(row.get(k)) for k in keys])
    buf = io.StringIO()
    csv.writer(buf).writerows(lines)
    rbve_io.atomic_write(self.csv_path, buf.getvalue())

  def pending(self, specs: Iterable[RunSpec]) -> list[RunSpec]:
    """Specs not yet finished; markers without a CSV row are gathered into the CSV here."""
    done = self.done_ids()
    out = []
    for spec in specs:
      rid = spec.run_id
      if rid in done:
        continue
      row = self.read_marker(rid)
      if row is not None:
        self.append(row)
        done.add(rid)
        continue
      out.append(spec)
    return out


def _cell(v: Any) -> Any:
  return "" if v is None else v


def make_row(spec: RunSpec, metrics: dict[str, Any], wall_time_s: float, launcher: str) -> dict[str, Any]:
  if "score" not in metrics:
    raise errors.ConfigError(f"run {spec.run_id}: the run function returned no 'score' ({sorted(metrics)})")
  row: dict[str, Any] = {"run_id": spec.run_id, "setting": spec.setting}
  row.update(spec.to_dict())
  row.update(metrics)
  row["wall_time_s"] = round(float(wall_time_s), 3)
  row["launcher"] = launcher
  row["host"] = socket.gethostname()
  return row


def finish_run(out_dir: str | Path, row: dict[str, Any]) -> dict[str, Any]:
  """Writes the run's done marker (atomic) and returns the row."""
  store = ResultsStore(out_dir)
  text = json.dumps(row, sort_keys=True, default=float)
  rbve_io.atomic_write(store.marker(str(row["run_id"])), text)
  return row


def execute_run(spec: RunSpec, run_fn: RunFn, out_dir: str | Path, launcher: str = "local") -> dict[str, Any]:
  """Runs one spec in its run directory, writes its done marker, returns its CSV row."""
  store = ResultsStore(out_dir)
  run_dir = store.run_dir(spec.run_id)
  run_dir.mkdir(parents=True, exist_ok=True)
  print(f"[run] start {spec.run_id}", flush=True)
  t0 = time.perf_counter()
  metrics = run_fn(spec, run_dir)
  row = make_row(spec, metrics, time.perf_counter() - t0, launcher)
  print(f"[run] done  {spec.run_id} score={float(row['score']):.3f} wall={row['wall_time_s']:.1f}s", flush=True)
  return finish_run(out_dir, row)


def execute_group(
  specs: Sequence[RunSpec], group_fn: GroupRunFn, out_dir: str | Path, launcher: str = "local-vmap"
) -> list[dict[str, Any]]:
  """Runs seeds of one cell as one program; wall time of the program is split evenly over them."""
  store = ResultsStore(out_dir)
  dirs = [store.run_dir(s.run_id) for s in specs]
  for d in dirs:
    d.mkdir(parents=True, exist_ok=True)
  print(f"[run] start {len(specs)} seeds vmapped: {specs[0].run_id} ...", flush=True)
  t0 = time.perf_counter()
  metrics = group_fn(specs, dirs)
  wall = (time.perf_counter() - t0) / max(len(specs), 1)
  if len(metrics) != len(specs):
    raise errors.ConfigError(f"group run returned {len(metrics)} results for {len(specs)} seeds")
  rows = []
  for spec, m in zip(specs, metrics):
    m = dict(m, group_size=len(specs))
    rows.append(finish_run(out_dir, make_row(spec, m, wall, launcher)))
    print(f"[run] done  {spec.run_id} score={float(m['score']):.3f}", flush=True)
  return rows


@dataclasses.dataclass
class SweepResult:
  rows: list[dict[str, Any]]  # the rows this call produced (not the ones skipped)
  skipped: int
  failures: list[tuple[str, str]]  # (run_id, error text)


def progress_bar(total: int, initial: int, desc: str, enabled: bool, unit: str = "run"):
  if not enabled:
    return None
  from tqdm import tqdm

  return tqdm(total=total, initial=initial, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True)


def default_workers() -> int:
  """The default number of concurrent grids (the study's --workers): the CPU cores this process may use, at most
  MAX_DEFAULT_WORKERS (docs/decisions/0115-concurrent-grids.md)."""
  return max(1, min(len(usable_cpus()), MAX_DEFAULT_WORKERS))


MAX_DEFAULT_WORKERS = 4


def run_sweep(
  specs: Sequence[RunSpec],
  run_fn: RunFn,
  out_dir: str | Path,
  *,
  group_fn: GroupRunFn | None = None,
  progress: bool = True,
  stop_on_error: bool = False,
  group_by: Callable[[Sequence[RunSpec]], list[list[RunSpec]]] | None = None,
  workers: int = 1,
  pool: str = "auto",
) -> SweepResult:
  """Runs every unfinished spec, in order (in this process unless workers > 1); with group_fn a cell's
  seeds at once (or the groups `group_by` forms, default sweeps.group_by_seeds).

  workers > 1 runs that many units at once (meant for whole-grid units): with pool 'processes' in
  spawned worker processes, each pinned to one of the CPUs this process may use, so every compiled
  program runs single-threaded on a core of its own (run_fn and group_fn must pickle); with
  'threads' in threads of this process, sharing its program and dataset caches. 'auto' picks
  processes on a CPU backend and threads on an accelerator, whose one device the units share
  (docs/decisions/0117). Rows reach runs.csv in the order units finish, written by this thread only;
  a unit's done markers are written as it finishes, so an interrupted sweep loses no finished unit.
  Each unit's numbers are those it gives alone."""
  if workers < 1:
    raise errors.ConfigError(f"workers must be >= 1, got {workers}")
  if pool not in POOLS:
    raise errors.ConfigError(f"pool must be one of {POOLS}, got {pool!r}")
  store = ResultsStore(out_dir)
  pending = store.pending(specs)
  skipped = len(specs) - len(pending)
  bar = progress_bar(len(specs), skipped, "sweep", progress)
  rows, failures = [], []
  units: list[list[RunSpec]] = (group_by or group_by_seeds)(pending) if group_fn else [[s] for s in pending]

  execute = functools.partial(execute_unit, run_fn=run_fn, group_fn=group_fn, out_dir=out_dir)
  if workers == 1 or len(units) < 2:
    outcomes = _in_order(units, execute)
  else:
    outcomes = _as_finished(units, execute, _unit_pool(execute, min(workers, len(units)), pool))
  try:
    for unit, new, error in outcomes:
      if error is not None:  # a failed run is recorded, the sweep goes on
        if stop_on_error:
          raise error
        for s in unit:
          failures.append((s.run_id, f"{type(error).__name__}: {error}"))
          print(f"[run] FAILED {s.run_id}: {type(error).__name__}: {error}", file=sys.stderr, flush=True)
      else:
        for row in new:
          store.append(row)
        rows.extend(new)
      if bar:
        bar.update(len(unit))
  finally:
    outcomes.close()
    if bar:
      bar.close()
  return SweepResult(rows, skipped, failures)


Outcome = tuple[list[RunSpec], list[dict[str, Any]], Exception | None]  # (unit, rows, error)


def _in_order(units: list[list[RunSpec]], execute: Callable[[list[RunSpec]], Any]) -> Iterator[Outcome]:
  """Each unit's outcome, one unit after another in this thread."""
  for unit in units:
    try:
      new = execute(unit)
    except Exception as e:  # noqa: BLE001 - handed to run_sweep
      yield unit, [], e
    else:
      yield unit, new, None


def execute_unit(
  unit: list[RunSpec], *, run_fn: RunFn, group_fn: GroupRunFn | None, out_dir: str | Path
) -> list[dict[str, Any]]:
  """One unit of a sweep: a group through group_fn (execute_group), or one run (execute_run)."""
  if group_fn is not None and len(unit) > 1:
    return execute_group(unit, group_fn, out_dir)
  return [execute_run(unit[0], run_fn, out_dir)]


POOLS = ("auto", "processes", "threads")


def usable_cpus() -> list[int]:
  """The CPUs this process may run on (all of os.cpu_count() where affinity is unknown)."""
  try:
    return sorted(os.sched_getaffinity(0))
  except (AttributeError, OSError):  # not Linux
    return list(range(os.cpu_count() or 1))


def pin_to_one_cpu(slot: Any, cpus: Sequence[int]) -> None:
  """A worker process's initializer: takes the next slot and pins every thread of the process to
  cpus[slot % len(cpus)] before JAX creates its CPU client, whose thread pool then holds one thread:
  the worker's programs run single-threaded on that core (no-op where affinity cannot be set)."""
  with slot.get_lock():
    index = slot.value
    slot.value += 1
  cpu = {cpus[index % len(cpus)]}
  try:
    threads = [int(t) for t in os.listdir("/proc/self/task")]
  except OSError:
    threads = [0]
  for tid in threads:
    try:
      os.sched_setaffinity(tid, cpu)
    except (AttributeError, OSError):
      return


def _unit_pool(execute: Callable[..., Any], workers: int, pool: str) -> concurrent.futures.Executor:
  """The executor of concurrent units (run_sweep's `pool`)."""
  if pool == "auto":
    pool = "processes" if jax.default_backend() == "cpu" else "threads"
  if pool == "threads":
    return concurrent.futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="rbve-unit")
  try:
    pickle.dumps(execute)
  except Exception as e:  # noqa: BLE001 - any pickling failure gets the same advice
    raise errors.ConfigError(
      f"run_sweep(workers={workers}): units run in worker processes, but the run function does not pickle "
      f"({type(e).__name__}: {e}); pass module-level functions (or functools.partial of them), or pool='threads'"
    ) from e
  import multiprocessing

  context = multiprocessing.get_context("spawn")  # a fresh interpreter: no JAX client inherited
  return concurrent.futures.ProcessPoolExecutor(
    max_workers=workers,
    mp_context=context,
    initializer=pin_to_one_cpu,
    initargs=(context.Value("i", 0), usable_cpus()),
  )


def _as_finished(
  units: list[list[RunSpec]], execute: Callable[[list[RunSpec]], Any], pool: concurrent.futures.Executor
) -> Iterator[Outcome]:
  """The units on `pool`; their outcomes as they finish, to the consuming thread."""
  futures = {pool.submit(execute, unit): unit for unit in units}
  try:
    for future in concurrent.futures.as_completed(futures):
      error = future.exception()
      if isinstance(error, concurrent.futures.process.BrokenProcessPool):
        error = errors.RbveError(
          "a worker process died (killed, or out of memory) while this unit ran or waited for one; "
          "the units finished before it are kept: run the same command again to run the rest"
        )
      yield futures[future], [] if error is not None else future.result(), error
  except BaseException:
    # Units not started are dropped; running ones finish (a thread cannot be stopped; a worker
    # process gets the terminal's Ctrl-C itself) and leave their done markers, which the next start
    # gathers into runs.csv.
    pool.shutdown(wait=False, cancel_futures=True)
    raise
  pool.shutdown(wait=True)


# ------------------------------------------------------------------------------------------------
# ExperimentConfigs in this process: sequentially (run_experiment), or seeds vmapped in one program.


class PaddedStore(NamedTuple):
  """DeviceStores of several datasets padded to one shape and stacked on a leading seed axis.

  Under vmap each seed sees its own `base` slice and samples uniformly from its first `count`
  transitions (index = randint(key, [B], 0, count)), as DeviceStore.sample does with its size.
  """

  base: Any  # DeviceStore with leaves [S, T_max, ...] / frames [S, F_max, ...]
  count: Any  # int32 [S] (a scalar per seed inside vmap)

  def sample(self, key: Any, batch_size: int) -> Any:
    index = jax.random.randint(key, (batch_size,), 0, self.count)
    return self.base.gather(index)


def bucket_size(n: int) -> int:
  """n rounded up to a power of two: the grids of one task (datasets of different sizes) share one
  compiled program, for at most twice the memory of the largest dataset (padding costs no compute)."""
  n = max(int(n), 1)
  return 1 << (n - 1).bit_length()


def stack_stores(stores: Sequence[Any], *, bucket: bool = True) -> PaddedStore:
  """Pads every DeviceStore to the largest transition and frame counts (with `bucket`, rounded up by
  bucket_size) and stacks them. Padding never changes what a run samples: run s draws its indices from
  its own first count[s] transitions."""
  first = stores[0]
  for s in stores[1:]:
    if s.observation_spec != first.observation_spec:
      raise errors.ConfigError(
        f"vmapped seeds need datasets of one observation shape; found {first.observation_spec} and {s.observation_spec}"
      )
  fields = first._fields
  padded = []
  for name in fields:
    leaves = [getattr(s, name) for s in stores]
    n = max(int(x.shape[0]) for x in leaves)
    n = bucket_size(n) if bucket else n
    padded.append(jax.device_put(stack_padded(leaves, n)))
  base = type(first)(*padded)
  return PaddedStore(base, jax.device_put(np.array([s.size for s in stores], np.int32)))


def stack_padded(arrays: Sequence[Any], n: int) -> np.ndarray:
  """[len(arrays), n, ...]: each array zero-padded to n rows. Built on the host in numpy: on the
  device each array shape would compile a pad and a stack program of its own (1-2 s per grid)."""
  first = np.asarray(arrays[0])
  out = np.zeros((len(arrays), n) + first.shape[1:], first.dtype)
  for i, x in enumerate(arrays):
    x = np.asarray(x)
    out[i, : x.shape[0]] = x
  return out


def stack_trees(trees: Sequence[Any]) -> Any:
  """The pytrees stacked leaf by leaf on a new leading axis, on the host (no program compiled)."""
  return jax.device_put(jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees))


@dataclasses.dataclass(frozen=True)
class SeedResult:
  """What one seed of a vmapped group produced (the fields of ExperimentResult the sweeps use)."""

  config: Any
  evaluations: tuple[dict[str, float], ...]
  final_score: float
  final_overestimation: float
  wall_time_s: float
  updates_per_call: int


def _group_key(config: Any) -> tuple:
  d = {
    f.name: getattr(config, f.name)
    for f in dataclasses.fields(config)
    if f.name not in ("seed", "dataset", "workdir", "load_kwargs")
  }
  lk = dict(config.load_kwargs)
  lk.pop("seed", None)
  return (json.dumps(d, sort_keys=True, default=repr), json.dumps(lk, sort_keys=True, default=repr))


def run_seeds_vmapped(configs: Sequence[Any]) -> list[SeedResult]:
  """Trains configs equal up to seed / dataset / workdir as one vmapped program, evaluating each.

  The loop is rbve.experiments.loop.train with a SeedStoresSource (every seed's dataset, padded and
  stacked); every seed is initialised from PRNGKey(seed) and evaluated with run.evaluation_row as
  run_experiment does; its eval rows (and train rows) go to <workdir>/logs/{eval,train}.csv. A group
  is not checkpointed: a killed group starts again from step 0 (the sweep skips finished groups).
  """
  if not configs:
    return []
  keys = {_group_key(c) for c in configs}
  if len(keys) != 1:
    raise errors.ConfigError(
      "run_seeds_vmapped: the configs differ in more than seed, dataset and "
      "workdir; group them with group_configs first"
    )
  t0 = time.perf_counter()
  c0 = configs[0]
  for c in configs:
    c.validate()
  agent = run_lib.resolve_agent(c0)
  builder = restore.builder_of(agent)
  k = run_lib.choose_updates_per_call(c0, agent.updates_per_call, default_updates_per_call(agent.network))
  sources = [str(c.dataset if c.dataset is not None else c.dataset_factory()) for c in configs]
  stores = [
    builder.make_dataset_iterator(src, loader=c.loader, **dict(c.load_kwargs)) for src, c in zip(sources, configs)
  ]
  env_factory = c0.environment_factory or run_lib.environments.environment_factory(c0.task, **dict(c0.task_kwargs))
  spec = EnvironmentSpec.from_store(stores[0])
  env_spec = EnvironmentSpec.from_environment(env_factory(0))
  spec = spec._replace(num_actions=env_spec.num_actions)
  made = restore.program(agent, spec, k)
  learner = made.learner
  # One actor (one compiled policy) for every seed: each evaluation passes its own seed.
  env_key = (
    run_lib.task_key(c0.task, c0.task_kwargs) if c0.environment_factory is None else ("factory", id(env_factory))
  )
  actor = run_lib.evaluation_actor(
    made.builder, made.policy, env_key, env_factory, backend=c0.eval_backend, task=c0.task
  )
  states = learner.init_seeds(jnp.stack([jax.random.PRNGKey(c.seed) for c in configs]))
  has_values = restore.has_values(made.builder)  # BC's policy reports logits: no value errors
  loggers = []
  for c in configs:
    if c.workdir is None:
      loggers.append(None)
      continue
    logs = Path(c.workdir) / "logs"
    pair = (CsvLogger(logs / "train.csv"), CsvLogger(logs / "eval.csv"))
    for lg in pair:
      lg.truncate(-1)
    loggers.append(pair)
  evaluations: list[list[dict[str, float]]] = [[] for _ in configs]

  def log(step: int, metrics: dict[str, Any]) -> None:
    for i, lg in enumerate(loggers):
      if lg is not None:
        values = {m: float(np.asarray(v)[i]) for m, v in sorted(metrics.items())}
        lg[0].write({"step": step, **values})

  def evaluate(step: int, states: Any) -> None:
    for i, c in enumerate(configs):
      state_i = jax.tree.map(lambda x, i=i: x[i], states)
      row = run_lib.evaluation_row(
        actor,
        learner.policy_params(state_i),
        step,
        seed=c.seed,
        episodes=c.eval_episodes,
        envs=c.eval_envs,
        has_values=has_values,
      )
      evaluations[i].append(row)
      if loggers[i] is not None:
        loggers[i][1].write(row)

  cadence = loop.Cadence(
    num_steps=c0.num_steps,
    updates_per_call=k,
    log_every=c0.log_interval,
    eval_every=c0.eval_every,
    checkpoint_every=c0.num_steps,
  )
  loop.train(
    learner,
    loop.SeedStoresSource(stack_stores(stores)),
    states,
    step=0,
    cadence=cadence,
    hooks=loop.Hooks(log=log, evaluate=evaluate),
  )
  wall = time.perf_counter() - t0
  out = []
  for c, ev in zip(configs, evaluations):
    out.append(
      SeedResult(
        config=c,
        evaluations=tuple(ev),
        final_score=run_lib.final_score(ev, c.num_steps, c.score_window),
        final_overestimation=run_lib.final_score(ev, c.num_steps, c.score_window, key="overestimation_error"),
        wall_time_s=wall,
        updates_per_call=k,
      )
    )
  return out


def group_configs(configs: Sequence[Any]) -> list[list[int]]:
  """Indices of configs equal up to seed / dataset / workdir, each group in input order."""
  groups: dict[tuple, list[int]] = {}
  for i, c in enumerate(configs):
    groups.setdefault(_group_key(c), []).append(i)
  return list(groups.values())


def run_configs(configs: Sequence[Any], *, vmap_seeds: bool = False) -> list[Any]:
  """Runs ExperimentConfigs in this process, results in input order: run_experiment each
  (resumable, checkpointed), or with vmap_seeds the configs differing only in seed / dataset as one
  program."""
  run_experiment = run_lib.run_experiment
  if not vmap_seeds:
    return [run_experiment(c) for c in configs]
  results: list[Any] = [None] * len(configs)
  for idx in group_configs(configs):
    if len(idx) == 1:
      results[idx[0]] = run_experiment(configs[idx[0]])
      continue
    for i, r in zip(idx, run_seeds_vmapped([configs[i] for i in idx])):
      results[i] = r
  return results
