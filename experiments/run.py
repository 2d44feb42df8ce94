"""`run_experiment(config)`: train one agent offline; evaluate, log, checkpoint and resume exactly.

The loop, with K = updates_per_call learner updates per compiled call:

  state = restore(latest checkpoint) or learner.init(PRNGKey(seed))
  while step < num_steps:
    state, metrics = learner.update(state, store)          # K updates, sampling inside jit
    step += K
    every log_every:        a train.csv row (the call's metrics, averaged over its K updates)
    every eval_every / end: evaluate -> an eval.csv row (mean return, over-estimation error, ...)
    every checkpoint_every / end: checkpoint {learner state} + {step, evaluations, CSV rows}

Exact resume: all training randomness lives in the learner state (its rng is split inside each
update), and evaluation `s` uses keys and an environment seeded only by (seed, s). A run killed at
any moment and started again with the same config and workdir restores its newest checkpoint, drops
the CSV rows written after it, and repeats the same updates: final parameters, evaluation history
and CSV rows equal those of a run never interrupted (wall-clock figures go to timing.csv and
TensorBoard only).

The loop itself is rbve.experiments.loop.train; this module gives it its data source (a device
store, or a stream whose position each checkpoint saves) and its hooks (logs, evaluation,
checkpoints).

Files under `workdir`: run.json (the run record, written at the start: the resolved agent config,
environment spec, data and evaluation settings; see restore.py), checkpoints/ckpt_<step>/ (see
checkpointing.py), logs/{train,eval,timing}.csv, logs/tensorboard/ (events), experiment.json (the
final summary, written when the run completes). A resumed run is restored by
restore.restore_agent from run.json and its newest checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import jax
import numpy as np

from rbve import caching, environments
from rbve import io as rbve_io

# rbve.agents before anything that loads TensorFlow (rlax -> distrax -> tfp breaks otherwise).
from rbve.agents import builders, ingraph_eval
from rbve.agents.config import AGENTS, agent_config, atari_config, for_float_actions
from rbve.agents.learning import default_updates_per_call
from rbve.datasets import loaders, rlu_dmlab, sequences
from rbve.environments import jax_bsuite
from rbve.errors import ConfigError
from rbve.experiments import checkpointing, loop, recurrent
from rbve.experiments import restore as restore_lib
from rbve.experiments.config import IN_GRAPH_BACKENDS, ExperimentConfig
from rbve.experiments.logging import ExperimentLogger, ProgressBar

EVAL_STREAM = 1  # np.random.SeedSequence([seed, step, EVAL_STREAM]) seeds evaluation `step`
CSV_LABELS = ("train", "eval", "timing")
RESULT_FILE = "experiment.json"
STREAM_STATE = "stream"  # a checkpoint's subdirectory holding the streaming iterator's position

Callback = Callable[[int, Any], None]  # (step after the call, learner state) -> None


@dataclasses.dataclass(frozen=True)
class ExperimentResult:
  """What a run produced.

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


def evaluation_seed(seed: int, step: int) -> int:
  """The seed of the evaluation at learner step `step` of a run seeded `seed`."""
  return int(np.random.SeedSequence([int(seed), int(step), EVAL_STREAM]).generate_state(1)[0] >> 1)


def final_score(
  evaluations: Sequence[Mapping[str, float]], num_steps: int, window: float, key: str = "mean_return"
) -> float:
  """Mean of `key` over evaluations at step >= (1 - window) num_steps (the last one if none)."""
  if not evaluations:
    return float("nan")
  start = (1.0 - window) * num_steps - 1e-9
  inside = [float(e[key]) for e in evaluations if e["step"] >= start]
  if not inside:
    inside = [float(max(evaluations, key=lambda e: e["step"])[key])]
  return float(np.mean(inside))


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
  k = max(d for d in range(1, min(default, g) + 1) if g % d == 0)
  return k


def _resolve_dataset(config: ExperimentConfig) -> str:
  if config.dataset_factory is not None:
    path = config.dataset_factory()
  else:
    path = config.dataset
  if path is None:
    raise ConfigError("ExperimentConfig: the dataset factory returned None; it must return a path")
  return str(path)


def _nbytes(tree: Any) -> int:
  return sum(int(getattr(x, "nbytes", 0)) for x in jax.tree_util.tree_leaves(tree))


# Datasets read in this process, kept up to 1 GiB in all: a study's grids and runs read each once.
STORE_CACHE_BYTES = 2**30
_STORES = caching.Memo(64, max_bytes=STORE_CACHE_BYTES, size=_nbytes)


