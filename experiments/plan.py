"""A run is a plan: `prepare` assembles it once, `execute` trains it; a grid is the same plan with members.

  plan = prepare(config)                  # one run: a plan with one member
  plan = prepare(configs)                 # a grid: runs equal up to seed, dataset, workdir and GRID_FIELDS
  results = execute(plan)                 # one ExperimentResult per member, in input order

prepare decides everything, in this order and nowhere else:
  1. each member's dataset (ExperimentConfig.dataset, or what its factory returns) and the data spec of
     the first, read from the dataset's metadata before anything is loaded (rbve.datasets.read_spec);
  2. the agent (rbve.agents.resolve.resolve: float-action heads, a recurrent core for sequence data,
     table 5's settings on Atari), and K updates per compiled call;
  3. the evaluation environment, the data (a DeviceStore per member, read once per process, padded and
     stacked for several members; or a stream), the environment spec the networks are built for;
  4. the program (networks, learner, policy: rbve.experiments.restore.program): with several members
     the learner traces the learning rate and the coefficients that vary (Learner(traced=...)), and every
     member's state carries its own values; the members' K updates run as one vmapped call of the one
     pure update (Learner.update_pure);
  5. the evaluation (rbve.experiments.evaluation.Evaluation) and each member's run record.

execute runs the one loop (rbve.experiments.loop.train) with the plan's hooks. Every member is a run:
its own workdir holds run.json (with `training.traced`), logs/{train,eval,timing}.csv (and TensorBoard
events where asked), checkpoints/ckpt_<step> of its own learner state and experiment.json when done, so
`restore_agent`, the separate evaluator, FQE and a policy export read a member exactly as a single run.
A killed plan started again with the same configs resumes from the newest step every member has
checkpointed, bitwise: every member's state, evaluation history and CSV rows equal an uninterrupted
plan's. Several members' numbers equal the same runs done one by one within float rounding (the
batched matrix products round differently; tests/experiments/test_plan.py bounds the difference).
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import jax
import numpy as np

from rbve import environments, locks
from rbve import io as rbve_io
from rbve.agents import builders
from rbve.agents.learning import default_updates_per_call
from rbve.agents.resolve import resolve
from rbve.datasets.spec import DataSpec, read_spec
from rbve.errors import ConfigError
from rbve.experiments import checkpointing, data, loop
from rbve.experiments import evaluation as evaluation_lib
from rbve.experiments import restore as restore_lib
from rbve.experiments.config import ExperimentConfig
from rbve.experiments.logging import ExperimentLogger, ProgressBar

# AgentConfig fields the members of one plan may vary besides seed and dataset (traced in the program).
GRID_FIELDS: tuple[str, ...] = ("learning_rate", "ranking_coef", "cql_coef", "bc_coef")
CSV_LABELS = ("train", "eval", "timing")
RESULT_FILE = "experiment.json"
FINAL_RETURNS = "final_returns.npy"  # a finished run's final policy over final_episodes episodes
STREAM_STATE = "stream"  # a checkpoint's subdirectory holding the streaming iterator's position

Callback = Callable[[int, Any], None]  # (step after the call, learner state) -> None


@dataclasses.dataclass(frozen=True)
class ExperimentResult:
  """What one run (one member of a plan) produced.

  evaluations: one dict per evaluation (step, mean_return, overestimation_error, value_error, ...),
  in step order. final_score: mean of mean_return over the evaluations in the final `score_window`
  share of training (appendix D.1.1); final_overestimation likewise for the over-estimation error.
  """

  config: ExperimentConfig
  final_step: int
  evaluations: tuple[dict[str, float], ...]
  final_score: float
  final_overestimation: float
  wall_time_s: float
  updates_per_call: int
  completed: bool  # False when stopped early by `stop_after`
  resumed_from: int | None  # step of the checkpoint the run resumed from, None for a fresh start
  dataset: str
  state: Any = dataclasses.field(repr=False, default=None)  # final LearnerState
  policy_params: Any = dataclasses.field(repr=False, default=None)
  final_returns: Any = dataclasses.field(repr=False, default=None)  # [final_episodes] or None
  final_eval_s: float = 0.0  # seconds the final evaluation took in this call (0: read from disk)

  def summary(self) -> dict[str, Any]:
    """JSON-able summary (what experiment.json holds)."""
    return {
      "agent": self.config.agent,
      "agent_overrides": dict(self.config.agent_overrides),
      "task": self.config.task,
      "seed": self.config.seed,
      "dataset": self.dataset,
      "num_steps": self.config.num_steps,
      "final_step": self.final_step,
      "final_score": self.final_score,
      "final_overestimation": self.final_overestimation,
      "score_window": self.config.score_window,
      "updates_per_call": self.updates_per_call,
      "wall_time_s": self.wall_time_s,
      "completed": self.completed,
      "resumed_from": self.resumed_from,
      "evaluations": list(self.evaluations),
    }


# ------------------------------------------------------------------------------------------------
# Which runs form one plan.


def plan_key(config: ExperimentConfig) -> tuple:
  """What the members of one plan share: every field but seed, dataset, workdir and GRID_FIELDS."""
  d = {
    f.name: getattr(config, f.name)
    for f in dataclasses.fields(config)
    if f.name not in ("seed", "dataset", "workdir", "load_kwargs", "agent_overrides")
  }
  overrides = {k: v for k, v in dict(config.agent_overrides).items() if k not in GRID_FIELDS}
  varied = sorted(k for k in dict(config.agent_overrides) if k in GRID_FIELDS)
  lk = dict(config.load_kwargs)
  lk.pop("seed", None)
  return tuple(json.dumps(x, sort_keys=True, default=repr) for x in (d, overrides, varied, lk))


def plan_groups(configs: Sequence[ExperimentConfig]) -> list[list[int]]:
  """Indices of configs that can train as one plan, each group in input order."""
  groups: dict[tuple, list[int]] = {}
  for i, c in enumerate(configs):
    groups.setdefault(plan_key(c), []).append(i)
  return list(groups.values())


def choose_updates_per_call(config: ExperimentConfig, explicit: int | None, default: int) -> int:
  """K: the explicit agent setting (checked), else the largest common divisor <= default of every
  cadence (num_steps, eval_every, checkpoint_every, log_every)."""
  cadences = [config.num_steps, config.eval_every, config.checkpoint_interval, config.log_interval]
  if explicit is not None:
    config.validate(updates_per_call=explicit)
    return int(explicit)
  g = 0
  for c in cadences:
    if c:
      g = math.gcd(g, int(c))
  return max(d for d in range(1, min(default, g) + 1) if g % d == 0)


def _resolve_dataset(config: ExperimentConfig) -> str:
  path = config.dataset_factory() if config.dataset_factory is not None else config.dataset
  if path is None:
    raise ConfigError("ExperimentConfig: the dataset factory returned None; it must return a path")
  return str(path)


def data_spec_of(dataset: str, config: ExperimentConfig) -> DataSpec:
  """The dataset's DataSpec as `config` reads it (its loader and load options)."""
  return read_spec(dataset, config.loader, **dict(config.load_kwargs))


