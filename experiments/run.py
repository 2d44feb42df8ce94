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

Files under `workdir`: checkpoints/ckpt_<step>/ (see checkpointing.py),
logs/{train,eval,timing}.csv, logs/tensorboard/ (events), experiment.json (the final summary,
written when the run completes).
"""

from __future__ import annotations

import collections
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

from rbve.errors import ConfigError
from rbve.experiments import checkpointing
from rbve import environments
from rbve.experiments.config import ExperimentConfig
from rbve.experiments.logging import ExperimentLogger, ProgressBar

EVAL_STREAM = 1  # np.random.SeedSequence([seed, step, EVAL_STREAM]) seeds evaluation `step`
CSV_LABELS = ("train", "eval", "timing")
RESULT_FILE = "experiment.json"
# Config fields a resumed run must share with the run that wrote the checkpoint.
_RESUME_FIELDS = ("agent", "agent_overrides", "dataset", "loader", "load_kwargs", "task", "seed",
                  "eval_every", "eval_episodes", "eval_envs", "eval_at_start", "updates_per_call",
                  "streaming", "shuffle_buffer")
_RESUME_DEFAULTS = {"loader": "rlds", "eval_envs": 1}  # fields added later: what a checkpoint without them meant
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
        "agent": self.config.agent, "agent_overrides": dict(self.config.agent_overrides),
        "task": self.config.task, "seed": self.config.seed,
        "dataset": self.dataset, "num_steps": self.config.num_steps, "final_step": self.final_step,
        "final_score": self.final_score, "final_overestimation": self.final_overestimation,
        "score_window": self.config.score_window, "updates_per_call": self.updates_per_call,
        "wall_time_s": self.wall_time_s, "completed": self.completed,
        "resumed_from": self.resumed_from, "evaluations": list(self.evaluations),
    }


def evaluation_seed(seed: int, step: int) -> int:
  """The seed of the evaluation at learner step `step` of a run seeded `seed`."""
  return int(np.random.SeedSequence([int(seed), int(step), EVAL_STREAM]).generate_state(1)[0] >> 1)


def final_score(evaluations: Sequence[Mapping[str, float]], num_steps: int, window: float,
                key: str = "mean_return") -> float:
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


def _fingerprint(config: ExperimentConfig, dataset: str, k: int) -> dict[str, Any]:
  values = {
      "agent": config.agent, "agent_overrides": dict(config.agent_overrides), "dataset": dataset,
      "loader": config.loader, "load_kwargs": dict(config.load_kwargs), "task": config.task, "seed": config.seed,
      "eval_every": config.eval_every, "eval_episodes": config.eval_episodes,
      "eval_envs": config.eval_envs,
      "eval_at_start": config.eval_at_start, "updates_per_call": k, "streaming": config.streaming,
      "shuffle_buffer": config.shuffle_buffer if config.streaming else None,  # the stream's state
  }
  return json.loads(json.dumps(values, sort_keys=True, default=repr))


def _check_resume(saved: Mapping[str, Any], current: Mapping[str, Any], path: Path) -> None:
  def value(values: Mapping[str, Any], f: str) -> Any:
    return values.get(f, _RESUME_DEFAULTS.get(f))

  diffs = [f"{f}: checkpoint {value(saved, f)!r}, now {value(current, f)!r}" for f in _RESUME_FIELDS
           if value(saved, f) != value(current, f)]
  if diffs:
    raise ConfigError(f"{path} was written by a run with a different configuration "
                      f"({'; '.join(diffs)}): rerun with the same settings to resume, or use a new "
                      f"--workdir")


def _atomic_write_json(path: Path, data: Any) -> None:
  tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
  with open(tmp, "w") as f:
    json.dump(data, f, indent=1, sort_keys=True, default=float)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)


_STORE_CACHE: dict[tuple, Any] = {}
_STORE_CACHE_MAX_BYTES = 256 * 2**20


def _streaming_spec(builder: Any, dataset: str, config: ExperimentConfig, env_spec: Any) -> Any:
  """The observation spec of a streamed dataset, from its features (nothing is read: the stream
  itself opens at the first update), and the environment's action count."""
  from rbve.agents import builders
  from rbve.datasets import loaders

  spec = loaders.get(config.loader).spec(dataset, **builder.load_kwargs(**config.load_kwargs))
  return builders.EnvironmentSpec(tuple(spec.shape), np.dtype(spec.dtype), env_spec.num_actions)


