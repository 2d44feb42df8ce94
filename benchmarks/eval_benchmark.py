"""Atari evaluation throughput: episodes one after the other vs N environments in lockstep.

  python benchmarks/eval_benchmark.py [--game pong] [--agent BRr] [--episodes 8] [--max-frames 2000]
                                      [--envs 1 4 8]

The final-snapshot evaluation of the Atari table plays 100 episodes of up to 27,000 agent steps in
the RLU evaluation environment; sequentially that is one policy call (a Nature-DQN forward pass) per
step. With `num_envs` = N the actor steps N environments together and makes one [N]-batched call.
This script plays the same number of episodes, capped at `--max-frames` frames, with an untrained
table-5 agent for every N of `--envs` (after one compiling evaluation each) and prints agent steps
per second and the ratio to N = 1 measured in the same run.
"""

from __future__ import annotations

import argparse
import time


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  parser.add_argument("--game", default="pong")
  parser.add_argument("--agent", default="BRr")
  parser.add_argument("--episodes", type=int, default=8)
  parser.add_argument("--max-frames", type=int, default=2000, help="frame cap per episode")
  parser.add_argument("--envs", type=int, nargs="+", default=[1, 4, 8])
  args = parser.parse_args()

  import jax

  from rbve import environments
  from rbve.agents import builders

  factory = environments.environment_factory(f"atari/{args.game}", max_frames=args.max_frames)
  builder = builders.builder_for(args.agent, atari=True)
  spec = builders.EnvironmentSpec.from_environment(factory(0))
  networks = builder.make_networks(spec)
  learner = builder.make_learner(networks, spec, updates_per_call=1)
  params = learner.policy_params(learner.init(jax.random.PRNGKey(0)))
  actor = builder.make_actor(builder.make_policy(networks, evaluation=True), factory)
  print(
    f"{args.game}, {args.agent} (untrained, table 5), {args.episodes} episodes of at most "
    f"{args.max_frames} frames, backend {jax.default_backend()}"
  )
  base = None
  for n in args.envs:
    actor.run_episodes(params, min(n, args.episodes), seed=0, num_envs=n)  # compiles for batch n
    t0 = time.perf_counter()
    result = actor.run_episodes(params, args.episodes, seed=1, num_envs=n)
    seconds = time.perf_counter() - t0
    rate = float(result.episode_lengths.sum()) / seconds
    base = rate if base is None else base
    print(
      f"num_envs {n:3d}: {int(result.episode_lengths.sum()):7d} steps in {seconds:7.2f} s = "
      f"{rate:8.0f} agent steps/s ({rate / base:.2f}x num_envs {args.envs[0]}), "
      f"mean score {result.mean_return:.2f}"
    )


if __name__ == "__main__":
  main()