def resolve_agent(config: ExperimentConfig, data_spec: DataSpec | None = None) -> Any:
  """The AgentConfig of `config` on its dataset (rbve.agents.resolve.resolve; the data spec is read
  from the dataset when not given)."""
  if data_spec is None:
    data_spec = data_spec_of(_resolve_dataset(config), config)
  return resolve(config.agent, config.agent_overrides, data_spec, task=config.task)


# ------------------------------------------------------------------------------------------------
# The plan.


@dataclasses.dataclass(frozen=True)
class Member:
  """One run of a plan: its config, dataset, resolved agent (the program's with its traced values),
  the traced values themselves and its run record."""

  config: ExperimentConfig
  dataset: str
  agent: Any
  values: Mapping[str, float]
  record: dict

  @property
  def workdir(self) -> Path | None:
    return self.config.workdir_path


@dataclasses.dataclass(frozen=True)
class RunPlan:
  """Everything a plan's members train with (module docstring); `execute` runs it."""

  members: tuple[Member, ...]
  agent: Any  # the program's AgentConfig (the first member's; members differ only in `traced`)
  data_spec: DataSpec
  spec: Any  # EnvironmentSpec the networks are built for
  updates_per_call: int
  traced: tuple[str, ...]
  program: restore_lib.Program
  store: Any  # the member's DeviceStore (stacked PaddedStore for several), or None for a stream
  open_stream: Callable[[], Any] | None
  evaluation: evaluation_lib.Evaluation | None
  skipped: str | None  # why there is no evaluation (no environment here), or None
  cadence: loop.Cadence
  batches: str  # 'transitions' or 'sequences'

  @property
  def learner(self) -> Any:
    return self.program.learner

  @property
  def stacked(self) -> bool:
    """Whether the members train as one vmapped program (more than one member)."""
    return len(self.members) > 1

  def initial_state(self) -> Any:
    """Every member's fresh learner state: init(PRNGKey(seed)) with its traced values (stacked)."""
    learner = self.learner
    if not self.stacked:
      return learner.init(jax.random.PRNGKey(self.members[0].config.seed))
    states = [learner.with_hyperparams(learner.init(jax.random.PRNGKey(m.config.seed)), m.values) for m in self.members]
    return data.stack_trees(states)

  def source(self) -> loop.DataSource:
    """A fresh data source (a stream starts at its beginning until a checkpoint's position restores it)."""
    return data.source_of(self.store, self.open_stream, len(self.members))


