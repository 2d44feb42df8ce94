"""Whole grids in one program: the runs of a sweep that share agent, task, network and data shape
(seeds x learning rates x regularisation coefficients, datasets padded to a common size) train and
evaluate as one vmapped program.

  result = run_grid(configs, workdir=GRID_DIR)   # ExperimentConfigs; result.runs in input order

The configs may differ only in seed, dataset, workdir, agent_overrides' learning_rate and the
coefficient fields of the agent's loss terms (ranking_coef, cql_coef, bc_coef); `grid_groups`
splits a list of configs into such groups. One Learner traces those hyperparameters
(`Learner(..., traced=...)`: the learning rate through optax.inject_hyperparams, the coefficients as
traced term weights), every run's state is `learner.with_hyperparams(learner.init(PRNGKey(seed)),
its values)`, and the states train stacked (`update_seeds` on a `stack_stores` store; each run
samples its own dataset exactly as run_experiment does). Evaluation: with eval_backend 'jax' one
compiled call plays every run's episodes (rbve.agents.ingraph_eval.evaluate vmapped over the runs'
params, each run with its evaluator's keys and bsuite initial states); with 'python' each run's
parameters go to its evaluator actor. Rows go to every run's <workdir>/logs/{train,eval}.csv.

The numbers equal the same runs done one by one (run_experiment) within float rounding: the grid
batches the runs' matrix products (tests/launch/test_grid.py states the tolerance). Checkpointing: with
`workdir`, the stacked state is checkpointed every checkpoint_every updates (and at the end) with
rbve.experiments.checkpointing, with the evaluations so far; grid.json records the runs, and a grid
started again with the same configs resumes from its newest checkpoint exactly (a different grid in
the same workdir is refused). See docs/decisions/0110-whole-grid-programs.md.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence

import jax
import numpy as np

from rbve import caching, errors
from rbve import io as rbve_io
from rbve.agents import actors, ingraph_eval
from rbve.agents.builders import EnvironmentSpec
from rbve.agents.learning import Learner, default_updates_per_call
from rbve.environments import jax_bsuite
from rbve.experiments import checkpointing, loop, restore
from rbve.experiments import run as run_lib
from rbve.experiments.config import IN_GRAPH_BACKENDS
from rbve.experiments.logging import CsvLogger
from rbve.launch import local

# AgentConfig fields a grid may vary besides seed and dataset (traced in the one program).
GRID_FIELDS: tuple[str, ...] = ("learning_rate", "ranking_coef", "cql_coef", "bc_coef")
GRID_RECORD = "grid.json"
CHECKPOINTS = "checkpoints"


def grid_key(config: Any) -> tuple:
  """What the runs of one grid share: every field but seed, dataset, workdir and GRID_FIELDS."""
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


def grid_groups(configs: Sequence[Any]) -> list[list[int]]:
  """Indices of configs that can train as one grid program, each group in input order."""
  groups: dict[tuple, list[int]] = {}
  for i, c in enumerate(configs):
    groups.setdefault(grid_key(c), []).append(i)
  return list(groups.values())


def _config_id(c: Any) -> dict[str, Any]:
  return restore.jsonable(
    {
      "agent": c.agent,
      "seed": c.seed,
      "dataset": str(c.dataset),
      "workdir": None if c.workdir is None else str(c.workdir),
      "agent_overrides": dict(c.agent_overrides),
      "num_steps": c.num_steps,
    }
  )


_CACHE = caching.Memo(8)


def _cached(kind: str, owners: tuple, key: tuple, make: Callable[[], Any]) -> Any:
  """In-process reuse of grid learners and evaluators (their jit caches: a resumed grid or the
  next grid of one shape compiles nothing); the latest few are kept, shared by concurrent grids.
  The key holds the ids of `owners` (networks, policies), valid only while those very objects live."""
  held = _CACHE.get(
    (kind, *map(id, owners), *key),
    lambda: (owners, make()),
    valid=lambda h: all(a is b for a, b in zip(h[0], owners)),
  )
  return held[1]


def grid_learner(made: Any, agent: Any, k: int, traced: tuple) -> Learner:
  """The Learner of a grid: the program's networks and loss, `traced` held in the state."""
  return _cached(
    "learner",
    (made.networks,),
    (agent, k, traced),
    lambda: Learner(made.networks, agent, loss=made.builder.head.make_loss(agent), updates_per_call=k, traced=traced),
  )


