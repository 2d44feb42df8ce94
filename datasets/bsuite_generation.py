"""The bsuite datasets of appendix C.1: an online DQN's whole training experience, as RLDS.

A DQN (rbve.datasets.online_dqn) learns from scratch in the bsuite task made stochastic with action
noise epsilon (rbve.environments.bsuite_envs). Every step of every training episode is logged; a seeded
uniform `fraction` of the episodes is kept and written as an RLDS dataset (TFDS, split 'train') with
  steps:    observation [d] float32, action (the EXECUTED action) int64, reward float32,
            discount float32, is_first / is_last / is_terminal bool,
            agent_action (the agent's choice) int64
  episode:  episode_id (index in the training run) int64, episode_return float32
  metadata: task, epsilon, seed, agent config, episode counts, fraction, env steps, timing, version.
Beside them, training_episodes.csv has one row (episode_id, episode_return, episode_length, kept) per
training episode.
RLDS alignment: step t holds s_t, a_t and the reward r_t and discount d_t that followed a_t; the
final step holds s_T with action/agent_action 0 and reward 0 (padding), its discount repeating
d_{T-1}, and is_terminal = (d_{T-1} == 0).
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

import rbve
from rbve import caching
from rbve.datasets import episode_cache, online_dqn, rlds_writer, spec
from rbve.datasets.rlds_reader import read_episodes
from rbve.datasets.rlds_writer import METADATA_FILE, read_metadata, write_rlds
from rbve.environments import bsuite_envs
from rbve.errors import ConfigError, DatasetError

DEFAULT_EPISODES: dict[str, int] = {"catch": 2000, "cartpole": 1000, "mountain_car": 500}
DEFAULT_FRACTION = 0.1
SUBSAMPLE_STREAM = 2  # np.random.SeedSequence([seed, 2]) picks the kept episodes
_LISTS = ("episode_returns", "episode_lengths")  # per-episode, written to the CSV training log


def kept_episode_ids(num_episodes: int, fraction: float, seed: int) -> np.ndarray:
  """Sorted ids of the round(fraction * N) (>= 1) episodes kept, uniform without replacement."""
  fraction = check_fraction(fraction)
  k = max(1, int(round(fraction * num_episodes)))
  if k >= num_episodes:
    return np.arange(num_episodes)
  rng = np.random.default_rng(np.random.SeedSequence([int(seed), SUBSAMPLE_STREAM]))
  return np.sort(rng.choice(num_episodes, size=k, replace=False))


def check_fraction(fraction: float) -> float:
  fraction = float(fraction)
  if not 0.0 < fraction <= 1.0:
    raise ConfigError(f"--fraction must lie in (0, 1]; found {fraction}")
  return fraction


def _episode_dict(
  episode_id: int, obs: list, actions: list, agent_actions: list, rewards: list, discounts: list
) -> dict[str, Any]:
  return rlds_writer.episode_from_steps(
    obs, actions, rewards, discounts, step_extras={"agent_action": agent_actions}, episode_id=np.int64(episode_id)
  )


def run_online_training(
  task: str,
  epsilon: float,
  seed: int,
  *,
  episodes: int,
  config: online_dqn.OnlineDQNConfig,
  keep: np.ndarray | None = None,
  progress: bool = True,
  progress_position: int | None = None,
  on_episode: Callable[[int, float], None] | None = None,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
  """Trains the online DQN for `episodes` episodes; returns (kept RLDS episodes, run statistics).

  The learner stores the agent's action (the noise belongs to the environment); the log stores both.
  """
  env = bsuite_envs.make_environment(task, epsilon=epsilon, seed=seed)
  agent = online_dqn.OnlineDQN(env.observation_spec().shape, env.num_actions, config, seed)
  keep_set = set(range(episodes)) if keep is None else {int(i) for i in keep}
  returns = np.zeros(episodes, np.float64)
  lengths = np.zeros(episodes, np.int64)
  kept: list[dict[str, Any]] = []
  bar = None
  if progress:
    from tqdm.auto import tqdm

    bar = tqdm(
      total=episodes,
      desc=f"{task} eps={epsilon:g} seed={seed}",
      unit="ep",
      leave=progress_position is None,
      position=progress_position,
      dynamic_ncols=True,
    )
  start, cpu_start = time.perf_counter(), time.process_time()
  for e in range(episodes):
    timestep = env.reset()
    agent.observe_first(timestep.observation)
    log = e in keep_set
    obs, actions, agent_actions, rewards, discounts = [timestep.observation], [], [], [], []
    ret, n = 0.0, 0
    while True:
      a = agent.act(timestep.observation)
      timestep = env.step(a)
      r = float(timestep.reward)
      d = float(timestep.discount)
      agent.observe(a, r, d, timestep.observation, timestep.last())
      ret += r
      n += 1
      if log:
        obs.append(timestep.observation)
        actions.append(env.last_executed_action)
        agent_actions.append(a)
        rewards.append(r)
        discounts.append(d)
      if timestep.last():
        break
    returns[e], lengths[e] = ret, n
    if log:
      kept.append(_episode_dict(e, obs, actions, agent_actions, rewards, discounts))
    if on_episode is not None:
      on_episode(e, ret)
    if bar is not None:
      bar.update(1)
      if e % 10 == 9 or e == episodes - 1:
        lo = max(0, e - 99)
        bar.set_postfix(
          mean_return_100=f"{returns[lo : e + 1].mean():.2f}",
          eps_greedy=f"{agent.epsilon():.3f}",
          refresh=False,
        )
  wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
  if bar is not None:
    bar.close()
  total_steps = int(lengths.sum())
  stats = {
    "episodes_generated": int(episodes),
    "env_steps": total_steps,
    "learner_updates": int(agent.num_updates),
    "wall_seconds": round(wall, 2),
    "env_steps_per_second": round(total_steps / max(wall, 1e-9), 1),
    # process CPU time (all threads): wall time is unreliable on a shared CPU
    "cpu_seconds": round(cpu, 2),
    "mean_return_all": float(returns.mean()),
    "mean_return_last_100": float(returns[-100:].mean()),
    "mean_episode_length_all": float(lengths.mean()),
    "episode_returns": returns.tolist(),
    "episode_lengths": lengths.tolist(),
  }
  return kept, stats


TRAINING_LOG = "training_episodes.csv"


def write_training_log(path: Path, stats: dict[str, Any], keep: np.ndarray) -> Path:
  """Writes one CSV row per training episode (episode_id, return, length, kept) beside the data."""
  kept = np.zeros(len(stats["episode_returns"]), bool)
  kept[np.asarray(keep, np.int64)] = True
  rows = ["episode_id,episode_return,episode_length,kept"]
  rows += [
    f"{i},{r:g},{n},{int(k)}"
    for i, (r, n, k) in enumerate(zip(stats["episode_returns"], stats["episode_lengths"], kept))
  ]
  out = Path(path) / TRAINING_LOG
  out.write_text("\n".join(rows) + "\n")
  return out


def generate_dataset(
  task: str,
  epsilon: float,
  seed: int,
  out: str | os.PathLike,
  *,
  episodes: int | None = None,
  fraction: float = DEFAULT_FRACTION,
  config: online_dqn.OnlineDQNConfig | None = None,
  overwrite: bool = False,
  progress: bool = True,
  progress_position: int | None = None,
) -> Path:
  """Trains an online DQN on `task` with action noise `epsilon`; writes the kept episodes at `out`.

  Returns the dataset path (written atomically: nothing appears at `out` unless generation ends).
  """

  bsuite_envs.check_task(task)
  epsilon = bsuite_envs.check_epsilon(epsilon)
  fraction = check_fraction(fraction)
  episodes = DEFAULT_EPISODES[task] if episodes is None else int(episodes)
  if episodes < 1:
    raise ConfigError(f"--episodes must be >= 1; found {episodes}")
  config = (config or online_dqn.online_dqn_config(task)).validate()
  out = Path(out)
  if out.exists() and not overwrite:
    raise DatasetError(f"{out}: already exists; pass --overwrite (overwrite=True) or choose another --out")
  obs_shape, num_actions = bsuite_envs.environment_spec(task)
  keep = kept_episode_ids(episodes, fraction, seed)
  kept, stats = run_online_training(
    task,
    epsilon,
    seed,
    episodes=episodes,
    config=config,
    keep=keep,
    progress=progress,
    progress_position=progress_position,
  )
  kept_steps = int(sum(len(ep["steps"]["action"]) - 1 for ep in kept))
  metadata = {
    "generator": "rbve.datasets.bsuite_generation",
    "rbve_version": rbve.__version__,
    "task": task,
    "environment": f"bsuite {task}/0 settings, action noise epsilon={epsilon:g} (uniform action)",
    "epsilon": epsilon,
    "seed": int(seed),
    "agent": "online DQN",
    "agent_config": online_dqn.config_to_dict(config),
    "fraction": fraction,
    "episodes_generated": int(episodes),
    "episodes_kept": len(kept),
    "kept_transitions": kept_steps,
    "observation_shape": list(obs_shape),
    "num_actions": int(num_actions),
    "action_field": "executed action (agent_action holds the agent's choice)",
    "training_log": TRAINING_LOG,
    **{k: v for k, v in stats.items() if k not in _LISTS and k != "episodes_generated"},
  }
  path = write_rlds(
    out,
    kept,
    observation=(obs_shape, np.float32),
    action=np.int64,
    reward=np.float32,
    discount=np.float32,
    step_metadata={"agent_action": np.int64},
    episode_metadata={"episode_id": np.int64, "episode_return": np.float32},
    metadata=metadata,
    name=f"bsuite_{task}",
    overwrite=overwrite,
  )
  # Written after the atomic rename; is_complete() also wants it: a run killed in between redoes it.
  write_training_log(path, stats, keep)
  warm_episode_cache(path)
  return path


def warm_episode_cache(path: str | os.PathLike) -> None:
  """Reads a dataset just written once, here where TensorFlow is loaded, so that the processes that then
  read it with the default options (a study's grid workers, `rbve train`) load its decoded copy without
  TensorFlow (episode_cache; nothing when the cache is off)."""
  if episode_cache.enabled():
    spec.read_spec(path)
    read_episodes(path)


def dataset_relpath(task: str, epsilon: float, seed: int) -> Path:
  """Where a dataset lives below a grid root: <task>/eps<epsilon, 1 decimal>/seed<seed>."""
  return Path(task) / f"eps{float(epsilon):.1f}" / f"seed{int(seed)}"


def cache_root() -> Path:
  """$RBVE_CACHE/datasets, or ~/.cache/rbve/datasets."""
  return caching.cache_home() / "datasets"


def is_complete(path: str | os.PathLike) -> bool:
  """True when `path` holds a finished dataset: its metadata and the training log it names."""

  path = Path(path)
  if not (path / METADATA_FILE).is_file():
    return False
  log = read_metadata(path).get("training_log")
  return log is None or (path / log).is_file()


def remove_stale_temporaries(path: str | os.PathLike) -> list[Path]:
  """Removes the write_rlds temporaries (.<name>.tmp-*) a killed run left beside `path`."""

  path = Path(path)
  if not path.parent.is_dir():
    return []
  stale = sorted(path.parent.glob(f".{path.name}.tmp-*"))
  for p in stale:
    shutil.rmtree(p, ignore_errors=True)
  return stale


def ensure_dataset(
  task: str = "catch",
  epsilon: float = 0.0,
  seed: int = 0,
  fraction: float = DEFAULT_FRACTION,
  root: str | os.PathLike | None = None,
  *,
  progress: bool = True,
) -> Path:
  """The dataset for (task, epsilon, seed, fraction), generated on first use and cached.

  Location: <root>/<task>/eps<E>/seed<S> with root defaulting to cache_root()/bsuite-frac<fraction>.
  """

  fraction = check_fraction(fraction)
  root = Path(root) if root is not None else cache_root() / f"bsuite-frac{fraction:g}"
  path = root / dataset_relpath(task, epsilon, seed)
  if not is_complete(path):
    remove_stale_temporaries(path)
    overwrite = path.exists()  # a directory without metadata is not a finished dataset
    try:
      generate_dataset(task, epsilon, seed, path, fraction=fraction, overwrite=overwrite, progress=progress)
    except (DatasetError, OSError):
      if not is_complete(path):  # another process finishing first is fine; anything else is not
        raise
  found = read_metadata(path).get("fraction")
  if found is not None and abs(float(found) - fraction) > 1e-9:
    raise DatasetError(
      f"{path}: holds fraction={found} but fraction={fraction} was asked for; "
      "pass a root of datasets with that fraction or delete the directory to regenerate"
    )
  return path