def prepare(configs: ExperimentConfig | Sequence[ExperimentConfig]) -> RunPlan:
  """The RunPlan of one run or of the runs of one grid (module docstring)."""
  configs = [configs] if isinstance(configs, ExperimentConfig) else list(configs)
  if not configs:
    raise ConfigError("prepare: no runs given")
  for c in configs:
    c.validate()
  if len({plan_key(c) for c in configs}) != 1:
    raise ConfigError(
      "prepare: the runs differ in more than seed, dataset, workdir and the grid fields "
      f"{', '.join(GRID_FIELDS)}; split them with plan_groups"
    )
  c0 = configs[0]
  stacked = len(configs) > 1
  workdirs = [str(c.workdir) for c in configs if c.workdir is not None]
  if len(set(workdirs)) != len(workdirs):
    raise ConfigError("prepare: two runs of one plan share a workdir; give every run its own")
  if stacked and c0.streaming:
    raise ConfigError("prepare: streamed runs train one by one (a plan of several runs needs in-memory stores)")
  datasets = [_resolve_dataset(c) for c in configs]
  data_spec = data_spec_of(datasets[0], c0)
  agents = [resolve(c.agent, c.agent_overrides, data_spec, task=c.task) for c in configs]
  base = agents[0]
  if stacked and data_spec.batches == "sequences":
    raise ConfigError("prepare: sequence (recurrent) runs train one by one; run each config on its own")
  varied = sorted(k for k in dict(c0.agent_overrides) if k in GRID_FIELDS)
  traced = tuple(["learning_rate"] + [k for k in varied if k != "learning_rate"]) if stacked else ()
  for a, c in zip(agents, configs):
    if dataclasses.replace(a, **{k: getattr(base, k) for k in traced}) != base:
      raise ConfigError(f"prepare: run {c.workdir or c.seed} resolves to an agent that differs beyond {list(traced)}")
  for n in traced[1:]:
    zero = [c.seed for a, c in zip(agents, configs) if not getattr(a, n) > 0]
    if zero:
      raise ConfigError(
        f"prepare: {n} = 0 leaves its term out of the loss, so it cannot vary within one program "
        f"(runs of seeds {zero}): train those runs on their own (--no-fuse), or give {n} a positive value"
      )
  k = choose_updates_per_call(c0, base.updates_per_call, default_updates_per_call(base.network))
  for name in ("n_step", "discount", "frame_stack"):
    if name in c0.load_kwargs and c0.load_kwargs[name] != getattr(base, name):
      raise ConfigError(
        f"load_kwargs[{name!r}]={c0.load_kwargs[name]!r} differs from the agent's {name}="
        f"{getattr(base, name)!r}: set it once, as an agent override (agent_overrides / --set {name}=...)"
      )
  skipped = None if c0.environment_factory is not None else environments.unavailable(c0.task)
  env_factory = None
  if skipped is None:
    env_factory = c0.environment_factory or environments.environment_factory(c0.task, **dict(c0.task_kwargs))
  env_spec = builders.EnvironmentSpec.from_environment(env_factory(0)) if env_factory else None

  opener = None
  if data_spec.batches == "sequences":
    store, spec, opener = data.sequence_data(base, datasets[0], c0, k, env_spec)
  elif c0.streaming:
    store = None
    spec = data.streaming_spec(base, datasets[0], c0, env_spec)
    opener = data.stream_opener(base, datasets[0], c0, k)
  else:
    stores = [data.cached_store(base, ds, c) for ds, c in zip(datasets, configs)]
    spec = builders.EnvironmentSpec.from_store(stores[0])
    store = data.stack_stores(stores) if stacked else stores[0]
  if env_spec is None:
    env_spec = spec  # no environment here: the dataset's spec is the one recorded
  if tuple(env_spec.observation_shape) != tuple(spec.observation_shape) or env_spec.num_actions < spec.num_actions:
    raise ConfigError(
      f"dataset {datasets[0]} (observations {tuple(spec.observation_shape)}, {spec.num_actions} "
      f"actions) does not fit task {c0.task!r} (observations "
      f"{tuple(env_spec.observation_shape)}, {env_spec.num_actions} actions): pass the --task "
      f"the dataset was recorded in"
    )
  spec = spec._replace(
    num_actions=env_spec.num_actions,  # float actions: the task's bounds
    action_minimum=env_spec.action_minimum or spec.action_minimum,
    action_maximum=env_spec.action_maximum or spec.action_maximum,
  )
  if spec.continuous != data_spec.float_actions:
    raise ConfigError(
      f"dataset {datasets[0]} has {'float' if data_spec.float_actions else 'discrete'} actions, task "
      f"{c0.task!r} {'float' if spec.continuous else 'discrete'} ones: pass the --task the dataset was recorded in"
    )
  program = restore_lib.program(base, spec, k, traced, diagnostics=c0.learner_diagnostics(k))
  evaluation = None
  if env_factory is not None:
    env_key = (
      evaluation_lib.task_key(c0.task, c0.task_kwargs)
      if c0.environment_factory is None
      else ("factory", id(env_factory))
    )
    evaluation = evaluation_lib.Evaluation(
      builder=program.builder,
      policy=program.policy,
      learner=program.learner,
      task=c0.task,
      env_key=env_key,
      env_factory=env_factory,
      backend=c0.eval_backend,
      seeds=[c.seed for c in configs],
      episodes=c0.eval_episodes,
      envs=c0.eval_envs,
      has_values=restore_lib.has_values(program.builder),
    )
  members = []
  for c, a, ds in zip(configs, agents, datasets):
    values = {n: float(getattr(a, n)) for n in traced}
    record = restore_lib.make_record(c, a, spec, ds, k, batches=data_spec.batches, traced=traced)
    members.append(Member(c, ds, a, values, record))
  cadence = loop.Cadence(
    num_steps=c0.num_steps,
    updates_per_call=k,
    log_every=c0.log_interval,
    eval_every=c0.eval_every,
    checkpoint_every=c0.checkpoint_interval,
  )
  return RunPlan(
    members=tuple(members),
    agent=base,
    data_spec=data_spec,
    spec=spec,
    updates_per_call=k,
    traced=traced,
    program=program,
    store=store,
    open_stream=opener,
    evaluation=evaluation,
    skipped=skipped,
    cadence=cadence,
    batches=data_spec.batches,
  )


