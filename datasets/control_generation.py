"""Datasets of the rlu_control_suite schema played in dm-control (`rbve dataset control`).

A behaviour policy (uniform random actions, or any callable observation -> action) plays `episodes`
episodes of a control-suite task (rbve.environments.control_envs: 1000 steps, the suite's reward, seeded)
with action noise, and the episodes are written with rbve's RLDS writer in exactly the TFDS
`rlu_control_suite` schema (rbve.datasets.rlu_control.rlu_control_features), so the rlu_control loader
reads these and the RL Unplugged files alike.

Action noise (docs/decisions/0096-control-action-noise.md), from its own seeded stream: every step draws
u ~ U[0, 1), b ~ U(min, max)^A and z ~ N(0, 1)^A, whatever the settings, and executes
    b                                        if u < epsilon      (random replacement, as the bsuite data)
    clip(a + gaussian_std * z, min, max)     otherwise           (a: the policy's action)
so the noise streams stay aligned across settings. The stored action is the executed one (float32, the
value the environment received).

RLDS layout (as TFDS' realignment of the RLU files gives it): step t holds s_t (dict of float32 vectors),
a_t, r_t and the discount d_t that follow a_t; the final step holds s_T, a zero action, reward 0, discount
1 after a time-limit end (0 after a terminal one), is_terminal = (d_{T-1} == 0). Episode fields:
episode_id (0, 1, ...) and timestamp (the episode's first global environment step, so that the files of a
seed are the same on every run). Metadata: task, seed, policy, noise, observation keys, action bounds,
returns.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

import rbve
from rbve.datasets.rlds_writer import METADATA_FILE, read_metadata, write_rlds
from rbve.datasets.rlu_control import TFDS_NAME, rlu_control_features
from rbve.environments import control_envs
from rbve.errors import ConfigError
from rbve.io import atomic_write_json

POLICY_STREAM = 3  # np.random.SeedSequence([seed, 3]): the random policy's draws
NOISE_STREAM = 4  # np.random.SeedSequence([seed, 4]): the action noise
Policy = Callable[[np.ndarray], np.ndarray]


def check_noise(epsilon: float, gaussian_std: float) -> tuple[float, float]:
  epsilon, gaussian_std = float(epsilon), float(gaussian_std)
  if not 0.0 <= epsilon <= 1.0:
    raise ConfigError(f"--epsilon must lie in [0, 1]; found {epsilon}")
  if not gaussian_std >= 0.0:
    raise ConfigError(f"--gaussian-std must be >= 0; found {gaussian_std}")
  return epsilon, gaussian_std


def random_policy(minimum: np.ndarray, maximum: np.ndarray, seed: int) -> Policy:
  """Uniform actions in [minimum, maximum] from the seed's POLICY_STREAM."""
  rng = np.random.default_rng(np.random.SeedSequence([int(seed), POLICY_STREAM]))
  return lambda observation: rng.uniform(minimum, maximum).astype(np.float32)


class ActionNoise:
  """The noise model of the module docstring; `__call__(action) -> executed action` (float32)."""

  def __init__(
    self, minimum: np.ndarray, maximum: np.ndarray, *, epsilon: float = 0.0, gaussian_std: float = 0.0, seed: int = 0
  ):
    self.epsilon, self.gaussian_std = check_noise(epsilon, gaussian_std)
    self._minimum = np.asarray(minimum, np.float32)
    self._maximum = np.asarray(maximum, np.float32)
    self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), NOISE_STREAM]))

  def __call__(self, action: np.ndarray) -> np.ndarray:
    u = self._rng.random()
    b = self._rng.uniform(self._minimum, self._maximum).astype(np.float32)
    z = self._rng.standard_normal(self._minimum.shape)
    if u < self.epsilon:
      return b
    noisy = np.asarray(action, np.float64) + self.gaussian_std * z
    return np.clip(noisy, self._minimum, self._maximum).astype(np.float32)


def observation_sizes(env: control_envs.ControlEnvironment) -> dict[str, int]:
  """Entries per step of each observation key, in the suite's own order (as TFDS' configs list them)."""
  return {k: int(np.prod(v.shape)) for k, v in env.dict_observation_spec().items()}


def play_episode(
  env: control_envs.ControlEnvironment, policy: Policy, noise: ActionNoise, episode_id: int, timestamp: int
) -> dict[str, Any]:
  """One episode in the rlu_control_suite layout (see the module docstring)."""
  sizes = observation_sizes(env)
  observations: dict[str, list] = {k: [] for k in sizes}
  actions, rewards, discounts = [], [], []

  def record(dict_observation):
    for k in sizes:
      observations[k].append(np.asarray(dict_observation[k], np.float32).reshape(sizes[k]))

  timestep = env.reset()
  record(env.last_dict_observation)
  while not timestep.last():
    executed = noise(policy(timestep.observation))
    timestep = env.step(executed)
    actions.append(env.last_action)
    rewards.append(timestep.reward)
    discounts.append(timestep.discount)
    record(env.last_dict_observation)
  t = len(actions)
  last_discount = float(discounts[-1]) if t else 1.0
  idx = np.arange(t + 1)
  steps = {
    "observation": {k: np.stack(v) for k, v in observations.items()},
    "action": np.concatenate([np.stack(actions), np.zeros((1,) + actions[0].shape, np.float32)])
    if t
    else np.zeros((1,) + env.action_spec().shape, np.float32),
    "reward": np.asarray(list(rewards) + [0.0], np.float32),
    "discount": np.asarray(list(discounts) + [0.0 if last_discount == 0.0 else 1.0], np.float32),
    "is_first": idx == 0,
    "is_last": idx == t,
    "is_terminal": (idx == t) & (last_discount == 0.0),
  }
  return {"steps": steps, "episode_id": np.int64(episode_id), "timestamp": np.int64(timestamp)}


