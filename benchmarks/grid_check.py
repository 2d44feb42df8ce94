"""The whole-grid program on this machine: one method's paper grid on bsuite cartpole as one program.

  python benchmarks/grid_check.py [--methods BRr DDQN] [--seconds 20] [--tiny] [--out DIR]

For each method, every setting of its paper grid (appendix D.1: learning rates x its regularisation
coefficients) x the 5 seeds (BRr: 3 x 5 x 5 = 75 runs) trains as one vmapped program, the learning rate
and the coefficient traced (the Learner of rbve.experiments.plan); all runs sample one random-policy cartpole
dataset built in this process (no TensorFlow needed). It measures:
  compile_s             the first call (compiling K updates for all R runs)
  seed_updates_per_s    R x K x calls / seconds over >= --seconds of calls
  eval_s                one in-graph evaluation of all R runs (10 episodes each, full cartpole episodes,
                        evaluation.members_evaluate_fn), timed after compiling
  fused_call_s          the K updates and that evaluation in one call (eval_backend 'jax-fused'),
                        against update_call_s, the K updates alone
and projects the paper preset (9,450 runs x 2M updates, an evaluation of 10 episodes every 20,000
updates) on this machine: updates at the measured seed-updates/s (a method not measured at the slowest
measured rate), evaluations at eval_s / R per run-evaluation (cartpole's episodes stand for every task;
mountain_car's are as long, catch's shorter), runs one grid after another.

gpu_check.py calls `grid_check(...)`; `--tiny` is a CPU smoke test (2 x 2 settings x 2 seeds, K = 10).
The numbers vary with the machine and its load: compare ratios within one run.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

PAPER_EVAL_EVERY = 20_000


def cartpole_store(episodes: int, seed: int) -> Any:
  """A TransitionStore of `episodes` uniform-random bsuite cartpole episodes, built in-process."""
  from grid_benchmark import random_episodes  # benchmarks/grid_benchmark.py, beside this script

  from rbve.datasets.rlds_reader import Episodes
  from rbve.datasets.store import TransitionStore

  episodes = random_episodes("cartpole", episodes, seed)
  return TransitionStore.from_episodes(Episodes.concatenate("random cartpole", episodes), num_actions=3)


def method_grid(method: str, tiny: bool) -> tuple[list[tuple[float, float | None]], list[int], str | None]:
  """(settings (lr, coefficient), seeds, the AgentConfig field of the coefficient) of the paper grid."""
  from rbve.experiments import sweeps

  preset = sweeps.PAPER
  if tiny:
    preset = preset.replace(learning_rates=preset.learning_rates[:2], coefficients=preset.coefficients[:2])
  field = sweeps.COEFFICIENT_FIELD.get(method)
  settings = list(sweeps.method_grid(method, preset))
  seeds = list(preset.seeds[:2] if tiny else preset.seeds)
  return settings, seeds, field


def time_method(method: str, store: Any, *, seconds: float, k: int, episodes: int, tiny: bool) -> dict[str, Any]:
  import jax
  import jax.numpy as jnp

  from rbve.agents import builders
  from rbve.agents.learning import Learner
  from rbve.datasets import device_store
  from rbve.experiments import evaluation

  settings, seeds, field = method_grid(method, tiny)
  builder = builders.builder_for(method)
  spec = builders.EnvironmentSpec.from_store(store)
  networks = builder.make_networks(spec)
  agent = builder.config
  traced = ("learning_rate",) + ((field,) if field and field != "bcq_threshold" else ())
  learner = Learner(networks, agent, loss=builder.head.make_loss(agent), updates_per_call=k, traced=traced)
  states = []
  for lr, coef in settings:
    for s in seeds:
      values = {"learning_rate": lr, **({traced[1]: coef} if len(traced) > 1 else {})}
      states.append(learner.with_hyperparams(learner.init(jax.random.PRNGKey(s)), values))
  states = jax.tree.map(lambda *xs: jnp.stack(xs), *states)
  runs = len(settings) * len(seeds)
  ds = device_store(store)
  stacked = jax.tree.map(lambda x: jnp.broadcast_to(x, (runs,) + x.shape), ds)  # every run its own copy

  t0 = time.perf_counter()
  states, _ = learner.update_seeds(states, stacked, stacked_store=True)
  compile_s = time.perf_counter() - t0
  calls, t1 = 0, time.perf_counter()
  while calls < 3 or time.perf_counter() - t1 < seconds:
    states, _ = learner.update_seeds(states, stacked, stacked_store=True)
    calls += 1
  jax.block_until_ready(states)
  elapsed = time.perf_counter() - t1
  rate = runs * k * calls / elapsed

  policy = builder.make_policy(networks, evaluation=True)
  fused = evaluation.members_update_and_evaluate_fn(learner, policy, "cartpole", agent.discount, episodes, 1)
  eval_seeds = list(range(runs))
  t2 = time.perf_counter()
  states, _, _ = fused(states, stacked, eval_seeds)
  fused_compile_s = time.perf_counter() - t2
  t3 = time.perf_counter()
  states, _, results = fused(states, stacked, eval_seeds)
  fused_s = time.perf_counter() - t3
  t4 = time.perf_counter()
  states, _ = learner.update_seeds(states, stacked, stacked_store=True)
  jax.block_until_ready(states)
  update_s = time.perf_counter() - t4
  evaluate = evaluation.members_evaluate_fn(policy, "cartpole", agent.discount, episodes, 1)
  evaluate(learner.policy_params(states), eval_seeds)  # compile
  t5 = time.perf_counter()
  results = evaluate(learner.policy_params(states), eval_seeds)
  eval_s = time.perf_counter() - t5
  eval_steps = int(sum(int(r.episode_lengths.sum()) for r in results))
  return {
    "method": method,
    "runs": runs,
    "settings": len(settings),
    "seeds": len(seeds),
    "traced": list(traced),
    "updates_per_call": k,
    "batch_size": learner.batch_size,
    "compile_s": compile_s,
    "calls": calls,
    "seed_updates_per_s": rate,
    "fused_compile_s": fused_compile_s,
    "fused_call_s": fused_s,
    "update_call_s": update_s,
    "eval_s": eval_s,
    "eval_episodes": episodes,
    "eval_env_steps": eval_steps,
  }


def project_paper_preset(measured: dict[str, dict[str, Any]]) -> dict[str, Any]:
  """Hours of the paper preset's 9,450 runs on this machine at the measured rates (module doc)."""
  from rbve.experiments import sweeps

  specs = sweeps.make_runs(sweeps.PAPER)
  slowest = min(measured.values(), key=lambda m: m["seed_updates_per_s"])
  update_s = eval_s = 0.0
  for spec in specs:
    m = measured.get(spec.method, slowest)
    update_s += spec.num_steps / m["seed_updates_per_s"]
    eval_s += (spec.num_steps // PAPER_EVAL_EVERY) * m["eval_s"] / m["runs"]
  return {
    "runs": len(specs),
    "updates_per_run": sweeps.PAPER.num_steps,
    "update_hours": update_s / 3600,
    "eval_hours": eval_s / 3600,
    "hours": (update_s + eval_s) / 3600,
    "rates_from": sorted(measured),
  }


def grid_check(methods: list[str], *, seconds: float, tiny: bool, k: int | None = None, log=print) -> dict[str, Any]:
  import jax

  from rbve.agents.learning import default_updates_per_call

  k = int(k or (10 if tiny else default_updates_per_call("mlp")))
  episodes = 2 if tiny else 10
  t0 = time.perf_counter()
  store = cartpole_store(50 if tiny else 2_000, seed=0)
  out: dict[str, Any] = {"backend": jax.default_backend(), "transitions": len(store), "data_s": 0.0, "methods": {}}
  out["data_s"] = time.perf_counter() - t0
  for method in methods:
    m = time_method(method, store, seconds=seconds, k=k, episodes=episodes, tiny=tiny)
    out["methods"][method] = m
    log(
      f"grid {method}: {m['runs']} runs ({m['settings']} settings x {m['seeds']} seeds) in one program, "
      f"K={m['updates_per_call']}, batch {m['batch_size']}: compile {m['compile_s']:.1f}s, "
      f"{m['seed_updates_per_s']:.0f} seed-updates/s; one fused evaluation of {m['eval_episodes']} "
      f"episodes x {m['runs']} runs ({m['eval_env_steps']} env steps) {m['eval_s']:.2f}s"
    )
  p = project_paper_preset(out["methods"])
  out["paper_preset"] = p
  log(
    f"projected paper preset on this {out['backend']}: {p['runs']} runs x {p['updates_per_run']:,} updates = "
    f"{p['hours']:.1f} h ({p['update_hours']:.1f} h updates + {p['eval_hours']:.1f} h evaluation), one grid at "
    f"a time, rates of {', '.join(p['rates_from'])} (others at the slowest)"
  )
  return out


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--methods", nargs="+", default=["BRr"])
  parser.add_argument("--seconds", type=float, default=20.0, help="timed training seconds per method")
  parser.add_argument("--k", type=int, default=None, help="updates per call (default: the learner's)")
  parser.add_argument("--tiny", action="store_true", help="tiny sizes, a CPU smoke test")
  parser.add_argument("--out", default=None, help="directory for grid_check.json")
  args = parser.parse_args(argv)
  sys.path.insert(0, str(Path(__file__).resolve().parent))
  from gpu_check import _bootstrap_package  # noqa: E402 - a bare checkout has no installed rbve

  _bootstrap_package()
  out = grid_check(args.methods, seconds=1.0 if args.tiny else args.seconds, tiny=args.tiny, k=args.k)
  if args.out:
    path = Path(args.out) / "grid_check.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2))
    print(f"wrote {path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
