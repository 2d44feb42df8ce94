"""TransitionStore: frames stored once, transitions as int32 indices into them; `load_transitions`.

Memory: the observation of every step is kept once (`frames`, stored dtype, e.g. uint8 84x84x1). A
transition holds `obs_index[T, k]` and `next_obs_index[T, k]` (k = frame_stack) into `frames`; stacked
observations exist only in a gathered batch (numpy here, `jnp.take` inside jit for `DeviceStore`).
Stacking concatenates the k frames, oldest first, along the last axis: (84, 84, 1) -> (84, 84, k),
(6,) -> (6 * k,).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, NamedTuple

import numpy as np

from rbve.datasets import transforms
from rbve.datasets.rlds_reader import REQUIRED_STEP_FIELDS, Episodes, read_episodes
from rbve.environments.observation_keys import flatten_observation
from rbve.errors import DatasetError
from rbve.types import Transitions


class ObservationSpec(NamedTuple):
  shape: tuple[int, ...]
  dtype: np.dtype


def canonical_dtype(dtype: np.dtype) -> np.dtype:
  """The dtype a batch carries (what JAX keeps without x64): 64-bit numbers become 32-bit."""
  dtype = np.dtype(dtype)
  return {
    np.dtype(np.float64): np.dtype(np.float32),
    np.dtype(np.int64): np.dtype(np.int32),
    np.dtype(np.uint64): np.dtype(np.uint32),
  }.get(dtype, dtype)


def stack_frames(frames_at_index: Any, xp: Any = np) -> Any:
  """[B, k, *frame] -> [B, *frame[:-1], k * frame[-1]] (concatenation along the last axis, oldest first)."""
  b, k = frames_at_index.shape[:2]
  frame = frames_at_index.shape[2:]
  moved = xp.moveaxis(frames_at_index, 1, -2)  # [B, *frame[:-1], k, frame[-1]]
  return moved.reshape((b,) + tuple(frame[:-1]) + (k * frame[-1],))


def stacked_shape(frame_shape: tuple[int, ...], k: int) -> tuple[int, ...]:
  return tuple(frame_shape[:-1]) + (k * frame_shape[-1],)


@dataclasses.dataclass(frozen=True, eq=False)
class TransitionStore:
  """Transitions of an RLDS source with frames stored once; see the module docstring.

  Per-transition arrays have a leading axis T. `step_extras` holds any non-standard step field at s_t
  (e.g. 'executed_action'), `episode_fields` the episode-level fields [E] (e.g. 'checkpoint_id'),
  indexed per transition by `episode_index`.
  """

  frames: np.ndarray  # [F, *frame_shape]
  obs_index: np.ndarray  # int32 [T, k]
  next_obs_index: np.ndarray  # int32 [T, k]
  action: np.ndarray  # int32 [T]
  reward: np.ndarray  # float32 [T]
  discount: np.ndarray  # float32 [T]
  next_action: np.ndarray  # int32 [T]
  next_action_valid: np.ndarray  # bool [T] (see Transitions)
  return_to_go: np.ndarray  # float32 [T]
  episode_return: np.ndarray  # float32 [T]
  episode_index: np.ndarray  # int32 [T] position in episode_fields / episode_ids
  step_index: np.ndarray  # int32 [T] t within its episode
  episode_ids: np.ndarray  # int64 [E] position of each episode in the source split
  episode_fields: dict[str, np.ndarray]
  step_extras: dict[str, np.ndarray]
  num_actions: int
  source: str = ""
  metadata: dict[str, Any] = dataclasses.field(default_factory=dict)
  options: dict[str, Any] = dataclasses.field(default_factory=dict)

  def __len__(self) -> int:
    return int(self.action.shape[0])

  @property
  def frame_stack(self) -> int:
    return int(self.obs_index.shape[1])

  @property
  def observation_spec(self) -> ObservationSpec:
    """Shape and dtype of one (stacked) observation."""
    return ObservationSpec(stacked_shape(self.frames.shape[1:], self.frame_stack), self.frames.dtype)

  @property
  def nbytes(self) -> int:
    arrays = [getattr(self, f.name) for f in dataclasses.fields(self)]
    return int(
      sum(a.nbytes for a in arrays if isinstance(a, np.ndarray)) + sum(a.nbytes for a in self.step_extras.values())
    )

  def gather(self, index: np.ndarray) -> Transitions:
    """Transitions at `index` [B] as numpy arrays, frames stacked now."""
    index = np.asarray(index)
    return Transitions(
      observation=stack_frames(self.frames[self.obs_index[index]]),
      action=self.action[index],
      reward=self.reward[index],
      discount=self.discount[index],
      next_observation=stack_frames(self.frames[self.next_obs_index[index]]),
      next_action=self.next_action[index],
      return_to_go=self.return_to_go[index],
      episode_return=self.episode_return[index],
      next_action_valid=self.next_action_valid[index],
    )

  def materialize(self) -> Transitions:
    """Every transition with stacked observations (k copies of each frame: small data only)."""
    return self.gather(np.arange(len(self)))

  @classmethod
  def from_episodes(
    cls,
    episodes: Episodes,
    settings: transforms.TransitionSettings | None = None,
    *,
    num_actions: int | None = None,
    **fields: Any,
  ) -> "TransitionStore":
    """Builds the store from validated `Episodes` by `settings` (transforms.TransitionSettings; `fields`
    such as frame_stack=4 replace its values; see `transforms.build_transitions`)."""
    settings = transforms.settings_of(settings, fields)
    fraction, subsample = settings.fraction, settings.subsample
    idx = transforms.build_transitions(episodes, settings)
    observation = episodes.steps["observation"]
    if isinstance(observation, dict):  # a dict observation: one vector per step (observation_keys' order)
      observation = flatten_observation(observation, episodes.source)
    observation = np.asarray(observation)
    obs_index, next_obs_index = idx.obs_index, idx.next_obs_index
    if subsample == "transitions" and fraction < 1.0:  # keep only the frames still referenced
      used = np.unique(np.concatenate([obs_index.ravel(), next_obs_index.ravel()]))
      observation = observation[used]
      obs_index = np.searchsorted(used, obs_index)
      next_obs_index = np.searchsorted(used, next_obs_index)
    frames = observation.astype(canonical_dtype(observation.dtype), copy=False)
    if len(frames) >= 2**31:
      raise DatasetError(
        f"{episodes.source}: {len(frames)} frames exceed the int32 index range; "
        f"expected fewer than 2**31. Fix: pass fraction= or split the dataset"
      )
    extras = {k: v[idx.step] for k, v in episodes.steps.items() if k not in REQUIRED_STEP_FIELDS and k != "is_first"}
    if num_actions is None:
      num_actions = _num_actions(episodes)
    return cls(
      frames=frames,
      obs_index=obs_index.astype(np.int32),
      next_obs_index=next_obs_index.astype(np.int32),
      action=idx.action,
      reward=idx.reward,
      discount=idx.discount,
      next_action=idx.next_action,
      next_action_valid=idx.next_action_valid,
      return_to_go=idx.return_to_go,
      episode_return=idx.episode_return,
      episode_index=idx.episode.astype(np.int32),
      step_index=idx.local_step.astype(np.int32),
      episode_ids=episodes.episode_ids,
      episode_fields=dict(episodes.episode_fields),
      step_extras=extras,
      num_actions=int(num_actions),
      source=episodes.source,
      metadata=dict(episodes.metadata),
      options=settings._asdict(),
    )


def _num_actions(episodes: Episodes) -> int:
  """metadata['num_actions'] if given, else 1 + the largest action taken (final-step padding ignored)."""
  if "num_actions" in episodes.metadata:
    return int(episodes.metadata["num_actions"])
  action = np.asarray(episodes.steps["action"])
  mask = np.ones(len(action), bool)
  mask[episodes.offsets[1:] - 1] = False
  return int(action[mask].max()) + 1 if mask.any() else 0


def load_store(
  source: str | os.PathLike,
  *,
  discount: float = 0.99,
  n_step: int = 1,
  frame_stack: int = 1,
  fraction: float = 1.0,
  subsample: str = "episodes",
  seed: int = 0,
  data_dir: str | os.PathLike | None = None,
  split: str = "train",
) -> TransitionStore:
  """Reads an RLDS source (TFDS directory or registered name) into a `TransitionStore`.

  fraction < 1 keeps a seeded fraction of the episodes (subsample='episodes', chosen before reading,
  so the others are never decoded) or of the transitions (subsample='transitions', a seeded Bernoulli
  choice made after returns and n-step targets were computed on whole episodes).
  """
  settings = transforms.TransitionSettings(discount, n_step, frame_stack, fraction, subsample, seed).checked()
  episodes = read_episodes(source, data_dir=data_dir, split=split, fraction=settings.episode_fraction, seed=seed)
  store = TransitionStore.from_episodes(episodes, settings)
  if len(store) == 0:
    raise DatasetError(
      f"{episodes.source}: has no transitions ({episodes.num_episodes} episodes of one step "
      f"each, or fraction={fraction} kept none); expected at least one. Fix: use a larger "
      f"dataset or fraction"
    )
  return store


def load_transitions(
  source: str | os.PathLike,
  *,
  discount: float = 0.99,
  n_step: int = 1,
  frame_stack: int = 1,
  fraction: float = 1.0,
  subsample: str = "episodes",
  seed: int = 0,
  data_dir: str | os.PathLike | None = None,
  split: str = "train",
) -> Transitions:
  """Every transition of an RLDS source as numpy `Transitions` (see `load_store` and `transforms`)."""
  return load_store(
    source,
    discount=discount,
    n_step=n_step,
    frame_stack=frame_stack,
    fraction=fraction,
    subsample=subsample,
    seed=seed,
    data_dir=data_dir,
    split=split,
  ).materialize()
