"""The evaluator process of appendix D.1.1: it polls a learner's checkpoint directory and evaluates
every new checkpoint exactly once, in the noise-free environment, writing its own CSV.

  rbve evaluator --workdir DIR [--poll-interval S] [--timeout S] [--final-step N]

The learner (run_experiment with a workdir) writes atomic checkpoints `DIR/checkpoints/ckpt_<step>/`
(rbve.experiments.checkpointing); only directories with the COMPLETE marker are listed, so a
checkpoint being written (its temp directory, or a step directory without the marker) is never read:
it is picked up on a later poll once complete. Steps already in the evaluator's CSV are not
evaluated again, so a restarted evaluator continues where it stopped. The evaluator stops when the
learner's done marker (`DIR/LEARNER_DONE`) appears and every checkpoint then present is evaluated,
when `--final-step` is evaluated, or on `--timeout`.

`run_learner_and_evaluator(config)` starts both as separate processes for one ExperimentConfig.
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing as mp
import os
import re
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from rbve import errors

EVAL_CSV = "evaluator/eval.csv"
LEARNER_DONE = "LEARNER_DONE"
CHECKPOINT_SUBDIR = "checkpoints"
_STEP = re.compile(r"^ckpt_(\d+)$")

ListFn = Callable[[Path], Sequence[Path]]
EvaluateFn = Callable[[Path, int], dict[str, Any]]


def default_list_fn(root: Path) -> list[Path]:
  """Complete checkpoints under root, oldest first (rbve.experiments.checkpointing)."""
  from rbve.experiments import checkpointing
  return checkpointing.list_checkpoints(root)


def checkpoint_step(path: Path) -> int:
  m = _STEP.match(Path(path).name)
  if not m:
    raise errors.ConfigError(f"{path}: not a checkpoint directory (expected ckpt_<step>)")
  return int(m.group(1))


class Evaluator:
  """Evaluates each complete checkpoint under `checkpoint_dir` once; rows go to `csv_path`."""

  def __init__(self, checkpoint_dir: str | Path, evaluate_fn: EvaluateFn, csv_path: str | Path, *,
               list_fn: ListFn = default_list_fn, log: Callable[[str], None] | None = None):
    self.checkpoint_dir = Path(checkpoint_dir)
    self.evaluate_fn = evaluate_fn
    self.csv_path = Path(csv_path)
    self.list_fn = list_fn
    self.log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    self.evaluated: set[int] = {int(float(r["step"])) for r in self.rows()}
    self.missed: list[int] = []

  def rows(self) -> list[dict[str, str]]:
    if not self.csv_path.exists():
      return []
    with self.csv_path.open(newline="") as f:
      return list(csv.DictReader(f))

  def _append(self, row: dict[str, Any]) -> None:
    self.csv_path.parent.mkdir(parents=True, exist_ok=True)
    header: list[str] = []
    if self.csv_path.exists():
      with self.csv_path.open(newline="") as f:
        header = next(csv.reader(f), [])
    if header and set(row) <= set(header):
      with self.csv_path.open("a", newline="") as f:
        csv.DictWriter(f, header).writerow(row)
        f.flush()
      return
    old = self.rows()
    keys = header + [k for k in row if k not in header]
    tmp = self.csv_path.with_name(f".{self.csv_path.name}.tmp-{os.getpid()}")
    with tmp.open("w", newline="") as f:
      w = csv.DictWriter(f, keys, restval="")
      w.writeheader()
      w.writerows(old + [row])
    os.replace(tmp, self.csv_path)

  def poll_once(self) -> list[dict[str, Any]]:
    """Evaluates the complete checkpoints not yet evaluated, oldest first; returns their rows."""
    new_rows = []
    for path in self.list_fn(self.checkpoint_dir):
      step = checkpoint_step(path)
      if step in self.evaluated:
        continue
      t0 = time.perf_counter()
      try:
        metrics = self.evaluate_fn(Path(path), step)
      except FileNotFoundError:  # pruned by the learner between listing and reading
        self.log(f"[evaluator] checkpoint {Path(path).name} disappeared before it was read; "
                 f"skipped")
        self.evaluated.add(step)
        self.missed.append(step)
        continue
      row = {"step": step, "checkpoint": Path(path).name, **metrics,
             "eval_wall_s": round(time.perf_counter() - t0, 4),
             "evaluated_at": round(time.time(), 3)}
      self._append(row)
      self.evaluated.add(step)
      new_rows.append(row)
      shown = {k: v for k, v in metrics.items() if isinstance(v, (int, float))}
      text = " ".join(f"{k}={v:.4g}" for k, v in list(shown.items())[:4])
      self.log(f"[evaluator] step {step}: {text}")
    return new_rows

  def run(self, *, done: Callable[[], bool] = lambda: False, final_step: int | None = None,
          poll_interval: float = 1.0, timeout: float | None = None) -> list[dict[str, Any]]:
    """Polls until `done()` (then polls once more), `final_step` is evaluated, or `timeout` s."""
    start = time.monotonic()
    rows: list[dict[str, Any]] = []
    while True:
      # Read before polling: whatever was complete when done() turned true gets evaluated.
      finished = done()
      rows += self.poll_once()
      if finished or (final_step is not None and final_step in self.evaluated):
        return rows
      if timeout is not None and time.monotonic() - start > timeout:
        self.log(f"[evaluator] timeout after {timeout:.0f}s; {len(self.evaluated)} checkpoints "
                 f"evaluated")
        return rows
      time.sleep(poll_interval)


# ------------------------------------------------------------------------------------------------
# The real evaluation: restore a learner checkpoint, play the greedy policy without action noise.


def config_path(workdir: Path) -> Path:
  return Path(workdir) / "evaluator" / "config.json"


def save_eval_config(workdir: str | Path, spec: dict[str, Any]) -> Path:
  """Saves what the evaluator needs to rebuild the policy: agent, overrides, task, seed."""
  p = config_path(Path(workdir))
  p.parent.mkdir(parents=True, exist_ok=True)
  tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
  tmp.write_text(json.dumps(spec, indent=1, sort_keys=True))
  os.replace(tmp, p)
  return p


def checkpoint_evaluate_fn(spec: dict[str, Any]) -> EvaluateFn:
  """evaluate(path, step) for run_experiment's checkpoints, from a save_eval_config dict.

  Rebuilds the agent's networks, policy and evaluator actor, restores the checkpoint's learner state
  and plays `eval_episodes` episodes seeded by run.evaluation_seed(seed, step): the numbers equal
  those run_experiment's in-process evaluation at that step gives.
  """
  from rbve.agents import builders
  from rbve.experiments import checkpointing
  from rbve import environments
  from rbve.experiments import run as run_lib
  import jax

  builder = builders.builder_for(spec["agent"], **dict(spec.get("agent_overrides", {})))
  env_factory = environments.environment_factory(spec["task"])
  env_spec = builders.EnvironmentSpec.from_environment(env_factory(0))
  networks = builder.make_networks(env_spec)
  learner = builder.make_learner(networks, env_spec, updates_per_call=1)
  policy = builder.make_policy(networks, evaluation=True)
  seed = int(spec.get("seed", 0))
  actor = builder.make_actor(policy, env_factory, seed=seed)
  template = {"learner": learner.init(jax.random.PRNGKey(seed))}
  episodes = int(spec.get("eval_episodes", 10))
  num_envs = int(spec.get("eval_envs", 1))

  def evaluate(path: Path, step: int) -> dict[str, Any]:
    restored = checkpointing.restore(path, like=template)
    state = restored.tree["learner"]
    result = actor.run_episodes(learner.policy_params(state), episodes,
                                seed=run_lib.evaluation_seed(seed, step), num_envs=num_envs)
    return result.summary()

  return evaluate


# ------------------------------------------------------------------------------------------------
# Learner + evaluator as separate processes.


def _learner_entry(config: Any) -> None:
  from rbve.experiments import run as run_lib
  run_lib.run_experiment(config)
  done = Path(config.workdir) / LEARNER_DONE
  done.write_text(json.dumps({"num_steps": int(config.num_steps), "finished_at": time.time()}))


def _evaluator_entry(workdir: str, poll_interval: float, timeout: float | None,
                     final_step: int | None) -> None:
  workdir_p = Path(workdir)
  spec = json.loads(config_path(workdir_p).read_text())
  ev = Evaluator(workdir_p / CHECKPOINT_SUBDIR, checkpoint_evaluate_fn(spec), workdir_p / EVAL_CSV)
  ev.run(done=lambda: (workdir_p / LEARNER_DONE).exists(), final_step=final_step,
         poll_interval=poll_interval, timeout=timeout)


def run_learner_and_evaluator(config: Any, *, poll_interval: float = 0.5,
                              timeout: float | None = None) -> list[dict[str, str]]:
  """Trains `config` in one process while another evaluates its checkpoints; returns the eval rows.

  The learner runs with periodic in-process evaluation off (eval_every=0), a checkpoint every
  `config.eval_every` updates and every checkpoint kept, so the evaluator sees each one.
  """
  if config.workdir is None:
    raise errors.ConfigError("learner + evaluator processes need ExperimentConfig.workdir")
  every = int(config.eval_every) or int(config.num_steps)
  learner_config = config.replace(eval_every=0, checkpoint_every=every,
                                  keep_checkpoints=int(config.num_steps) // every + 2)
  workdir = Path(config.workdir)
  (workdir / LEARNER_DONE).unlink(missing_ok=True)
  save_eval_config(workdir, {"agent": config.agent, "agent_overrides": dict(config.agent_overrides),
                             "task": config.task, "seed": int(config.seed),
                             "eval_episodes": int(config.eval_episodes),
                             "eval_envs": int(config.eval_envs),
                             "num_steps": int(config.num_steps)})
  ctx = mp.get_context("spawn")
  learner = ctx.Process(target=_learner_entry, args=(learner_config,), name="learner")
  evaluator = ctx.Process(target=_evaluator_entry,
                          args=(str(workdir), poll_interval, timeout, None), name="evaluator")
  learner.start()
  evaluator.start()
  learner.join()
  if learner.exitcode != 0:
    evaluator.terminate()
    evaluator.join()
    raise errors.RbveError(f"learner process for {workdir} exited with code {learner.exitcode}")
  evaluator.join()
  if evaluator.exitcode != 0:
    raise errors.RbveError(f"evaluator process for {workdir} exited with code {evaluator.exitcode}")
  return Evaluator(workdir / CHECKPOINT_SUBDIR, lambda p, s: {}, workdir / EVAL_CSV).rows()


# ------------------------------------------------------------------------------------------------
# CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--workdir", required=True,
                      help="the learner's workdir (run_experiment's workdir)")
  parser.add_argument("--checkpoints", default=None,
                      help=f"checkpoint directory (default: WORKDIR/{CHECKPOINT_SUBDIR})")
  parser.add_argument("--csv", default=None, help=f"evaluation CSV (default: WORKDIR/{EVAL_CSV})")
  parser.add_argument("--agent", default=None,
                      help="agent name (default: from WORKDIR/evaluator/config.json)")
  parser.add_argument("--task", default=None,
                      help="evaluation task (default: from the config file)")
  parser.add_argument("--seed", type=int, default=None)
  parser.add_argument("--eval-episodes", type=int, default=None)
  parser.add_argument("--eval-envs", type=int, default=None,
                      help="environments played in lockstep (default: the config file's, else 1)")
  parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                      help="agent config override (as for rbve train), repeatable")
  parser.add_argument("--poll-interval", type=float, default=2.0, help="seconds between polls")
  parser.add_argument("--timeout", type=float, default=None, help="stop after this many seconds")
  parser.add_argument("--final-step", type=int, default=None,
                      help="stop once this step is evaluated")
  parser.add_argument("--once", action="store_true", help="evaluate what is there now and exit")


def _parse_set(items: Sequence[str]) -> dict[str, Any]:
  out: dict[str, Any] = {}
  for item in items:
    if "=" not in item:
      raise errors.ConfigError(f"--set {item!r}: expected FIELD=VALUE")
    k, v = item.split("=", 1)
    try:
      out[k] = json.loads(v)
    except json.JSONDecodeError:
      out[k] = v
  return out


def run(args: argparse.Namespace) -> int:
  workdir = Path(args.workdir)
  spec: dict[str, Any] = {}
  if config_path(workdir).exists():
    spec = json.loads(config_path(workdir).read_text())
  for key, value in (("agent", args.agent), ("task", args.task), ("seed", args.seed),
                     ("eval_episodes", args.eval_episodes), ("eval_envs", args.eval_envs)):
    if value is not None:
      spec[key] = value
  if args.set:
    spec["agent_overrides"] = {**spec.get("agent_overrides", {}), **_parse_set(args.set)}
  for key in ("agent", "task"):
    if key not in spec:
      raise errors.ConfigError(f"rbve evaluator: no --{key} given and {config_path(workdir)} does "
                               f"not exist; pass --agent NAME --task TASK")
  ckpt_dir = Path(args.checkpoints) if args.checkpoints else workdir / CHECKPOINT_SUBDIR
  csv_path = Path(args.csv) if args.csv else workdir / EVAL_CSV
  ev = Evaluator(ckpt_dir, checkpoint_evaluate_fn(spec), csv_path)
  if args.once:
    rows = ev.poll_once()
  else:
    rows = ev.run(done=lambda: (workdir / LEARNER_DONE).exists(), final_step=args.final_step,
                  poll_interval=args.poll_interval, timeout=args.timeout)
  print(f"evaluated {len(rows)} checkpoints -> {csv_path}")
  return 0