def _grid_episodes(policy: Any, task: str, discount: float, episodes: int, envs: int):
  """(play, inputs): play(stacked params [R], key_seeds [R], initial [R, ...]) vmaps one in-graph
  evaluation over the runs (traceable); inputs(evaluation seeds) gives its key seeds and initial states
  (run r as InGraphEvaluator.run_episodes(params_r, episodes, seed=seeds[r], num_envs=envs))."""
  env = jax_bsuite.make_environment(task)

  def one(params, key_seed, initial):
    return ingraph_eval.evaluate(
      policy, params, jax.random.PRNGKey(key_seed), env=env, discount=discount, initial_states=initial
    )

  def inputs(seeds: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    key_seeds = np.asarray([actors.episode_seed(s, 0) for s in seeds], np.int32)
    initial = np.stack([ingraph_eval.evaluator_initial_states(task, s, episodes, envs) for s in seeds])
    return key_seeds, initial

  return jax.vmap(one), inputs


def _results(out: Any, discount: float) -> list[actors.EvalResult]:
  out = jax.device_get(out)
  count = int(np.shape(out.episode_returns)[0])
  return [ingraph_eval.to_eval_result(jax.tree.map(lambda x, r=r: x[r], out), discount) for r in range(count)]


def grid_evaluate_fn(
  policy: Any, task: str, discount: float, episodes: int, envs: int
) -> Callable[[Any, Sequence[int]], list[actors.EvalResult]]:
  """evaluate(stacked policy params [R], evaluation seeds [R]) -> R EvalResults, one compiled call:
  run r plays InGraphEvaluator.run_episodes(params_r, episodes, seed=seeds[r], num_envs=envs)."""
  play, inputs = _grid_episodes(policy, task, discount, episodes, envs)
  run = jax.jit(play)

  def evaluate(params: Any, seeds: Sequence[int]) -> list[actors.EvalResult]:
    return _results(run(params, *inputs(seeds)), discount)

  return evaluate


def grid_update_and_evaluate_fn(
  learner: Learner, policy: Any, task: str, discount: float, episodes: int, envs: int
) -> Callable[[Any, Any, Sequence[int]], tuple[Any, dict[str, np.ndarray], list[actors.EvalResult]]]:
  """fused(states [R], stacked store, evaluation seeds [R]) -> (states', metrics, R EvalResults): the K
  updates of every run (learner.update_seeds with stacked_store=True) and grid_evaluate_fn's evaluation
  of the updated policies, in one compiled call (eval_backend 'jax-fused')."""
  play, inputs = _grid_episodes(policy, task, discount, episodes, envs)

  def run(states, store, key_seeds, initial):
    new_states, means, first_bad = jax.vmap(learner.update_pure)(states, store)
    return new_states, means, first_bad, play(learner.policy_params(new_states), key_seeds, initial)

  run = jax.jit(run)

  def fused(states: Any, store: Any, seeds: Sequence[int]):
    new_states, means, first_bad, out = run(states, store, *inputs(seeds))
    return new_states, learner.host_metrics(states, means, first_bad, seeds=True), _results(out, discount)

  return fused


class GridResult(NamedTuple):
  """What a grid program produced: per run a SeedResult (input order), the stacked final learner
  states [R, ...], the step reached and whether stop_after paused it."""

  runs: list
  states: Any
  step: int
  paused: bool
  traced: tuple


def run_grid(configs: Sequence[Any], *, workdir: str | Path | None = None, stop_after: int | None = None) -> GridResult:
  """Trains and evaluates `configs` (one grid: see grid_groups) as one vmapped program; with
  `workdir` checkpointed there and resumed from it; stop_after pauses (checkpointed) as
  run_experiment's does."""
  if not configs:
    return []
  if len({grid_key(c) for c in configs}) != 1:
    raise errors.ConfigError(
      "run_grid: the configs differ in more than seed, dataset, workdir and "
      f"the grid fields {', '.join(GRID_FIELDS)}; split them with grid_groups"
    )
  t0 = time.perf_counter()
  c0 = configs[0]
  for c in configs:
    c.validate()
  agents = [run_lib.resolve_agent(c) for c in configs]
  base = agents[0]
  varied = sorted(k for k in dict(c0.agent_overrides) if k in GRID_FIELDS)
  traced = tuple(["learning_rate"] + [k for k in varied if k != "learning_rate"])
  for a, c in zip(agents, configs):
    if dataclasses.replace(a, **{k: getattr(base, k) for k in traced}) != base:
      raise errors.ConfigError(
        f"run_grid: run {_config_id(c)} resolves to an agent that differs from the first run's beyond {list(traced)}"
      )
  for n in traced[1:]:
    zero = [c.seed for a, c in zip(agents, configs) if not getattr(a, n) > 0]
    if zero:
      raise errors.ConfigError(
        f"run_grid: {n} = 0 leaves its term out of the loss, so it cannot be "
        f"traced in a grid (runs of seeds {zero}): train those runs alone "
        f"(without --fuse), or give {n} a positive value"
      )
  builder = restore.builder_of(base)
  k = run_lib.choose_updates_per_call(c0, base.updates_per_call, default_updates_per_call(base.network))
  sources = [str(c.dataset if c.dataset is not None else c.dataset_factory()) for c in configs]
  loaded: dict[str, Any] = {}  # a dataset the grid's runs share is loaded once
  stores = []
  for src, c in zip(sources, configs):
    key = json.dumps([src, c.loader, dict(c.load_kwargs)], sort_keys=True, default=repr)
    if key not in loaded:  # run_experiment's in-process store cache, as a run alone reads it
      loaded[key] = run_lib.cached_store(builder, src, c.load_kwargs, c.loader)
    stores.append(loaded[key])
  env_factory = run_lib.environments.environment_factory(c0.task, **dict(c0.task_kwargs))
  spec = EnvironmentSpec.from_store(stores[0])
  spec = spec._replace(num_actions=EnvironmentSpec.from_environment(env_factory(0)).num_actions)
  made = restore.program(base, spec, k)
  learner = grid_learner(made, base, k, traced)
  has_values = restore.has_values(made.builder)

  def initial_state(c: Any, a: Any) -> Any:
    state = learner.init(jax.random.PRNGKey(c.seed))
    return learner.with_hyperparams(state, {n: float(getattr(a, n)) for n in traced})

  states = local.stack_trees([initial_state(c, a) for c, a in zip(configs, agents)])
  step = 0
  evaluations: list[list[dict[str, float]]] = [[] for _ in configs]
  ckpt_root = None
  if workdir is not None:
    workdir = Path(workdir)
    ckpt_root = workdir / CHECKPOINTS
    record = {
      "format": "rbve.grid",
      "version": 1,
      "traced": list(traced),
      "updates_per_call": k,
      "runs": [_config_id(c) for c in configs],
    }
    path = workdir / GRID_RECORD
    if path.exists():
      saved = json.loads(path.read_text())
      if saved != record:
        raise errors.ConfigError(
          f"{path} records another grid (runs, traced fields or K differ): "
          f"run the same configs to resume, or use a new grid workdir"
        )
    workdir.mkdir(parents=True, exist_ok=True)
    rbve_io.atomic_write_json(path, record)
    found = checkpointing.latest_checkpoint(ckpt_root)
    if found is not None:
      restored = checkpointing.restore(found, like={"grid": jax.eval_shape(lambda: states)})
      states = restored.tree["grid"]
      step = int(restored.state["step"])
      evaluations = [list(e) for e in restored.state["evaluations"]]

  loggers = []
  for c in configs:
    if c.workdir is None:
      loggers.append(None)
      continue
    logs = Path(c.workdir) / "logs"
    pair = (CsvLogger(logs / "train.csv"), CsvLogger(logs / "eval.csv"))
    for lg in pair:
      lg.truncate(step if step else -1)
    loggers.append(pair)

  if c0.eval_backend in IN_GRAPH_BACKENDS:
    play = _cached(
      "eval",
      (made.policy,),
      (c0.task, base.discount, c0.eval_episodes, c0.eval_envs),
      lambda: grid_evaluate_fn(made.policy, c0.task, base.discount, c0.eval_episodes, c0.eval_envs),
    )
  else:
    env_key = run_lib.task_key(c0.task, c0.task_kwargs)
    actor = run_lib.evaluation_actor(made.builder, made.policy, env_key, env_factory)
    lockstep = {} if c0.eval_envs == 1 else {"num_envs": c0.eval_envs}

    def play(params: Any, seeds: Sequence[int]) -> list[actors.EvalResult]:
      return [
        actor.run_episodes(jax.tree.map(lambda x, i=i: x[i], params), c0.eval_episodes, seed=s, **lockstep)
        for i, s in enumerate(seeds)
      ]

  def log(at: int, metrics: dict[str, Any]) -> None:
    for i, lg in enumerate(loggers):
      if lg is not None:
        lg[0].write({"step": at, **{m: float(np.asarray(v)[i]) for m, v in sorted(metrics.items())}})

  def record(at: int, results: Sequence[actors.EvalResult]) -> None:
    for i, result in enumerate(results):
      row = {"step": int(at), **result.summary()}
      if not has_values:
        row.update(overestimation_error=float("nan"), value_error=float("nan"), squared_value_error=float("nan"))
      evaluations[i].append(row)
      if loggers[i] is not None:
        loggers[i][1].write(row)

  def evaluate(at: int, states: Any) -> None:
    record(at, play(learner.policy_params(states), [run_lib.evaluation_seed(c.seed, at) for c in configs]))

  store = local.stack_stores(stores)
  update_and_evaluate = None
  if c0.eval_backend == "jax-fused":  # the K updates before an evaluation and it in one compiled call
    fused = _cached(
      "fused",
      (learner, made.policy),
      (c0.task, base.discount, c0.eval_episodes, c0.eval_envs),
      lambda: grid_update_and_evaluate_fn(learner, made.policy, c0.task, base.discount, c0.eval_episodes, c0.eval_envs),
    )

    def update_and_evaluate(at: int, states: Any) -> tuple[Any, dict[str, Any]]:
      states, metrics, results = fused(states, store, [run_lib.evaluation_seed(c.seed, at) for c in configs])
      record(at, results)
      return states, metrics

  def save(at: int, states: Any) -> None:
    if ckpt_root is not None:
      checkpointing.save(
        ckpt_root, at, {"grid": states}, {"step": int(at), "evaluations": evaluations}, keep=c0.keep_checkpoints
      )

  if step == 0 and c0.eval_at_start and not any(evaluations):
    evaluate(0, states)
    save(0, states)
  cadence = loop.Cadence(
    num_steps=c0.num_steps,
    updates_per_call=k,
    log_every=c0.log_interval,
    eval_every=c0.eval_every,
    checkpoint_every=c0.checkpoint_interval,
  )
  end = loop.train(
    learner,
    loop.SeedStoresSource(store),
    states,
    step=step,
    cadence=cadence,
    hooks=loop.Hooks(log=log, evaluate=evaluate, checkpoint=save, update_and_evaluate=update_and_evaluate),
    stop_after=stop_after,
  )
  wall = time.perf_counter() - t0
  runs = [
    local.SeedResult(
      config=c,
      evaluations=tuple(ev),
      final_score=run_lib.final_score(ev, c.num_steps, c.score_window),
      final_overestimation=run_lib.final_score(ev, c.num_steps, c.score_window, key="overestimation_error"),
      wall_time_s=wall,
      updates_per_call=k,
    )
    for c, ev in zip(configs, evaluations)
  ]
  return GridResult(runs, end.state, end.step, end.paused, traced)
