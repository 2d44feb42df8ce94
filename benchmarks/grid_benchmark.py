"""Wall time per (method, dataset) cell: today's path, in-graph evaluation, the whole-grid program.

  python benchmarks/grid_benchmark.py [--tiny] [--tasks catch cartpole] [--methods BR DDQN]
      [--seeds 2] [--learning-rates 3e-4 1e-3] [--coefficients 0.1 1.0] [--steps N]
      [--eval-every N] [--eval-episodes N]

A cell is one method on one dataset (task, behaviour) with its grid of runs: seeds x learning
rates (x coefficients for methods with one). Each cell is trained three ways in this process, one
after the other, from the same datasets (uniform-random behaviour, written once to a temporary
directory; seed s trains on the dataset of behaviour seed s):
  python   run_experiment per run, evaluation in bsuite's Python environments (today's path)
  jax      run_experiment per run, eval_backend='jax' (in-graph evaluation)
  grid     rbve.experiments.plan.run: the whole cell as one plan (one vmapped program), in-graph evaluation
Each way runs twice: 'cold' after forgetting every compiled program and loaded dataset (today's
path compiles one program per setting, the grid one per cell), 'warm' again with them kept; the
ratios python/jax and python/grid are measured in the same run. --tiny: catch, BR, 2 seeds x 2 learning
rates x 2 coefficients, 1,000 updates, evaluation every 500 updates with 10 episodes (about two minutes on
2 CPU cores).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def random_episodes(task: str, episodes: int, seed: int) -> list:
  """`episodes` RLDS episode dicts of bsuite `task` played with uniform random actions (flat float32
  observations); grid_check.py builds its in-process store from them."""
  import numpy as np

  from rbve.datasets.rlds_writer import episode_from_steps
  from rbve.environments import bsuite_envs

  env = bsuite_envs.make_environment(task, seed=seed)
  num_actions = int(env.action_spec().num_values)
  rng = np.random.default_rng(seed)
  flat = lambda o: np.asarray(o, np.float32).reshape(-1)  # noqa: E731
  out = []
  for e in range(episodes):
    ts = env.reset()
    obs, actions, rewards, discounts = [flat(ts.observation)], [], [], []
    while not ts.last():
      a = int(rng.integers(num_actions))
      ts = env.step(a)
      obs.append(flat(ts.observation))
      actions.append(a)
      rewards.append(float(ts.reward))
      discounts.append(float(ts.discount))
    out.append(episode_from_steps(obs, actions, rewards, discounts, episode_id=np.int64(e)))
  return out


def write_random_dataset(path: Path, task: str, episodes: int, seed: int) -> str:
  """bsuite `task` played with uniform random actions, written as RLDS."""
  import numpy as np

  from rbve.datasets import write_rlds
  from rbve.environments import bsuite_envs

  out = random_episodes(task, episodes, seed)
  num_actions = int(bsuite_envs.make_environment(task, seed=seed).action_spec().num_values)
  obs = out[0]["steps"]["observation"]
  return str(
    write_rlds(
      path,
      out,
      observation=(obs[0].shape, np.float32),
      action=np.int64,
      reward=np.float32,
      discount=np.float32,
      episode_metadata={"episode_id": np.int64, "episode_return": np.float32},
      metadata={"task": task, "num_actions": num_actions, "behaviour": "uniform"},
      name=f"bench_{task}",
    )
  )


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  parser.add_argument("--tiny", action="store_true")
  parser.add_argument("--tasks", nargs="+", default=["catch", "cartpole"])
  parser.add_argument("--methods", nargs="+", default=["BR", "DDQN"])
  parser.add_argument("--seeds", type=int, default=2)
  parser.add_argument("--learning-rates", type=float, nargs="+", default=[3e-4, 1e-3])
  parser.add_argument("--coefficients", type=float, nargs="+", default=[0.1, 1.0])
  parser.add_argument("--steps", type=int, default=5_000)
  parser.add_argument("--eval-every", type=int, default=1_000)
  parser.add_argument("--eval-episodes", type=int, default=10)
  parser.add_argument("--episodes", type=int, default=100, help="dataset episodes per seed")
  args = parser.parse_args()
  if args.tiny:
    args.tasks, args.methods, args.seeds = ["catch"], ["BR"], 2
    args.steps, args.eval_every, args.eval_episodes, args.episodes = 1_000, 500, 10, 60

  import jax

  from rbve.experiments import data, evaluation, plan, restore, sweeps
  from rbve.experiments.config import ExperimentConfig
  from rbve.experiments.run import run_experiment

  def forget() -> None:
    restore.clear_programs()
    data.clear_stores()
    evaluation._ACTORS.clear()
    evaluation._GRID.clear()
    jax.clear_caches()

  print(
    f"backend {jax.default_backend()}; {args.steps} updates per run, evaluation every "
    f"{args.eval_every} ({args.eval_episodes} episodes); {args.seeds} seeds x "
    f"{len(args.learning_rates)} learning rates (x {len(args.coefficients)} coefficients)"
  )
  print(
    f"{'cell':24s} {'runs':>4s} {'python s':>9s} {'jax s':>8s} {'grid s':>8s} {'python/jax':>10s} {'python/grid':>11s}"
  )
  with tempfile.TemporaryDirectory() as tmp:
    for task in args.tasks:
      data = {s: write_random_dataset(Path(tmp) / f"{task}_{s}", task, args.episodes, s) for s in range(args.seeds)}
      for method in args.methods:
        field = sweeps.COEFFICIENT_FIELD.get(method)
        coefs = args.coefficients if field else [None]

        def configs(backend: str) -> list:
          out = []
          for s in range(args.seeds):
            for lr in args.learning_rates:
              for c in coefs:
                overrides = {"learning_rate": lr, "updates_per_call": 500}
                if c is not None:
                  overrides[field] = c
                out.append(
                  ExperimentConfig(
                    agent=method,
                    dataset=data[s],
                    task=task,
                    num_steps=args.steps,
                    eval_every=args.eval_every,
                    eval_episodes=args.eval_episodes,
                    seed=s,
                    agent_overrides=overrides,
                    progress=False,
                    print_evaluations=False,
                    tensorboard=False,
                    eval_backend=backend,
                  )
                )
          return out

        def run(way: str) -> float:
          t0 = time.perf_counter()
          if way == "grid":
            plan.run(configs("jax"))
          else:
            for c in configs(way):
              run_experiment(c)
          return time.perf_counter() - t0

        times = {}
        for way in ("python", "jax", "grid"):
          forget()  # cold: nothing compiled or loaded by an earlier way
          times[way] = (run(way), run(way))  # (cold, warm: programs and datasets kept)
        n = len(configs("python"))
        for i, label in enumerate(("cold", "warm")):
          t = {w: v[i] for w, v in times.items()}
          print(
            f"{method + ' ' + task + ' ' + label:24s} {n:4d} {t['python']:9.1f} "
            f"{t['jax']:8.1f} {t['grid']:8.1f} {t['python'] / t['jax']:10.2f} "
            f"{t['python'] / t['grid']:11.2f}",
            flush=True,
          )


if __name__ == "__main__":
  main()
