"""GPU check of the Atari pipeline: data -> device store -> Atari agent updates/s -> one evaluation episode.

  python benchmarks/gpu_check.py [--out DIR]         on one GPU: about 2-3 minutes with JAX compiles
  python benchmarks/gpu_check.py --tiny              CPU smoke test of the same code, tiny sizes

1. Data: a small Pong dataset played by a uniform random policy with the RLU protocol. With
   tensorflow-datasets installed it is written as RLDS of the RLU schema and read back with the RLU loader
   (the full pipeline); without it (a GPU image without TensorFlow) the same episodes go straight into the
   same TransitionStore (rlds_reader.Episodes -> TransitionStore.from_episodes), and the summary says so.
2. Training: each agent with the Atari settings of table 5 (Nature-DQN torso, batch 256, target period
   2500, lr 1e-4, discount 0.99, 4-frame stacks), K updates per compiled call sampling on the device;
   prints compile time and updates/s, and (first agent) updates/s with K=1 (a host round trip per update).
3. Evaluation: one episode of the first trained agent in the RLU evaluation environment, capped in frames.
4. The whole-grid program (benchmarks/grid_check.py): one method's paper grid on bsuite cartpole (BRr: 3
   learning rates x 5 ranking coefficients x 5 seeds = 75 runs) as one vmapped program: seed-updates/s,
   the fused in-graph evaluation's cost, and the projected hours of the paper preset's 9,450 runs.

A JSON summary goes to --out/gpu_check.json (default $OUT when set). Packages beyond jax/optax/chex/numpy/
opencv: dm-haiku (+ jmp), dm-env (+ dm-tree), ale-py; tensorflow-datasets for the RLDS round trip only.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
_SUBPACKAGES = {
  "environments": "environments",
  "datasets": "datasets",
  "agents": "agents",
  "experiments": "experiments",
  "launch": "launch",
}


def _bootstrap_package() -> None:
  """Makes `rbve.*` importable from a bare checkout (pyproject maps rbve.datasets -> datasets/, ...)."""
  import importlib.util

  try:
    import rbve.datasets  # noqa: F401  installed (pip install -e .)

    return
  except ImportError:
    pass
  if "rbve" not in sys.modules:  # the top package is core/ (pyproject package-dir)
    top = importlib.util.spec_from_file_location(
      "rbve", REPO / "core" / "__init__.py", submodule_search_locations=[str(REPO / "core")]
    )
    module = importlib.util.module_from_spec(top)
    sys.modules["rbve"] = module
    top.loader.exec_module(module)
  import rbve

  pending = []
  for name, folder in _SUBPACKAGES.items():  # register all first: their __init__s import each other
    full = f"rbve.{name}"
    if full in sys.modules:
      continue
    spec = importlib.util.spec_from_file_location(
      full, REPO / folder / "__init__.py", submodule_search_locations=[str(REPO / folder)]
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[full] = module
    setattr(rbve, name, module)
    pending.append((spec, module))
  for spec, module in pending:
    spec.loader.exec_module(module)


def _log(msg: str) -> None:
  print(msg, flush=True)


def _has_tfds() -> bool:
  try:
    import tensorflow_datasets  # noqa: F401

    return True
  except Exception:  # noqa: BLE001 - missing, or a broken TensorFlow
    return False


def make_store(game: str, episodes: int, max_frames: int, seed: int, use_tfds: bool, workdir: Path):
  """(TransitionStore, facts) of `episodes` random-policy episodes of `game`."""
  from rbve.datasets import atari_generation as gen
  from rbve.datasets import rlu_atari
  from rbve.environments import atari_envs

  facts: dict[str, Any] = {"game": game, "episodes": episodes, "max_frames": max_frames}
  t0 = time.perf_counter()
  if use_tfds:
    gen.generate_dataset(game, workdir, episodes=episodes, seed=seed, max_frames=max_frames)
    facts["generate_s"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    store = rlu_atari.load_rlu_atari(workdir / "rlu_atari", frame_stack=4)
    facts["load_s"] = time.perf_counter() - t1
    facts["data_path"] = "rlds (written with write_rlds, read with load_rlu_atari)"
  else:
    from rbve.datasets.rlds_reader import Episodes
    from rbve.datasets.store import TransitionStore

    env = atari_envs.make_environment(game, seed=seed, max_frames=max_frames)
    policy = gen.random_policy(env.num_actions, seed)
    eps = [gen.play_episode(env, policy, episode_id=i, checkpoint_id=0)[0] for i in range(episodes)]
    facts["generate_s"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    store = TransitionStore.from_episodes(Episodes.concatenate(game, eps), frame_stack=4, num_actions=env.num_actions)
    facts["load_s"] = time.perf_counter() - t1
    facts["data_path"] = "in-process (RLDS write/read skipped: no tensorflow-datasets, or --no-tfds)"
  facts["transitions"] = len(store)
  facts["env_steps_per_s"] = len(store) / max(facts["generate_s"], 1e-9)
  facts["store_mb"] = store.nbytes / 2**20
  return store, facts


def time_learner(learner, state, store, seconds: float, min_calls: int = 3):
  """(state, facts): compile time of the first call, then updates/s over >= `seconds` of calls."""
  import jax

  t0 = time.perf_counter()
  state, metrics = learner.update(state, store)  # metrics are host floats: the call has finished
  compile_s = time.perf_counter() - t0
  calls, t1 = 0, time.perf_counter()
  while calls < min_calls or time.perf_counter() - t1 < seconds:
    state, metrics = learner.update(state, store)
    calls += 1
  jax.block_until_ready(state)
  elapsed = time.perf_counter() - t1
  k = learner.updates_per_call
  return state, {
    "updates_per_call": k,
    "batch_size": learner.batch_size,
    "first_call_s": compile_s,
    "calls": calls,
    "updates": calls * k,
    "updates_per_s": calls * k / elapsed,
    "loss": float(metrics.get("loss", float("nan"))),
  }


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--tiny", action="store_true", help="tiny sizes, for a CPU smoke test")
  parser.add_argument("--game", default="pong")
  parser.add_argument("--agents", nargs="+", default=["BRr", "DDQN"])
  parser.add_argument("--episodes", type=int, default=4, help="random-policy episodes in the dataset")
  parser.add_argument("--seconds", type=float, default=15.0, help="timed training seconds per agent")
  parser.add_argument("--eval-frames", type=int, default=20_000, help="frame cap of the evaluation episode")
  parser.add_argument("--no-k1", action="store_true", help="skip the K=1 (host loop) comparison")
  parser.add_argument("--no-tfds", action="store_true", help="build the store in-process even with tfds")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--grid-methods", nargs="+", default=["BRr"], help="methods of the whole-grid check")
  parser.add_argument("--grid-seconds", type=float, default=20.0, help="timed seconds per grid method")
  parser.add_argument("--no-grid", action="store_true", help="skip the whole-grid check")
  parser.add_argument("--no-atari", action="store_true", help="skip the Atari data, learner and evaluation")
  parser.add_argument("--out", default=os.environ.get("OUT"), help="directory for gpu_check.json")
  args = parser.parse_args(argv)

  _bootstrap_package()
  import jax

  summary: dict[str, Any] = {
    "jax": jax.__version__,
    "backend": jax.default_backend(),
    "devices": [str(d) for d in jax.devices()],
    "tiny": args.tiny,
  }
  _log(f"jax {jax.__version__} on {summary['devices']}")
  if jax.default_backend() == "cpu" and not args.tiny:
    _log("warning: no accelerator; the full sizes take long on CPU (use --tiny for a smoke test)")
  max_frames = 400 if args.tiny else 108_000
  episodes = 1 if args.tiny else args.episodes
  seconds = 1.0 if args.tiny else args.seconds
  eval_frames = 200 if args.tiny else args.eval_frames
  overrides: dict[str, Any] = {"batch_size": 8} if args.tiny else {}
  k = 2 if args.tiny else None  # None: the learner's default (100 on GPU)
  agents = args.agents[:1] if args.tiny else args.agents

  t_start = time.perf_counter()
  if not args.no_atari:
    atari_check(args, summary, overrides, k, agents, max_frames, episodes, seconds, eval_frames)
  if not args.no_grid:
    from grid_check import grid_check  # benchmarks/grid_check.py, beside this script

    summary["grid"] = grid_check(
      args.grid_methods, seconds=1.0 if args.tiny else args.grid_seconds, tiny=args.tiny, log=_log
    )
  summary["total_s"] = time.perf_counter() - t_start
  _log(f"total {summary['total_s']:.0f}s")
  if args.out:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "gpu_check.json").write_text(json.dumps(summary, indent=2))
    _log(f"wrote {out / 'gpu_check.json'}")
  return 0


def atari_check(args, summary, overrides, k, agents, max_frames, episodes, seconds, eval_frames) -> None:
  """Steps 1-3 of the module doc; facts go into `summary`."""
  import jax

  from rbve.agents import builders
  from rbve.datasets import device_store
  from rbve.environments import atari_envs

  with tempfile.TemporaryDirectory() as tmp:
    store, data = make_store(args.game, episodes, max_frames, args.seed, _has_tfds() and not args.no_tfds, Path(tmp))
  summary["data"] = data
  _log(
    f"data: {data['transitions']} transitions of {data['game']} ({data['data_path']}), "
    f"{data['env_steps_per_s']:.0f} env steps/s, store {data['store_mb']:.1f} MiB, "
    f"load {data['load_s']:.1f}s"
  )
  t0 = time.perf_counter()
  ds = device_store(store)
  jax.block_until_ready(ds)
  summary["device_put_s"] = time.perf_counter() - t0
  spec = builders.EnvironmentSpec.from_store(store)

  summary["agents"] = {}
  first = None
  for name in agents:
    builder = builders.builder_for(name, atari=True, **overrides)
    networks = builder.make_networks(spec)
    learner = builder.make_learner(networks, spec, updates_per_call=k)
    state = learner.init(jax.random.PRNGKey(args.seed))
    state, facts = time_learner(learner, state, ds, seconds)
    summary["agents"][name] = facts
    _log(
      f"{name}: batch {facts['batch_size']}, K={facts['updates_per_call']}: first call (compile) "
      f"{facts['first_call_s']:.1f}s, {facts['updates_per_s']:.0f} updates/s over {facts['updates']} "
      f"updates, loss {facts['loss']:.4g}"
    )
    if first is None:
      first = (name, builder, networks, learner, state)
      if not args.no_k1:
        learner1 = builder.make_learner(networks, spec, updates_per_call=1)
        _, facts1 = time_learner(learner1, learner1.init(jax.random.PRNGKey(args.seed)), ds, seconds / 3)
        summary["agents"][name + "_K1"] = facts1
        _log(f"{name} with K=1 (one host call per update): {facts1['updates_per_s']:.0f} updates/s")

  name, builder, networks, learner, state = first
  env = atari_envs.make_environment(args.game, seed=args.seed, max_frames=eval_frames)
  actor = builder.make_actor(builder.make_policy(networks, evaluation=True), env, seed=args.seed)
  t0 = time.perf_counter()
  result = actor.run_episodes(learner.policy_params(state), 1)
  eval_s = time.perf_counter() - t0
  steps = int(result.episode_lengths[0])
  summary["evaluation"] = {
    "agent": name,
    "return": float(result.episode_returns[0]),
    "steps": steps,
    "frame_cap": eval_frames,
    "seconds": eval_s,
    "steps_per_s": steps / eval_s,
  }
  _log(
    f"evaluation ({name}): return {result.episode_returns[0]:g} in {steps} steps "
    f"(cap {eval_frames} frames), {steps / eval_s:.0f} steps/s including the policy's compile"
  )


if __name__ == "__main__":
  sys.exit(main())