def _streaming_spec(builder: Any, dataset: str, config: ExperimentConfig, env_spec: Any) -> Any:
  """The observation spec of a streamed dataset, from its features (nothing is read: the stream
  itself opens at the first update), and the environment's action count."""
  spec = loaders.get(config.loader).spec(dataset, **builder.load_kwargs(**config.load_kwargs))
  return builders.EnvironmentSpec(
    tuple(spec.shape), np.dtype(spec.dtype), env_spec.num_actions, env_spec.action_minimum, env_spec.action_maximum
  )


def _stream_opener(builder: Any, dataset: str, config: ExperimentConfig, k: int) -> Callable[[], Any]:
  """opens batches stacked [K, B, ...] from the streaming iterator, seeded by the run's seed (or by
  load_kwargs' seed, which then picks the episode subset as it does for a store)."""
  kwargs = {"seed": config.seed, **dict(config.load_kwargs)}

  def open_stream() -> Any:
    return builder.make_dataset_iterator(
      dataset, streaming=True, updates_per_call=k, loader=config.loader, shuffle_buffer=config.shuffle_buffer, **kwargs
    )

  return open_stream


def cached_store(builder: Any, dataset: str, load_kwargs: Mapping[str, Any], loader: str) -> Any:
  """The DeviceStore of (dataset, loader, load kwargs), cached in-process (the most recently used, up to
  STORE_CACHE_BYTES in all), so the demo's agents, a study's runs and its grids read a dataset once."""
  kwargs = builder.load_kwargs(**load_kwargs)
  key = (
    os.path.abspath(dataset) if os.path.exists(dataset) else dataset,
    loader,
    json.dumps(kwargs, sort_keys=True, default=repr),
  )
  return _STORES.get(key, lambda: builder.make_dataset_iterator(dataset, loader=loader, **load_kwargs))


_ACTORS = caching.Memo(8)  # (policy, actor) by (id(policy), environment, backend)
_FUSED = caching.Memo(8)  # ((learner, actor), UpdateAndEvaluate) by their ids


def evaluation_actor(
  builder: Any, policy: Any, env_key: Any, env_factory: Any, *, backend: str = "python", task: str | None = None
) -> Any:
  """The evaluator actor of an evaluation policy in an environment, reused in-process (the policy
  compiles once per program). backend 'jax': an InGraphEvaluator of JAX bsuite `task` (the same
  run_episodes, all episodes in one compiled call; docs/decisions/0110)."""
  key = (id(policy), env_key, backend)
  mine = lambda held: held[0] is policy  # an id is only unique while its object lives
  found, held = _ACTORS.lookup(key, mine)
  if found:
    return held[1]
  if backend in IN_GRAPH_BACKENDS:
    if recurrent.is_recurrent(builder) or task not in jax_bsuite.ENVIRONMENTS:
      raise ConfigError(
        f"eval_backend 'jax' plays feed-forward agents in the JAX bsuite tasks "
        f"({', '.join(jax_bsuite.ENVIRONMENTS)}); task {task!r} needs "
        f"--eval-backend python"
      )
    actor = ingraph_eval.InGraphEvaluator(policy, task, discount=builder.config.discount)
  elif recurrent.is_recurrent(builder):
    actor = recurrent.evaluation_actor(builder, policy, env_factory)
  else:
    actor = builder.make_actor(policy, env_factory)
  return _ACTORS.put(key, (policy, actor), mine)[1]


def fused_program(learner: Any, actor: Any) -> Any:
  """The UpdateAndEvaluate of a learner and its in-graph evaluator, reused in-process as the actors are."""
  return _FUSED.get(
    (id(learner), id(actor)),
    lambda: ((learner, actor), ingraph_eval.UpdateAndEvaluate(learner, actor)),
    valid=lambda held: held[0][0] is learner and held[0][1] is actor,
  )[1]


def task_key(task: str, task_kwargs: Mapping[str, Any]) -> tuple:
  return (task, json.dumps(dict(task_kwargs), sort_keys=True, default=repr))


def evaluation_row(
  actor: Any, policy_params: Any, step: int, *, seed: int, episodes: int, envs: int, has_values: bool = True
) -> dict[str, Any]:
  """Evaluation `step` of a run seeded `seed`: `episodes` episodes seeded by evaluation_seed(seed,
  step), `envs` in lockstep. In-process evaluation and the separate evaluator both call this."""
  lockstep = {} if int(envs) == 1 else {"num_envs": int(envs)}  # actors without lockstep play 1
  result = actor.run_episodes(policy_params, episodes, seed=evaluation_seed(seed, step), **lockstep)
  return result_row(result, step, has_values=has_values)