def generate_control_dataset(
  domain: str,
  task: str,
  episodes: int,
  out: str | os.PathLike,
  *,
  policy: str | Policy = "random",
  policy_name: str | None = None,
  epsilon: float = 0.0,
  gaussian_std: float = 0.0,
  seed: int = 0,
  episode_steps: int = control_envs.EPISODE_STEPS,
  overwrite: bool = False,
  progress: bool = False,
  policies: Callable[[int], Policy] | None = None,
  keep: Sequence[int] | None = None,
  extra_metadata: Mapping[str, Any] | None = None,
) -> Path:
  """Plays `episodes` episodes of `domain`/`task` and writes them at `out` (rlu_control_suite schema).

  Args:
    policy: 'random' (uniform in the action bounds) or a callable flat observation -> action.
    policy_name: how the metadata names a callable policy (e.g. the checkpoint it came from).
    epsilon, gaussian_std: the action noise of the module docstring.
    seed: of the environment (control_envs), the random policy and the noise (independent streams).
    episode_steps: the episode length (the protocol's 1000 unless a test shortens it).
    policies: episode index -> the policy of that episode (e.g. a checkpoint per block of episodes),
      in place of `policy`.
    keep: the indices of the episodes written (all when None); the others are played all the same, so
      the environment and noise streams are those of the whole run. Written episodes keep their index
      as episode_id.
    extra_metadata: more JSON fields for rbve_metadata.json.
  """
  if int(episodes) != episodes or episodes < 1:
    raise ConfigError(f"--episodes must be an integer >= 1; found {episodes}")
  epsilon, gaussian_std = check_noise(epsilon, gaussian_std)
  env = control_envs.ControlEnvironment(domain, task, seed=seed, episode_steps=episode_steps)
  spec = env.action_spec()
  if policies is not None:
    name = policy_name or "per episode"
    act = None
  elif isinstance(policy, str):
    if policy != "random":
      raise ConfigError(f"--policy {policy!r}: expected 'random' or a callable observation -> action")
    name = "random"
    act = random_policy(spec.minimum, spec.maximum, seed)
  else:
    name = policy_name or getattr(policy, "__name__", "callable")
    act = policy
  noise = ActionNoise(spec.minimum, spec.maximum, epsilon=epsilon, gaussian_std=gaussian_std, seed=seed)
  returns: list[float] = []
  kept = None if keep is None else {int(i) for i in keep}
  if kept is not None and (not kept or min(kept) < 0 or max(kept) >= episodes):
    raise ConfigError(f"keep: expected episode indices in [0, {episodes}), at least one; found {sorted(kept)[:5]}")
  started = time.perf_counter()

  def episode_stream() -> Iterator[dict[str, Any]]:
    bar = _progress(episodes, progress)
    for e in range(int(episodes)):
      ep = play_episode(env, act if policies is None else policies(e), noise, e, e * episode_steps)
      returns.append(float(np.sum(ep["steps"]["reward"][:-1], dtype=np.float64)))
      if bar is not None:
        bar.update(1)
      if kept is None or e in kept:
        yield ep
    if bar is not None:
      bar.close()

  sizes = observation_sizes(env)
  config = control_envs.rlu_config(env.domain, env.task)
  metadata = {
    "task": f"{env.domain}/{env.task}",
    "domain": env.domain,
    "config": config,
    "seed": int(seed),
    "policy": name,
    "epsilon": epsilon,
    "gaussian_std": gaussian_std,
    "episode_steps": int(episode_steps),
    "observation_keys": env.observation_keys,
    "observation_sizes": sizes,
    "action_minimum": spec.minimum.tolist(),
    "action_maximum": spec.maximum.tolist(),
    "schema": f"{TFDS_NAME} (tensorflow_datasets.rl_unplugged.rlu_control_suite)",
    "rbve_version": rbve.__version__,
  }
  path = write_rlds(
    out,
    episode_stream(),
    metadata=metadata,
    name=TFDS_NAME,
    overwrite=overwrite,
    **rlu_control_features(sizes, spec.shape[0]),
  )
  meta = read_metadata(path)  # the returns are known once every episode is written
  meta.update(extra_metadata or {})
  meta.update(
    episodes_played=int(episodes),
    episode_returns=returns,
    mean_return=float(np.mean(returns)),
    wall_seconds=round(time.perf_counter() - started, 3),
  )
  if kept is not None:
    ids = sorted(kept)
    meta.update(kept_episode_ids=ids, mean_return_kept=float(np.mean([returns[i] for i in ids])))
  atomic_write_json(Path(path) / METADATA_FILE, meta, indent=2, sort_keys=True)
  return Path(path)


def _progress(total: int, enabled: bool):
  if not enabled:
    return None
  from tqdm import tqdm

  return tqdm(total=total, unit="episode")
