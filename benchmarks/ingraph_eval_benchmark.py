"""bsuite evaluation throughput: the Python evaluator against in-graph evaluation, in one run.

  python benchmarks/ingraph_eval_benchmark.py [--tasks catch cartpole mountain_car] [--agent B]
                                              [--episodes 10 100] [--repeats 2]

For every task and number of episodes E it plays the same evaluation (an untrained agent's
evaluation policy, epsilon 0.4**8, the same seeds) three ways, each after one compiling call:
  python    EvaluatorActor.run_episodes on rbve's bsuite environment (one policy call per step)
  in-graph  InGraphEvaluator.run_episodes: one compiled call for all E episodes, the EvalResult
            built on the host (initial states from bsuite's seeds, float64 G), the drop-in
  evaluate  InGraphEvaluator.evaluate: the same without the EvalResult (device arrays, blocked on)
and prints agent steps per second and the ratios to python measured in the same run. The paper's
cadence is E = 10 episodes per evaluation. The issue's aim: in-graph >= 20x python on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import time


def _rate(run, repeats):
  """(steps per second, steps) of `repeats` calls of run(seed) -> EvalResult-like, seeds 1.."""
  steps, seconds = 0, 0.0
  for seed in range(1, repeats + 1):
    t0 = time.perf_counter()
    steps += run(seed)
    seconds += time.perf_counter() - t0
  return steps / seconds, steps


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  parser.add_argument("--tasks", nargs="+", default=["catch", "cartpole", "mountain_car"])
  parser.add_argument("--agent", default="B")
  parser.add_argument("--episodes", type=int, nargs="+", default=[10, 100])
  parser.add_argument("--repeats", type=int, default=2, help="timed evaluations per measurement")
  args = parser.parse_args()

  import jax
  import numpy as np

  from rbve import environments
  from rbve.agents import actors, builders, ingraph_eval

  print(
    f"agent {args.agent} (untrained), evaluation epsilon {actors.EVALUATION_EPSILON:.3g}, "
    f"backend {jax.default_backend()}, {args.repeats} timed evaluations each"
  )
  for task in args.tasks:
    builder = builders.builder_for(args.agent)
    factory = environments.environment_factory(task)
    spec = builders.EnvironmentSpec.from_environment(factory(0))
    networks = builder.make_networks(spec)
    learner = builder.make_learner(networks, spec, updates_per_call=1)
    params = learner.policy_params(learner.init(jax.random.PRNGKey(0)))
    policy = builder.make_policy(networks, evaluation=True)
    python = actors.EvaluatorActor(policy, factory, discount=builder.config.discount)
    ingraph = ingraph_eval.InGraphEvaluator(policy, task, discount=builder.config.discount)
    for e in args.episodes:
      python.run_episodes(params, 1, seed=0)  # compiles the per-step policy
      ingraph.run_episodes(params, e, seed=0)  # compiles the E-episode program

      def run_python(seed):
        return int(python.run_episodes(params, e, seed=seed).episode_lengths.sum())

      def run_ingraph(seed):
        return int(ingraph.run_episodes(params, e, seed=seed).episode_lengths.sum())

      def run_compiled(seed):
        result = jax.block_until_ready(ingraph.evaluate(params, e, seed=seed))
        return int(np.asarray(result.episode_lengths).sum())

      py_rate, py_steps = _rate(run_python, args.repeats)
      ig_rate, ig_steps = _rate(run_ingraph, args.repeats)
      cc_rate, cc_steps = _rate(run_compiled, args.repeats)
      if ig_steps != cc_steps:
        raise SystemExit(f"{task}: the two in-graph evaluations played different steps: {ig_steps} and {cc_steps}")
      if py_steps != ig_steps:  # float32 against bsuite's float64 next to a threshold (decision 0090)
        print(
          f"{task:12s} E={e:4d}: note: python played {py_steps} steps, in-graph {ig_steps}: an episode ended "
          "a step apart where the float32 state lies within rounding of a threshold (decisions/0090)"
        )
      print(
        f"{task:12s} E={e:4d}: {py_steps / (args.repeats * e):7.1f} steps/episode | python "
        f"{py_rate:9.0f} steps/s | in-graph {ig_rate:10.0f} steps/s ({ig_rate / py_rate:6.1f}x) | "
        f"evaluate {cc_rate:10.0f} steps/s ({cc_rate / py_rate:6.1f}x)"
      )


if __name__ == "__main__":
  main()