# ------------------------------------------------------------------------------------------------
# Resume.


@dataclasses.dataclass
class _Resumed:
  state: Any
  step: int
  evaluations: list[list[dict[str, float]]]
  wall_before: float
  resumed_from: int | None
  checkpoints: list[Path | None]


def _write_records(plan: RunPlan) -> list[Path | None]:
  """Checks every member's workdir against its record (ConfigError for another run's), writes the
  records; returns each member's newest complete checkpoint (None where there is none)."""
  found = []
  for m in plan.members:
    if m.workdir is None:
      found.append(None)
      continue
    root = m.workdir / restore_lib.CHECKPOINT_SUBDIR
    latest = checkpointing.latest_checkpoint(root)
    if restore_lib.record_path(m.workdir).exists() or latest is not None:
      saved = restore_lib.read_record(m.workdir)  # RunRecordError for a run of an older version
      restore_lib.check_same_run(saved, m.record, restore_lib.record_path(m.workdir))
    m.workdir.mkdir(parents=True, exist_ok=True)
    restore_lib.write_record(m.workdir, m.record)
    found.append(latest)
  return found


def _common_step(plan: RunPlan) -> int | None:
  """The newest step every member has a complete checkpoint of (None: some member has none)."""
  steps = None
  for m in plan.members:
    if m.workdir is None:
      return None
    have = {checkpointing.step_of(p) for p in checkpointing.list_checkpoints(m.workdir / restore_lib.CHECKPOINT_SUBDIR)}
    steps = have if steps is None else steps & have
  return max(steps) if steps else None