def _open_stream(builder: Any, dataset: str, config: ExperimentConfig, k: int,
                 checkpoint: Path | None = None, step: int = 0):
  """Batches stacked [K, B, ...] from the streaming iterator, seeded by the run's seed (or by
  load_kwargs' seed, which then picks the episode subset as it does for a store); from a
  checkpoint's saved position when `checkpoint` holds one (a resumed run then reads exactly the
  batches the uninterrupted run would have), else from the start of the stream."""
  kwargs = {"seed": config.seed, **dict(config.load_kwargs)}
  stream = builder.make_dataset_iterator(dataset, streaming=True, updates_per_call=k,
                                         loader=config.loader, shuffle_buffer=config.shuffle_buffer,
                                         **kwargs)
  if checkpoint is not None:
    saved = checkpoint / STREAM_STATE
    if saved.is_dir():
      stream.restore_state(saved)
    elif step > 0:
      warnings.warn(f"{checkpoint} has no saved stream position: the stream restarts from its "
                    "beginning (the resumed run will not match an uninterrupted one)", stacklevel=2)
  return stream


def _load_store(builder: Any, dataset: str, load_kwargs: Mapping[str, Any], loader: str) -> Any:
  """The DeviceStore of (dataset, loader, load kwargs). The latest two small stores (< 256 MiB) are
  cached in-process, so the demo's agents and repeated runs read a bsuite dataset once."""
  kwargs = builder.load_kwargs(**load_kwargs)
  key = (os.path.abspath(dataset) if os.path.exists(dataset) else dataset, loader,
         json.dumps(kwargs, sort_keys=True, default=repr))
  if key in _STORE_CACHE:
    return _STORE_CACHE[key]
  store = builder.make_dataset_iterator(dataset, loader=loader, **load_kwargs)
  nbytes = sum(int(getattr(x, "nbytes", 0)) for x in jax.tree_util.tree_leaves(store))
  if nbytes < _STORE_CACHE_MAX_BYTES:
    while len(_STORE_CACHE) >= 2:
      _STORE_CACHE.pop(next(iter(_STORE_CACHE)))
    _STORE_CACHE[key] = store
  return store


_PROGRAMS: "collections.OrderedDict[tuple, tuple[Any, Any]]" = collections.OrderedDict()
_MAX_PROGRAMS = 8


def _agent_program(builder: Any, spec: Any, k: int, env_key: Any,
                   env_factory: Any) -> tuple[Any, Any]:
  """(learner, evaluator actor) for (agent config, data spec, K, environment), reused in-process.

  Learners and actors are stateless apart from their jit caches, so runs of the same agent in one
  process (seeds of a sweep, a resumed run, tests) compile the update and the policy once.
  """
  key = (builder.config, tuple(spec), int(k), env_key)
  if key in _PROGRAMS:
    _PROGRAMS.move_to_end(key)
    return _PROGRAMS[key]
  networks = builder.make_networks(spec)
  learner = builder.make_learner(networks, spec, updates_per_call=k)
  policy = builder.make_policy(networks, evaluation=True)
  actor = builder.make_actor(policy, env_factory)
  _PROGRAMS[key] = (learner, actor)
  while len(_PROGRAMS) > _MAX_PROGRAMS:
    _PROGRAMS.popitem(last=False)
  return learner, actor


