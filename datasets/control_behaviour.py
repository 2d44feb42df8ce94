"""Control-suite behaviour data made as the paper made its bsuite data (appendix C.1; docs/control.md).

1. A behaviour policy is trained online in the noise-free task: rbve.datasets.online_dqn's DQN on the
   joint discretised action space, each of the A action dimensions binned into K values over the action
   bounds (rbve.datasets.action_bins), so K^A discrete actions (3 for cartpole at K = 3, 9 for A = 2).
2. Its parameters are kept at `checkpoints` points of training, evenly spaced in episodes, the last one
   at the end.
3. Each noise level epsilon (default {0, 0.25, 0.5}) gives one dataset: every checkpoint's greedy policy
   plays `episodes_per_checkpoint` episodes with that noise (rbve.datasets.control_generation's model:
   a uniform random action with probability epsilon), and a seeded `fraction` (default 10%) of all those
   episodes is written, in the rlu_control_suite schema. The metadata names the checkpoint of each
   written episode (`episode_checkpoints`) and the training run (returns per training episode).

The settings of `REDUCED` (the default) fit a 2-core machine in minutes per task.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from rbve.datasets import action_bins, online_dqn
from rbve.datasets.bsuite_generation import kept_episode_ids
from rbve.datasets.control_generation import Policy, generate_control_dataset
from rbve.environments import control_envs
from rbve.errors import ConfigError

EPSILONS: tuple[float, ...] = (0.0, 0.25, 0.5)
DEFAULT_FRACTION = 0.1
# The online DQN for 1000-step control episodes: a short replay warm-up and exploration schedule.
REDUCED_DQN = online_dqn.OnlineDQNConfig(
  n_step=5,
  min_replay_size=2_000,
  max_replay_size=200_000,
  epsilon_decay_steps=30_000,
  target_update_period=500,
  steps_per_update=2,
  updates_per_call=8,
)


@dataclasses.dataclass(frozen=True)
class BehaviourSettings:
  """How much is trained and played per task (REDUCED: minutes on 2 cores)."""

  bins: int = 3  # per action dimension
  training_episodes: int = 40
  checkpoints: int = 4
  episodes_per_checkpoint: int = 25
  fraction: float = DEFAULT_FRACTION
  episode_steps: int = control_envs.EPISODE_STEPS
  dqn: online_dqn.OnlineDQNConfig = REDUCED_DQN


REDUCED = BehaviourSettings()


class JointBins:
  """The K^A joint discrete actions of A dimensions binned into K values each (row-major index)."""

  def __init__(self, minimum: np.ndarray, maximum: np.ndarray, bins: int):
    self.values = action_bins.bin_values(minimum, maximum, bins)  # [A, K]
    self.shape = (int(bins),) * int(self.values.shape[0])
    self.num_actions = int(np.prod(self.shape))
    if self.num_actions > 4096:
      raise ConfigError(
        f"{bins} bins per dimension over {len(self.shape)} dimensions give {self.num_actions} "
        f"joint actions; expected at most 4096. Fix: fewer bins"
      )

  def action(self, joint: int) -> np.ndarray:
    """The float32 action vector of joint index `joint`."""
    index = np.asarray(np.unravel_index(int(joint), self.shape), np.int32)
    return action_bins.bin_actions(index, self.values)


@dataclasses.dataclass
class TrainedBehaviour:
  """The online run: the parameters at each checkpoint and the training statistics."""

  bins: JointBins
  checkpoints: list[Any]  # Haiku params per checkpoint
  checkpoint_episodes: list[int]  # training episodes done at each checkpoint
  training_returns: list[float]
  agent: Any  # the OnlineDQN (its q_values apply function scores any checkpoint's params)

  def policy(self, checkpoint: int) -> Policy:
    """The greedy policy of a checkpoint: observation -> float32 action vector."""
    params = self.checkpoints[checkpoint]
    q_values = self.agent.q_values
    return lambda observation: self.bins.action(int(np.argmax(np.asarray(q_values(params, observation[None]))[0])))


def train_behaviour(
  domain: str, task: str, *, seed: int = 0, settings: BehaviourSettings = REDUCED
) -> TrainedBehaviour:
  """Trains the online DQN on the joint bins of `domain`/`task` (noise-free), keeping checkpoints."""
  if settings.checkpoints < 1 or settings.training_episodes < settings.checkpoints:
    raise ConfigError(
      f"checkpoints={settings.checkpoints}, training_episodes={settings.training_episodes}: "
      f"expected 1 <= checkpoints <= training_episodes"
    )
  env = control_envs.ControlEnvironment(domain, task, seed=seed, episode_steps=settings.episode_steps)
  spec = env.action_spec()
  bins = JointBins(spec.minimum, spec.maximum, settings.bins)
  agent = online_dqn.OnlineDQN(env.observation_spec().shape, bins.num_actions, settings.dqn, seed)
  n = settings.training_episodes
  at = sorted({int(round(n * (i + 1) / settings.checkpoints)) for i in range(settings.checkpoints)})
  checkpoints, returns = [], []
  for e in range(n):
    timestep = env.reset()
    agent.observe_first(timestep.observation)
    total = 0.0
    while not timestep.last():
      a = agent.act(timestep.observation)
      timestep = env.step(bins.action(a))
      agent.observe(a, float(timestep.reward), float(timestep.discount), timestep.observation, timestep.last())
      total += float(timestep.reward)
    returns.append(total)
    if e + 1 in at:
      checkpoints.append(_copy(agent.params))
  return TrainedBehaviour(bins, checkpoints, at, returns, agent)


def _copy(params: Any) -> Any:
  """A host copy of Haiku parameters (nested dicts of arrays); the learner donates its own buffers."""
  if hasattr(params, "items"):
    return {k: _copy(v) for k, v in params.items()}
  return np.array(params)


def dataset_name(domain: str, task: str, epsilon: float, seed: int) -> str:
  return f"{control_envs.rlu_config(domain, task)}_eps{epsilon:g}_seed{int(seed)}"


def generate_behaviour_datasets(
  domain: str,
  task: str,
  out_dir: str | os.PathLike | None,
  *,
  seed: int = 0,
  epsilons: Sequence[float] = EPSILONS,
  settings: BehaviourSettings = REDUCED,
  overwrite: bool = False,
  outs: Sequence[str | os.PathLike] | None = None,
) -> list[Path]:
  """Trains the behaviour policy once and writes one dataset per epsilon under `out_dir`
  (`dataset_name(...)` each), or at `outs` (one path per epsilon); returns their paths."""
  if outs is not None and len(outs) != len(epsilons):
    raise ConfigError(f"outs: expected one path per epsilon ({len(epsilons)}), found {len(outs)}")
  if outs is None and out_dir is None:
    raise ConfigError("generate_behaviour_datasets: expected out_dir or outs")
  started = time.perf_counter()
  trained = train_behaviour(domain, task, seed=seed, settings=settings)
  train_seconds = time.perf_counter() - started
  per = settings.episodes_per_checkpoint
  total = per * len(trained.checkpoints)
  keep = kept_episode_ids(total, settings.fraction, seed)
  policies = [trained.policy(c) for c in range(len(trained.checkpoints))]
  d, t = control_envs.split_task(f"{domain}/{task}")
  paths = []
  for i, epsilon in enumerate(epsilons):
    out = Path(outs[i]) if outs is not None else Path(out_dir) / dataset_name(d, t, epsilon, seed)
    meta = {
      "behaviour": "online DQN on joint action bins, checkpoints played greedily with noise",
      "bins_per_dimension": settings.bins,
      "joint_actions": trained.bins.num_actions,
      "training_episodes": settings.training_episodes,
      "checkpoint_episodes": trained.checkpoint_episodes,
      "training_returns": trained.training_returns,
      "episodes_per_checkpoint": per,
      "fraction": settings.fraction,
      "episode_checkpoints": [int(i) // per for i in keep],
      "training_seconds": round(train_seconds, 2),
      "dqn": online_dqn.config_to_dict(settings.dqn),
    }
    paths.append(
      generate_control_dataset(
        d,
        t,
        total,
        out,
        policies=lambda e: policies[e // per],
        policy_name="online DQN checkpoints",
        epsilon=epsilon,
        seed=seed,
        episode_steps=settings.episode_steps,
        keep=keep,
        extra_metadata=meta,
        overwrite=overwrite,
      )
    )
  return paths