def _resume(plan: RunPlan, latest: list[Path | None]) -> _Resumed:
  members = plan.members
  empty = _Resumed(None, 0, [[] for _ in members], 0.0, None, [None] * len(members))
  if not any(p is not None for p in latest):
    return empty
  if plan.stacked:
    step = _common_step(plan)
    if step is None:
      warnings.warn(
        "the members of this plan have no checkpoint step in common (killed while the first was being "
        "written): training starts from step 0",
        stacklevel=3,
      )
      return empty
    paths = [checkpointing.checkpoint_path(m.workdir / restore_lib.CHECKPOINT_SUBDIR, step) for m in members]
  else:
    paths = [latest[0]]
  states, evaluations, walls = [], [], []
  for m, path in zip(members, paths):
    restored = restore_lib.restore_checkpoint(path, plan.learner, m.config.seed, record_path=m.workdir)
    step = int(restored.state["step"])
    if step > plan.cadence.num_steps:
      raise ConfigError(
        f"{path} is at step {step}, beyond num_steps={plan.cadence.num_steps}: raise num_steps or use a new workdir"
      )
    if int(np.asarray(restored.tree["learner"].step)) != step:
      raise ConfigError(
        f"{path}: learner state step {int(np.asarray(restored.tree['learner'].step))} != runner "
        f"step {step}; the checkpoint is inconsistent, delete it"
      )
    states.append(restored.tree["learner"])
    evaluations.append(list(restored.state.get("evaluations", [])))
    walls.append(float(restored.state.get("wall_time_s", 0.0)))
  state = states[0] if not plan.stacked else data.stack_trees(states)
  return _Resumed(state, step, evaluations, max(walls), step, paths)


# ------------------------------------------------------------------------------------------------
# Execute.


def _metrics_row(step: int, metrics: Mapping[str, Any], index: int | None = None) -> dict[str, Any]:
  row: dict[str, Any] = {"step": int(step)}
  for k in sorted(metrics):
    value = np.asarray(metrics[k])
    row[k] = float(value if index is None else value[index])
  return row


def execute(
  plan: RunPlan,
  *,
  stop_after: int | None = None,
  callbacks: Sequence[Callback] = (),
) -> list[ExperimentResult]:
  """Trains the plan's members, evaluating, logging and checkpointing each; resumes if it can.

  stop_after: pause once at least this many updates are done (checkpointed there); the same call
  without it later continues. callbacks: called as callback(step, learner state) after each compiled
  call's logging, evaluation and checkpointing (raising from one aborts the plan as a kill would).

  Every member's workdir is locked for the duration (rbve.locks: LockedError names the process holding
  one); a SIGTERM / SIGINT caught by rbve.signals ends it with StopRequested once the call in flight is
  finished and every member checkpointed.
  """
  workdirs = [m.workdir for m in plan.members if m.workdir is not None]
  with locks.Locks(workdirs, what="run"):
    return _execute(plan, stop_after=stop_after, callbacks=callbacks)