def _metrics_row(step: int, metrics: Mapping[str, Any]) -> dict[str, Any]:
  row: dict[str, Any] = {"step": int(step)}
  for k in sorted(metrics):
    row[k] = float(np.asarray(metrics[k]))
  return row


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
  # rbve.agents before anything that loads TensorFlow (rlax -> distrax -> tfp breaks otherwise).
  from rbve.agents import builders
  from rbve.agents.actors import EvaluatorActor
  from rbve.agents.learning import default_updates_per_call

  t_start = time.perf_counter()
  config.validate()
  atari = config.task.startswith(environments.ATARI_PREFIX)  # table 5's settings as the base
  builder = builders.builder_for(config.agent, atari=atari, **dict(config.agent_overrides))
  agent = builder.config
  k = choose_updates_per_call(config, agent.updates_per_call,
                              default_updates_per_call(agent.network))
  for name in ("n_step", "discount", "frame_stack"):
    if name in config.load_kwargs and config.load_kwargs[name] != getattr(agent, name):
      raise ConfigError(f"load_kwargs[{name!r}]={config.load_kwargs[name]!r} differs from the "
                        f"agent's {name}={getattr(agent, name)!r}: set it once, as an agent "
                        f"override (agent_overrides / --set {name}=...)")
  dataset = _resolve_dataset(config)
  env_factory = config.environment_factory or environments.environment_factory(config.task)
  env_spec = builders.EnvironmentSpec.from_environment(env_factory(0))
  if config.streaming:
    store = None
    spec = _streaming_spec(builder, dataset, config, env_spec)
  else:
    store = _load_store(builder, dataset, config.load_kwargs, config.loader)
    spec = builders.EnvironmentSpec.from_store(store)
  if (tuple(env_spec.observation_shape) != tuple(spec.observation_shape)
      or env_spec.num_actions < spec.num_actions):
    raise ConfigError(
        f"dataset {dataset} (observations {tuple(spec.observation_shape)}, {spec.num_actions} "
        f"actions) does not fit task {config.task!r} (observations "
        f"{tuple(env_spec.observation_shape)}, {env_spec.num_actions} actions): pass the --task "
        f"the dataset was recorded in")
  spec = spec._replace(num_actions=env_spec.num_actions)

  env_key = config.task if config.environment_factory is None else ("factory", id(env_factory))
  learner, actor = _agent_program(builder, spec, k, env_key, env_factory)
  assert isinstance(actor, EvaluatorActor)

  workdir = config.workdir_path
  ckpt_root = workdir / "checkpoints" if workdir is not None else None
  fingerprint = _fingerprint(config, dataset, k)
  init_key = jax.random.PRNGKey(config.seed)
  state = None
  step = 0
  evaluations: list[dict[str, float]] = []
  resumed_from: int | None = None
  resumed_checkpoint: Path | None = None
  wall_before = 0.0
  if ckpt_root is not None:
    found = checkpointing.latest_checkpoint(ckpt_root)
    if found is not None:
      template = jax.eval_shape(learner.init_pure, init_key)  # structure only: nothing to compile
      restored = checkpointing.restore(found, like={"learner": template})
      _check_resume(restored.state.get("config", {}), fingerprint, found)
      state = restored.tree["learner"]
      step = int(restored.state["step"])
      evaluations = list(restored.state.get("evaluations", []))
      wall_before = float(restored.state.get("wall_time_s", 0.0))
      resumed_from = step
      resumed_checkpoint = found
      if step > config.num_steps:
        raise ConfigError(f"{found} is at step {step}, beyond num_steps={config.num_steps}: raise "
                          f"num_steps or use a new workdir")
      if int(np.asarray(state.step)) != step:
        raise ConfigError(f"{found}: learner state step {int(np.asarray(state.step))} != runner "
                          f"step {step}; the checkpoint is inconsistent, delete it")

  if state is None:
    state = learner.init(init_key)

  logger = None
  if workdir is not None:
    logger = ExperimentLogger(workdir / "logs", tensorboard=config.tensorboard)
    # Rows written after the restored checkpoint are rewritten identically by this run.
    logger.truncate(step if resumed_from is not None else -1, CSV_LABELS)

  stream = None  # opened at the first update (a finished run never reads its dataset)
  bar = ProgressBar(config.num_steps, initial=step, enabled=config.progress, desc=config.agent)
  if evaluations:
    bar.update(0, eval=evaluations[-1]["mean_return"])

  has_values = agent.head != "bc"

  def evaluate(at: int) -> None:
    result = actor.run_episodes(learner.policy_params(state), config.eval_episodes,
                                seed=evaluation_seed(config.seed, at), num_envs=config.eval_envs)
    row = {"step": int(at), **result.summary()}
    if not has_values:  # BC's policy reports logits, not action values: no value errors
      row.update(overestimation_error=float("nan"), value_error=float("nan"),
                 squared_value_error=float("nan"))
    evaluations.append(row)
    if logger is not None:
      logger.write("eval", row)
    bar.update(0, eval=row["mean_return"], overest=row["overestimation_error"])
    if config.print_evaluations:
      line = (f"[{config.agent}] step {at}: return {row['mean_return']:.3f}, over-estimation "
              f"{row['overestimation_error']:.4g}, value error {row['value_error']:.4g}")
      if config.progress:
        bar.write(line)
      else:
        print(line, flush=True)

  def save(at: int) -> None:
    if ckpt_root is None:
      return
    runner_state = {
        "step": int(at), "evaluations": evaluations, "config": fingerprint,
        "wall_time_s": wall_before + time.perf_counter() - t_start,
        "csv_rows": ({label: logger.csv(label).num_rows for label in CSV_LABELS}
                     if logger is not None else {}),
    }
    extra = None
    if stream is not None:  # the stream's position, so that a resumed run reads the same batches
      def extra(directory: Path) -> None:
        stream.save_state(directory / STREAM_STATE)
    checkpointing.save(ckpt_root, at, {"learner": state}, runner_state,
                       keep=config.keep_checkpoints, extra=extra)

  if step == 0 and config.eval_at_start and not any(e["step"] == 0 for e in evaluations):
    evaluate(0)
    save(0)

  t_train, steps_timed = time.perf_counter(), 0
  stopped = False
  try:
    while step < config.num_steps:
      if stop_after is not None and step >= stop_after:
        stopped = True
        break
      if store is None:
        if stream is None:
          stream = _open_stream(builder, dataset, config, k, resumed_checkpoint, step)
        state, metrics = learner.update_batches(state, next(stream))
      else:
        state, metrics = learner.update(state, store)
      step += k
      steps_timed += k
      final = step == config.num_steps
      if step % config.log_interval == 0 or final:
        if logger is not None:
          logger.write("train", _metrics_row(step, metrics))
          elapsed = time.perf_counter() - t_train
          logger.write("timing", {"step": step, "updates_per_s": steps_timed / max(elapsed, 1e-9),
                                  "wall_time_s": wall_before + time.perf_counter() - t_start})
        t_train, steps_timed = time.perf_counter(), 0
      if (config.eval_every and step % config.eval_every == 0) or final:
        evaluate(step)
      if step % config.checkpoint_interval == 0 or final or (
          stop_after is not None and step >= stop_after):
        save(step)
      bar.update(k)
      for callback in callbacks:
        callback(step, state)
  finally:
    bar.close()
    if logger is not None:
      logger.close()

  completed = step >= config.num_steps and not stopped
  result = ExperimentResult(
      config=config, final_step=step, evaluations=tuple(evaluations),
      final_score=final_score(evaluations, config.num_steps, config.score_window),
      final_overestimation=final_score(evaluations, config.num_steps, config.score_window,
                                       key="overestimation_error"),
      wall_time_s=wall_before + time.perf_counter() - t_start, updates_per_call=k,
      completed=completed, resumed_from=resumed_from, dataset=dataset, state=state,
      policy_params=learner.policy_params(state))
  if workdir is not None and completed:
    _atomic_write_json(workdir / RESULT_FILE, result.summary())
  return result
