"""Episode -> transition transforms, vectorised over the concatenation of all episodes.

Conventions (RLDS alignment, per episode of L steps, steps 0..L-1, step L-1 = the final observation):
  transition t = 0..L-2 goes from s_t with action a_t; r_t and d_t (dataset discount) follow a_t.
  n-step: m = min(n, L-1-t) rewards are summed (fewer near the end),
    reward   = sum_{u<m} (prod_{v<u} gamma * d_{t+v}) * r_{t+u}
    discount = gamma^m * prod_{u<m} d_{t+u}, and 0 if t+m is the final step of a terminal episode
    next obs = s_{t+m}, next action = a_{t+m} (the final step's stored action when t+m = L-1: RLDS pads it;
               it only matters where the episode is truncated, since a terminal end has discount 0)
    next_action_valid = False exactly there (t+m = L-1 of a truncated episode, discount > 0): no SARSA target
  return_to_go G_t = r_t + gamma * d_t * G_{t+1}, G_{L-1} = 0 (to the episode end, never bootstrapped)
  episode_return = sum_{t<L-1} r_t (undiscounted)
  frame stacking (k): frames s_{t-k+1..t} of the same episode, the first frame repeated at the start.
Indices are global step positions into the concatenated step arrays; no loop runs over steps.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from rbve.datasets.rlds_reader import Episodes
from rbve.errors import ConfigError

_U64 = np.uint64


class TransitionIndex(NamedTuple):
  """Per-transition arrays [T] (indices [T, k]) computed from `Episodes`."""

  obs_index: np.ndarray  # int64 [T, k] global step positions of the stacked frames of s_t, oldest first
  next_obs_index: np.ndarray  # int64 [T, k] same for s_{t+m}
  step: np.ndarray  # int64 [T] global step position of s_t
  action: np.ndarray  # int32
  reward: np.ndarray  # float32
  discount: np.ndarray  # float32
  next_action: np.ndarray  # int32
  next_action_valid: np.ndarray  # bool: False where a_{t+m} is the padding of a truncated end
  return_to_go: np.ndarray  # float32
  episode_return: np.ndarray  # float32
  episode: np.ndarray  # int64 [T] position of the episode in `Episodes`
  local_step: np.ndarray  # int64 [T] t within its episode


class TransitionSettings(NamedTuple):
  """How episodes become transitions: n-step targets and returns with `discount` (times the dataset's),
  `frame_stack` frames per observation, and a seeded `fraction` of the 'episodes' (chosen when reading)
  or of the 'transitions' (`subsample`; `seed`). Built once by a loader (`checked()`), passed down whole."""

  discount: float = 0.99
  n_step: int = 1
  frame_stack: int = 1
  fraction: float = 1.0
  subsample: str = "episodes"
  seed: int = 0

  def checked(self) -> "TransitionSettings":
    check_options(self.discount, self.n_step, self.frame_stack, self.fraction, self.subsample)
    return self

  @property
  def episode_fraction(self) -> float:
    """The fraction of episodes a reader keeps (1 where the subsample is of transitions)."""
    return self.fraction if self.subsample == "episodes" else 1.0


def settings_of(settings: TransitionSettings | None, fields: dict) -> TransitionSettings:
  """`settings` (default TransitionSettings()) with `fields` replaced, checked."""
  base = TransitionSettings() if settings is None else settings
  unknown = sorted(set(fields) - set(TransitionSettings._fields))
  if unknown:
    raise TypeError(f"unexpected keyword argument(s) {unknown}; the settings are {TransitionSettings._fields}")
  return base._replace(**fields).checked()


def check_options(discount: float, n_step: int, frame_stack: int, fraction: float, subsample: str) -> None:
  if not 0.0 <= discount <= 1.0:
    raise ConfigError(f"discount={discount}: expected 0 <= discount <= 1")
  if int(n_step) != n_step or n_step < 1:
    raise ConfigError(f"n_step={n_step}: expected an integer >= 1")
  if int(frame_stack) != frame_stack or frame_stack < 1:
    raise ConfigError(f"frame_stack={frame_stack}: expected an integer >= 1")
  if not 0.0 < fraction <= 1.0:
    raise ConfigError(f"fraction={fraction}: expected 0 < fraction <= 1")
  if subsample not in ("episodes", "transitions"):
    raise ConfigError(f"subsample={subsample!r}: expected 'episodes' or 'transitions'")


def transition_positions(offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(global step t, episode e, local step) of every transition: all steps but each episode's last."""
  lengths = np.diff(offsets)
  counts = np.maximum(lengths - 1, 0)
  episode = np.repeat(np.arange(len(lengths)), counts)
  first = np.concatenate([[0], np.cumsum(counts)])[:-1]
  local = np.arange(int(counts.sum())) - first[episode]
  return offsets[:-1][episode] + local, episode, local


def suffix_linear_scan(b: np.ndarray, a: np.ndarray) -> np.ndarray:
  """y_i = b_i + a_i * y_{i+1} (y_N = 0), in ceil(log2 N) vectorised passes (Hillis-Steele scan).

  Products of a only shrink towards 0 (never divided), so long episodes stay exact up to rounding.
  """
  y = np.asarray(b, np.float64).copy()
  f = np.asarray(a, np.float64).copy()
  shift = 1
  while shift < len(y) and f[:-shift].any():
    y[:-shift] = y[:-shift] + f[:-shift] * y[shift:]
    f[:-shift] = f[:-shift] * f[shift:]
    f[-shift:] = 0.0
    shift *= 2
  return y


def returns_to_go(reward: np.ndarray, discount: np.ndarray, offsets: np.ndarray, gamma: float) -> np.ndarray:
  """G per step: G_t = r_t + gamma d_t G_{t+1} inside each episode, 0 at each final step (float64)."""
  last = offsets[1:] - 1
  b = np.asarray(reward, np.float64).copy()
  a = gamma * np.asarray(discount, np.float64)
  b[last] = 0.0
  a[last] = 0.0  # cuts the scan at episode boundaries
  return suffix_linear_scan(b, a)


def n_step_targets(
  reward: np.ndarray,
  discount: np.ndarray,
  t: np.ndarray,
  last: np.ndarray,
  terminal_end: np.ndarray,
  gamma: float,
  n: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """(reward_n, discount_n, next step) of transitions from global steps t; see the module docstring."""
  m = np.minimum(n, last - t)
  acc = np.zeros(len(t), np.float64)
  weight = np.ones(len(t), np.float64)
  r = np.asarray(reward, np.float64)
  d = np.asarray(discount, np.float64)
  for u in range(n):  # over the backup length n, each pass vectorised over all transitions
    valid = u < m
    i = np.where(valid, t + u, t)
    acc += np.where(valid, weight * r[i], 0.0)
    weight = np.where(valid, weight * gamma * d[i], weight)
  nxt = t + m
  weight = np.where(terminal_end & (nxt == last), 0.0, weight)
  return acc, weight, nxt


def stack_index(step: np.ndarray, start: np.ndarray, k: int) -> np.ndarray:
  """[T, k] frame positions s_{t-k+1..t} clipped at the episode start (first frame repeated)."""
  back = np.arange(k - 1, -1, -1)
  return np.maximum(step[:, None] - back[None, :], start[:, None])


def _splitmix64(x: np.ndarray) -> np.ndarray:
  x = (x + _U64(0x9E3779B97F4A7C15)).astype(_U64)
  x = ((x ^ (x >> _U64(30))) * _U64(0xBF58476D1CE4E5B9)).astype(_U64)
  x = ((x ^ (x >> _U64(27))) * _U64(0x94D049BB133111EB)).astype(_U64)
  return x ^ (x >> _U64(31))


def keep_transitions(episode_id: np.ndarray, local_step: np.ndarray, fraction: float, seed: int) -> np.ndarray:
  """Seeded Bernoulli(fraction) choice of transitions, a pure function of (seed, episode id, step).

  A hash rather than a permutation, so a stream of episode chunks keeps exactly the transitions the
  in-memory path keeps.
  """
  if fraction >= 1.0:
    return np.ones(len(local_step), bool)
  with np.errstate(over="ignore"):
    key = (episode_id.astype(_U64) << _U64(32)) ^ local_step.astype(_U64)
    h = _splitmix64(_splitmix64(key ^ _splitmix64(np.full_like(key, seed, dtype=_U64))))
  return (h >> _U64(11)).astype(np.float64) * 2.0**-53 < fraction


def build_transitions(episodes: Episodes, settings: TransitionSettings | None = None, **fields) -> TransitionIndex:
  """All transitions of `episodes` (or the seeded fraction of them when subsample='transitions'), by
  `settings` (TransitionSettings; `fields` such as frame_stack=4 replace its values).

  Episode subsampling happens when reading (`read_episodes(fraction=...)`), so here fraction only
  applies with subsample='transitions'. Returns and n-step targets are computed on whole episodes first.
  """
  discount, n_step, frame_stack, fraction, subsample, seed = settings_of(settings, fields)
  steps, offsets = episodes.steps, episodes.offsets
  t, episode, local = transition_positions(offsets)
  if subsample == "transitions" and fraction < 1.0:
    keep = keep_transitions(episodes.episode_ids[episode], local, fraction, seed)
    t, episode, local = t[keep], episode[keep], local[keep]
  start, last = offsets[:-1][episode], offsets[1:][episode] - 1
  reward = np.asarray(steps["reward"])
  dataset_discount = np.asarray(steps["discount"])
  terminal = np.asarray(steps["is_terminal"], bool)[offsets[1:] - 1]  # per episode
  g = returns_to_go(reward, dataset_discount, offsets, discount)
  r_n, d_n, nxt = n_step_targets(reward, dataset_discount, t, last, terminal[episode], discount, n_step)
  ep_return = (
    np.add.reduceat(np.where(_final_mask(offsets, len(reward)), 0.0, reward.astype(np.float64)), offsets[:-1])
    if len(reward)
    else np.zeros(0)
  )
  action = np.asarray(steps["action"])
  return TransitionIndex(
    obs_index=stack_index(t, start, frame_stack),
    next_obs_index=stack_index(nxt, start, frame_stack),
    step=t,
    action=action[t].astype(np.int32),
    reward=r_n.astype(np.float32),
    discount=d_n.astype(np.float32),
    next_action=action[nxt].astype(np.int32),
    next_action_valid=(nxt != last) | terminal[episode] | (d_n == 0.0),  # no bootstrap, no a'
    return_to_go=g[t].astype(np.float32),
    episode_return=ep_return[episode].astype(np.float32),
    episode=episode,
    local_step=local,
  )


def _final_mask(offsets: np.ndarray, n: int) -> np.ndarray:
  mask = np.zeros(n, bool)
  mask[offsets[1:] - 1] = True
  return mask


def episode_returns(episodes: Episodes) -> np.ndarray:
  """Undiscounted return of each episode: the sum of its rewards but the final step's padding (float64)."""
  reward = np.asarray(episodes.steps["reward"], np.float64)
  reward = np.where(_final_mask(episodes.offsets, len(reward)), 0.0, reward)
  return np.add.reduceat(reward, episodes.offsets[:-1]) if len(reward) else np.zeros(episodes.num_episodes)