def _execute(plan: RunPlan, *, stop_after: int | None, callbacks: Sequence[Callback]) -> list[ExperimentResult]:
  t_start = time.perf_counter()
  members, learner, k = plan.members, plan.learner, plan.updates_per_call
  c0 = members[0].config
  source = plan.source()
  resumed = _resume(plan, _write_records(plan))
  step, evaluations, wall_before = resumed.step, resumed.evaluations, resumed.wall_before
  state = resumed.state
  if resumed.resumed_from is not None and not plan.stacked:
    found = resumed.checkpoints[0]
    if not source.restore_state(found / STREAM_STATE) and c0.streaming and step > 0:
      warnings.warn(
        f"{found} has no saved stream position: the stream restarts from its "
        "beginning (the resumed run will not match an uninterrupted one)",
        stacklevel=2,
      )
  if state is None:
    state = plan.initial_state()

  loggers: list[ExperimentLogger | None] = []
  for m in members:
    if m.workdir is None:
      loggers.append(None)
      continue
    logger = ExperimentLogger(m.workdir / "logs", tensorboard=m.config.tensorboard)
    # Rows written after the restored checkpoint are rewritten identically by this run.
    logger.truncate(step if resumed.resumed_from is not None else -1, CSV_LABELS)
    loggers.append(logger)

  desc = c0.agent if not plan.stacked else f"{c0.agent} x{len(members)}"
  bar = ProgressBar(c0.num_steps, initial=step, enabled=c0.progress, desc=desc)
  if evaluations[0]:
    bar.update(0, eval=evaluations[0][-1]["mean_return"])
  timer = {"t": time.perf_counter(), "step": step}  # the last timing row: its time and step
  printing = c0.print_evaluations and not plan.stacked

  def record(rows: Sequence[dict[str, Any]]) -> None:
    for i, row in enumerate(rows):
      evaluations[i].append(row)
      if loggers[i] is not None:
        loggers[i].write("eval", row)
    row = rows[0]
    bar.update(0, eval=row["mean_return"], overest=row["overestimation_error"])
    if printing:
      line = (
        f"[{c0.agent}] step {row['step']}: return {row['mean_return']:.3f}, over-estimation "
        f"{row['overestimation_error']:.4g}, value error {row['value_error']:.4g}"
      )
      if c0.progress:
        bar.write(line)
      else:
        print(line, flush=True)

  def evaluate(at: int, state: Any) -> None:
    record(plan.evaluation.evaluate(at, learner.policy_params(state)))

  def runner_state(i: int, at: int) -> dict[str, Any]:
    logger = loggers[i]
    return {
      "step": int(at),
      "evaluations": evaluations[i],
      "wall_time_s": wall_before + time.perf_counter() - t_start,
      "csv_rows": ({label: logger.csv(label).num_rows for label in CSV_LABELS} if logger is not None else {}),
    }

  def save(at: int, state: Any) -> None:
    for logger in loggers:  # the TensorBoard events up to the checkpoint are on disk with it
      if logger is not None:
        logger.flush()
    if not plan.stacked:
      m = members[0]
      if m.workdir is None:
        return

      def extra(directory: Path) -> None:  # the stream's position: a resumed run reads the same batches
        source.save_state(directory / STREAM_STATE)

      streamed = isinstance(source, loop.StreamSource) and source.can_save
      checkpointing.save(
        m.workdir / restore_lib.CHECKPOINT_SUBDIR,
        at,
        {"learner": state},
        runner_state(0, at),
        keep=m.config.keep_checkpoints,
        extra=extra if streamed else None,
      )
      return
    host = jax.device_get(state)
    # Every member's checkpoint first, then the pruning: a plan killed between two members' writes
    # still finds a step all of them have (the one before).
    roots = []
    for i, m in enumerate(members):
      if m.workdir is None:
        continue
      root = m.workdir / restore_lib.CHECKPOINT_SUBDIR
      checkpointing.save(root, at, {"learner": data.member_tree(host, i)}, runner_state(i, at), keep=None)
      roots.append((root, m.config.keep_checkpoints))
    for root, keep in roots:
      checkpointing.prune(root, keep)

  def log(at: int, metrics: Mapping[str, Any]) -> None:
    elapsed = time.perf_counter() - timer["t"]
    for i, logger in enumerate(loggers):
      if logger is None:
        continue
      logger.write("train", _metrics_row(at, metrics, i if plan.stacked else None))
      logger.write(
        "timing",
        {
          "step": at,
          "updates_per_s": (at - timer["step"]) / max(elapsed, 1e-9),
          "wall_time_s": wall_before + time.perf_counter() - t_start,
        },
      )
    timer["t"], timer["step"] = time.perf_counter(), at

  def count(at: int, state: Any) -> None:
    bar.update(k)

  if plan.evaluation is None:
    print(
      f"rbve: {c0.agent} on {c0.task}: evaluation skipped ({plan.skipped}); the run trains, "
      f"checkpoints and logs as usual",
      flush=True,
    )
  elif step == 0 and c0.eval_at_start and not any(e["step"] == 0 for e in evaluations[0]):
    evaluate(0, state)
    save(0, state)

  update_and_evaluate = None
  if plan.evaluation is not None and plan.evaluation.update_and_evaluate is not None:
    fused = plan.evaluation.update_and_evaluate

    def update_and_evaluate(at: int, state: Any) -> tuple[Any, dict[str, Any]]:
      state, metrics, rows = fused(at, state, plan.store)
      record(rows)
      return state, metrics

  hooks = loop.Hooks(
    log=log,
    evaluate=evaluate if plan.evaluation is not None else None,
    checkpoint=save,
    after_call=(count, *callbacks),
    update_and_evaluate=update_and_evaluate,
  )
  timer["t"] = time.perf_counter()
  try:
    end = loop.train(learner, source, state, step=step, cadence=plan.cadence, hooks=hooks, stop_after=stop_after)
  finally:
    bar.close()
    for logger in loggers:
      if logger is not None:
        logger.close()
  completed = end.step >= c0.num_steps and not end.paused
  finals, final_s = (
    _final_returns(plan, end.state)
    if completed and c0.final_episodes and plan.evaluation
    else ([None] * len(members), 0.0)
  )
  wall = wall_before + time.perf_counter() - t_start
  host = jax.device_get(end.state) if plan.stacked else None
  results = []
  for i, m in enumerate(members):
    c = m.config
    member_state = end.state if not plan.stacked else data.member_tree(host, i)
    result = ExperimentResult(
      config=c,
      final_step=end.step,
      evaluations=tuple(evaluations[i]),
      final_score=evaluation_lib.final_score(evaluations[i], c.num_steps, c.score_window),
      final_overestimation=evaluation_lib.final_score(
        evaluations[i], c.num_steps, c.score_window, key="overestimation_error"
      ),
      wall_time_s=wall,
      updates_per_call=k,
      completed=completed,
      resumed_from=resumed.resumed_from,
      dataset=m.dataset,
      state=member_state,
      policy_params=learner.policy_params(member_state),
      final_returns=finals[i],
      final_eval_s=final_s,
    )
    if m.workdir is not None and completed:
      rbve_io.atomic_write_json(m.workdir / RESULT_FILE, result.summary())
    results.append(result)
  return results