def result_row(result: Any, step: int, *, has_values: bool = True) -> dict[str, Any]:
  """The eval.csv row of an EvalResult at `step` (value errors NaN for a policy without values)."""
  row = {"step": int(step), **result.summary()}
  if not has_values:  # BC's policy reports logits, not action values: no value errors
    row.update(overestimation_error=float("nan"), value_error=float("nan"), squared_value_error=float("nan"))
  return row


def _metrics_row(step: int, metrics: Mapping[str, Any]) -> dict[str, Any]:
  row: dict[str, Any] = {"step": int(step)}
  for k in sorted(metrics):
    row[k] = float(np.asarray(metrics[k]))
  return row


def resolve_agent(config: ExperimentConfig) -> Any:
  """The AgentConfig of `config`: on sequence data (a 'sequences' loader) the recurrent agent with
  table 6's settings; else its agent with table 5's Atari settings as the base on an 'atari/...'
  task; then its agent_overrides."""
  if loaders.batches_of(config.loader) == "sequences":
    return recurrent.resolve_config(config.agent, config.agent_overrides)
  if config.agent in recurrent.RECURRENT_AGENTS and config.agent not in AGENTS:
    raise ConfigError(
      f"{config.agent} is a recurrent agent: it trains on sequences; pass a sequence "
      f"loader (--loader {' or '.join(k for k, v in loaders.BATCHES.items() if v == 'sequences')})"
    )
  atari = config.task.startswith(environments.ATARI_PREFIX)
  make = atari_config if atari else agent_config
  return make(config.agent, **dict(config.agent_overrides))


def _sequence_data(
  agent: Any, dataset: str, config: ExperimentConfig, k: int, env_spec: Any
) -> tuple[Any, Any, Callable[[], Any] | None]:
  """(device sequence store or None, spec, stream opener or None) of a sequence run."""
  read = loaders.get(config.loader)
  kwargs = {"discount": agent.discount, "n_step": agent.n_step, **dict(config.load_kwargs)}
  if not config.streaming:
    store = read.load(dataset, **kwargs)
    spec = builders.EnvironmentSpec(
      tuple(store.observation_spec.shape), np.dtype(store.observation_spec.dtype), int(store.num_actions)
    )
    return sequences.device_sequence_store(store), spec, None
  obs = read.spec(dataset, **kwargs)
  num_actions = (
    env_spec.num_actions if env_spec is not None else rlu_dmlab.NUM_ACTIONS if config.loader == "rlu_dmlab" else None
  )
  if num_actions is None:
    raise ConfigError(
      f"a streamed sequence dataset on task {config.task!r}: the action count comes "
      f"from the environment, which is not available; drop --streaming"
    )
  spec = builders.EnvironmentSpec(tuple(obs.shape), np.dtype(obs.dtype), int(num_actions))

  def open_stream() -> Any:
    stream = read.stream(
      dataset, agent.sample_batch_size, **{"seed": config.seed, "shuffle_buffer": config.shuffle_buffer, **kwargs}
    )
    return recurrent.stacked(stream, k)

  return None, spec, open_stream