def _final_returns(plan: RunPlan, state: Any) -> tuple[list[np.ndarray], float]:
  """Every member's final returns (ExperimentConfig.final_episodes): read from <workdir>/final_returns.npy
  where a finished run wrote them, else played now (one call for every member) and written atomically."""
  episodes = int(plan.members[0].config.final_episodes)
  found: list[np.ndarray | None] = []
  for m in plan.members:
    path = None if m.workdir is None else m.workdir / FINAL_RETURNS
    saved = np.load(path) if path is not None and path.is_file() else None
    found.append(saved if saved is not None and saved.shape == (episodes,) else None)
  if all(f is not None for f in found):
    return found, 0.0
  t0 = time.perf_counter()
  played = plan.evaluation.final_returns(plan.learner.policy_params(state), episodes)
  seconds = time.perf_counter() - t0
  print(
    f"rbve: final evaluation of {len(plan.members)} run(s) x {episodes} episodes in {seconds:.1f}s",
    flush=True,
  )
  for m, returns in zip(plan.members, played):
    if m.workdir is not None:
      buffer = io.BytesIO()
      np.save(buffer, np.asarray(returns, np.float64))
      rbve_io.atomic_write(m.workdir / FINAL_RETURNS, buffer.getvalue())
  return [np.asarray(r, np.float64) for r in played], seconds


def run(configs: ExperimentConfig | Sequence[ExperimentConfig], **kwargs: Any) -> list[ExperimentResult]:
  """execute(prepare(configs), **kwargs)."""
  return execute(prepare(configs), **kwargs)


def run_all(configs: Sequence[ExperimentConfig], *, fuse: bool = True) -> list[ExperimentResult]:
  """Every config, results in input order: the configs that form one plan (plan_groups) as one program
  when `fuse` (one member each otherwise)."""
  results: list[Any] = [None] * len(configs)
  groups = plan_groups(configs) if fuse else [[i] for i in range(len(configs))]
  for idx in groups:
    for i, r in zip(idx, run([configs[i] for i in idx])):
      results[i] = r
  return results


__all__ = [
  "CSV_LABELS",
  "GRID_FIELDS",
  "RESULT_FILE",
  "ExperimentResult",
  "Member",
  "RunPlan",
  "choose_updates_per_call",
  "execute",
  "plan_groups",
  "plan_key",
  "prepare",
  "resolve_agent",
  "run",
  "run_all",
]