def run_experiment(
  config: ExperimentConfig,
  *,
  stop_after: int | None = None,
  callbacks: Sequence[Callback] = (),
) -> ExperimentResult:
  """Trains `config.agent` on the dataset, evaluating, logging and checkpointing; resumes if it can.

  Args:
    config: the run.
    stop_after: pause once at least this many updates are done (checkpointing there); the same call
      without it later continues the run. For tests and time-sliced schedulers.
    callbacks: called as callback(step, learner_state) after each compiled call's logging,
      evaluation and checkpointing (raising from one aborts the run as a kill would).
  """
  t_start = time.perf_counter()
  config.validate()
  agent = resolve_agent(config)
  builder = restore_lib.builder_of(agent)
  k = choose_updates_per_call(config, agent.updates_per_call, default_updates_per_call(agent.network))
  for name in ("n_step", "discount", "frame_stack"):
    if name in config.load_kwargs and config.load_kwargs[name] != getattr(agent, name):
      raise ConfigError(
        f"load_kwargs[{name!r}]={config.load_kwargs[name]!r} differs from the "
        f"agent's {name}={getattr(agent, name)!r}: set it once, as an agent "
        f"override (agent_overrides / --set {name}=...)"
      )
  dataset = _resolve_dataset(config)
  batches = loaders.batches_of(config.loader)
  skipped = None if config.environment_factory is not None else environments.unavailable(config.task)
  env_factory = None
  if skipped is None:
    env_factory = config.environment_factory or environments.environment_factory(
      config.task, **dict(config.task_kwargs)
    )
  env_spec = builders.EnvironmentSpec.from_environment(env_factory(0)) if env_factory else None
  opener = None
  if batches == "sequences":
    store, spec, opener = _sequence_data(agent, dataset, config, k, env_spec)
  elif config.streaming:
    store = None
    spec = _streaming_spec(builder, dataset, config, env_spec)
  else:
    store = cached_store(builder, dataset, config.load_kwargs, config.loader)
    spec = builders.EnvironmentSpec.from_store(store)
  if env_spec is None:
    env_spec = spec  # no environment here: the dataset's spec is the one recorded
  if tuple(env_spec.observation_shape) != tuple(spec.observation_shape) or env_spec.num_actions < spec.num_actions:
    raise ConfigError(
      f"dataset {dataset} (observations {tuple(spec.observation_shape)}, {spec.num_actions} "
      f"actions) does not fit task {config.task!r} (observations "
      f"{tuple(env_spec.observation_shape)}, {env_spec.num_actions} actions): pass the --task "
      f"the dataset was recorded in"
    )
  spec = spec._replace(
    num_actions=env_spec.num_actions,  # float actions: the task's bounds
    action_minimum=env_spec.action_minimum or spec.action_minimum,
    action_maximum=env_spec.action_maximum or spec.action_maximum,
  )
  if spec.continuous:  # float action vectors: the head's float-action form (docs/control.md)
    agent = for_float_actions(agent)

  if batches == "sequences":
    agent = recurrent.configure(agent, spec, config.agent_overrides)
  made = restore_lib.program(agent, spec, k)
  learner = made.learner
  env_key = (
    task_key(config.task, config.task_kwargs) if config.environment_factory is None else ("factory", id(env_factory))
  )
  actor = None
  if env_factory is not None:
    actor = evaluation_actor(
      made.builder, made.policy, env_key, env_factory, backend=config.eval_backend, task=config.task
    )
  else:
    print(
      f"rbve: {config.agent} on {config.task}: evaluation skipped ({skipped}); the run trains, "
      f"checkpoints and logs as usual",
      flush=True,
    )
  if store is not None:
    source: loop.DataSource = loop.StoreSource(store)
  else:
    source = loop.StreamSource(opener or _stream_opener(made.builder, dataset, config, k))

  workdir = config.workdir_path
  ckpt_root = workdir / restore_lib.CHECKPOINT_SUBDIR if workdir is not None else None
  record = restore_lib.make_record(config, agent, spec, dataset, k, batches=batches)
  state = None
  step = 0
  evaluations: list[dict[str, float]] = []
  resumed_from: int | None = None
  wall_before = 0.0
  if workdir is not None:
    found = checkpointing.latest_checkpoint(ckpt_root)
    if restore_lib.record_path(workdir).exists() or found is not None:
      saved = restore_lib.read_record(workdir)  # RunRecordError for a run of an older version
      restore_lib.check_same_run(saved, record, restore_lib.record_path(workdir))
    workdir.mkdir(parents=True, exist_ok=True)
    restore_lib.write_record(workdir, record)
    if found is not None:
      restored = restore_lib.restore_agent(found, updates_per_call=k)
      state = restored.state
      step = int(restored.runner_state["step"])
      evaluations = list(restored.runner_state.get("evaluations", []))
      wall_before = float(restored.runner_state.get("wall_time_s", 0.0))
      resumed_from = step
      if step > config.num_steps:
        raise ConfigError(
          f"{found} is at step {step}, beyond num_steps={config.num_steps}: raise num_steps or use a new workdir"
        )
      if int(np.asarray(state.step)) != step:
        raise ConfigError(
          f"{found}: learner state step {int(np.asarray(state.step))} != runner "
          f"step {step}; the checkpoint is inconsistent, delete it"
        )
      if not source.restore_state(found / STREAM_STATE) and config.streaming and step > 0:
        warnings.warn(
          f"{found} has no saved stream position: the stream restarts from its "
          "beginning (the resumed run will not match an uninterrupted one)",
          stacklevel=2,
        )

  if state is None:
    state = learner.init(jax.random.PRNGKey(config.seed))

  logger = None
  if workdir is not None:
    logger = ExperimentLogger(workdir / "logs", tensorboard=config.tensorboard)
    # Rows written after the restored checkpoint are rewritten identically by this run.
    logger.truncate(step if resumed_from is not None else -1, CSV_LABELS)

  bar = ProgressBar(config.num_steps, initial=step, enabled=config.progress, desc=config.agent)
  if evaluations:
    bar.update(0, eval=evaluations[-1]["mean_return"])

  has_values = restore_lib.has_values(made.builder)
  timer = {"t": time.perf_counter(), "step": step}  # the last timing row: its time and step

  def evaluate(at: int, state: Any) -> None:
    record(
      evaluation_row(
        actor,
        learner.policy_params(state),
        at,
        seed=config.seed,
        episodes=config.eval_episodes,
        envs=config.eval_envs,
        has_values=has_values,
      )
    )

  def record(row: dict[str, Any]) -> None:
    at = row["step"]
    evaluations.append(row)
    if logger is not None:
      logger.write("eval", row)
    bar.update(0, eval=row["mean_return"], overest=row["overestimation_error"])
    if config.print_evaluations:
      line = (
        f"[{config.agent}] step {at}: return {row['mean_return']:.3f}, over-estimation "
        f"{row['overestimation_error']:.4g}, value error {row['value_error']:.4g}"
      )
      if config.progress:
        bar.write(line)
      else:
        print(line, flush=True)

  def save(at: int, state: Any) -> None:
    if ckpt_root is None:
      return
    runner_state = {
      "step": int(at),
      "evaluations": evaluations,
      "wall_time_s": wall_before + time.perf_counter() - t_start,
      "csv_rows": ({label: logger.csv(label).num_rows for label in CSV_LABELS} if logger is not None else {}),
    }

    def extra(directory: Path) -> None:  # the stream's position: a resumed run reads the same batches
      source.save_state(directory / STREAM_STATE)

    checkpointing.save(
      ckpt_root,
      at,
      {"learner": state},
      runner_state,
      keep=config.keep_checkpoints,
      extra=extra if isinstance(source, loop.StreamSource) and source.can_save else None,
    )

  def log(at: int, metrics: Mapping[str, Any]) -> None:
    if logger is not None:
      logger.write("train", _metrics_row(at, metrics))
      elapsed = time.perf_counter() - timer["t"]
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

  if actor is not None and step == 0 and config.eval_at_start and not any(e["step"] == 0 for e in evaluations):
    evaluate(0, state)
    save(0, state)

  cadence = loop.Cadence(
    num_steps=config.num_steps,
    updates_per_call=k,
    log_every=config.log_interval,
    eval_every=config.eval_every,
    checkpoint_every=config.checkpoint_interval,
  )
  update_and_evaluate = None
  if actor is not None and config.eval_backend == "jax-fused":
    fused = fused_program(learner, actor)
    lockstep = {} if config.eval_envs == 1 else {"num_envs": config.eval_envs}

    def update_and_evaluate(at: int, state: Any) -> tuple[Any, dict[str, Any]]:
      seed = evaluation_seed(config.seed, at)
      state, metrics, result = fused(state, store, config.eval_episodes, seed=seed, **lockstep)
      record(result_row(result, at, has_values=has_values))
      return state, metrics

  hooks = loop.Hooks(
    log=log,
    evaluate=evaluate if actor is not None else None,
    checkpoint=save,
    after_call=(count, *callbacks),
    update_and_evaluate=update_and_evaluate,
  )
  timer["t"] = time.perf_counter()
  try:
    end = loop.train(learner, source, state, step=step, cadence=cadence, hooks=hooks, stop_after=stop_after)
  finally:
    bar.close()
    if logger is not None:
      logger.close()
  state, step = end.state, end.step

  completed = step >= config.num_steps and not end.paused
  result = ExperimentResult(
    config=config,
    final_step=step,
    evaluations=tuple(evaluations),
    final_score=final_score(evaluations, config.num_steps, config.score_window),
    final_overestimation=final_score(evaluations, config.num_steps, config.score_window, key="overestimation_error"),
    wall_time_s=wall_before + time.perf_counter() - t_start,
    updates_per_call=k,
    completed=completed,
    resumed_from=resumed_from,
    dataset=dataset,
    state=state,
    policy_params=learner.policy_params(state),
  )
  if workdir is not None and completed:
    rbve_io.atomic_write_json(workdir / RESULT_FILE, result.summary())
  return result
