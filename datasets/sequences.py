"""RLDS episodes -> sequence batches for recurrent agents (offline R2D2, recurrent B/BR/CQL/BC).

A row of a sequence batch is one contiguous piece of ONE episode, `L` steps long:
  * whole episodes (`sequence_length=None`): row = the full episode s_0..s_T, padded to `pad_to` steps;
  * chunks (`sequence_length=L`): rows start at steps 0, p, 2p, ... (p = `period`, default
    L - 1 - burn_in, so every transition is trained exactly once) and span L steps; the first `burn_in`
    steps of a chunk that does not start at the episode start only warm up the recurrent state
    (mask 0). A chunk starting at s_0 has nothing to warm up: its state starts exactly as it does online.

Per step t of a row (RLDS alignment: step t holds s_t, a_t and the r_t, d_t that followed a_t):
  observation   s_t (stored dtype: uint8 frames stay uint8)
  action        a_t (int32; padding 0)
  reward        r_t, discount d_t: the dataset's (d_t = 0 when s_{t+1} is terminal; padding 0)
  prev_action   a_{t-1}, prev_reward r_{t-1}: the network's extra inputs, 0 at the episode start
                (step fields 'prev_action' / 'prev_reward' in the episodes, if present, are used instead)
  is_first      True at s_0: the recurrent state is reset to its initial value before step t
  valid         s_t is a real observation (False on padding)
  mask          1.0 where the transition from s_t is trained: valid, s_{t+1} inside the row, not burn-in
  return_to_go  G^B(s_t): G_t = r_t + gamma d_t G_{t+1} to the end of the EPISODE (not of the row),
                as on the transition path (rbve.datasets.transforms.returns_to_go)
  episode_return  undiscounted return of the episode (repeated along the row)
  n-step components (n = `n_step`, the paper's 5 for DeepMind Lab), with m = min(n, last - t) and
  `last` the row's last valid step:
    n_step_return    R_t = sum_{k<m} gamma^k (prod_{j<k} d_{t+j}) r_{t+k}
    n_step_discount  Gamma_t = gamma^m prod_{j<m} d_{t+j}  (0 once a terminal step is crossed)
    bootstrap_index  t + m: the step of the row whose value bootstraps the target
    bootstrap_action_valid  False where Gamma_t > 0 and s_{t+m} is the final observation of a
                     truncated episode: its stored action is RLDS padding, so a SARSA target there has no
                     dataset action (the SARSA loss leaves such steps out of its TD term)
  so that a target is R_t + Gamma_t * Q'(s_{t+m}, .) (see rbve.agents.sequence_losses). Near the row end
  the backup is truncated to the steps that remain, as rlax.n_step_bootstrapped_returns does.

Storage mirrors the transition path: observation frames are stored once (`SequenceStore.frames`, with
frame 0 an all-zero padding frame) and rows hold int32 indices into them, so chunks that overlap do not
copy frames. `device_sequence_store(store).sample(key, batch_size)` gathers rows inside jit;
`sequence_iterator` streams numpy batches for datasets that do not fit in memory.
"""

from __future__ import annotations

import dataclasses
import os
import queue
import threading
from typing import Any, Callable, Iterable, Iterator, Mapping, NamedTuple, Sequence

import numpy as np

from rbve.datasets import rlds_reader, transforms
from rbve.datasets import store as store_lib
from rbve.datasets.rlds_reader import Episodes, read_episodes, validate_episodes
from rbve.datasets.store import ObservationSpec, canonical_dtype
from rbve.errors import ConfigError, DatasetError

DEFAULT_N_STEP = 5
DEFAULT_DISCOUNT = 0.997  # the paper's DeepMind Lab discount (table 6)

# Per-step fields of a row other than the observation, in `Sequences` order.
STEP_FIELDS = (
  "action",
  "reward",
  "discount",
  "prev_action",
  "prev_reward",
  "is_first",
  "valid",
  "mask",
  "return_to_go",
  "episode_return",
  "n_step_return",
  "n_step_discount",
  "bootstrap_index",
)


class Sequences(NamedTuple):
  """A batch of sequences [B, T, ...] (numpy or jax arrays); field semantics in the module docstring."""

  observation: Any
  action: Any
  reward: Any
  discount: Any
  prev_action: Any
  prev_reward: Any
  is_first: Any
  valid: Any
  mask: Any
  return_to_go: Any
  episode_return: Any
  n_step_return: Any
  n_step_discount: Any
  bootstrap_index: Any
  bootstrap_action_valid: Any = None  # None (hand-built batches): valid everywhere

  @property
  def batch_size(self) -> int:
    return int(np.shape(self.action)[0])

  @property
  def sequence_length(self) -> int:
    return int(np.shape(self.action)[1])


# --------------------------------------------------------------------------------------------------
# n-step components and returns (numpy; rbve.agents.sequence_losses has the same in jax.numpy).


def n_step_components(
  reward: np.ndarray, discount: np.ndarray, last: np.ndarray, n: int, gamma: float, xp: Any = np
) -> tuple[Any, Any, Any]:
  """Truncated n-step return, bootstrap factor and bootstrap index of every step of every row.

  reward, discount [..., L]; last [...] int: the last valid step of each row. With m = min(n, last - t)
  (0 at and after `last`):
    R_t = sum_{k<m} gamma^k prod_{j<k} d_{t+j} r_{t+k};  Gamma_t = gamma^m prod_{j<m} d_{t+j} (0 if m = 0);
    index_t = t + m.
  `xp` is numpy or jax.numpy; n is a static Python int >= 1.
  """
  length = reward.shape[-1]
  steps = xp.arange(length)
  m = xp.clip(xp.asarray(last)[..., None] - steps, 0, n)
  ret = xp.zeros(reward.shape, reward.dtype)
  acc = xp.ones(reward.shape, reward.dtype)
  pad = [(0, 0)] * (reward.ndim - 1)
  for k in range(min(n, length)):  # k >= length is never active (m <= length - 1)
    r_k = xp.pad(reward[..., k:], pad + [(0, k)])
    d_k = xp.pad(discount[..., k:], pad + [(0, k)])
    active = k < m
    ret = ret + xp.where(active, acc * r_k, 0.0)
    acc = xp.where(active, acc * gamma * d_k, acc)
  gamma_t = xp.where(m > 0, acc, 0.0).astype(reward.dtype)
  index = (steps + m).astype(np.int32)
  return ret.astype(reward.dtype), gamma_t, index


# --------------------------------------------------------------------------------------------------
# Episodes -> rows.


@dataclasses.dataclass(frozen=True)
class SequenceConfig:
  """How episodes become rows.

  sequence_length: None = whole episodes padded to `pad_to` steps; else chunk length L (steps) >= 2.
  burn_in: warm-up steps at the start of a chunk that does not start at s_0 (chunks only).
  period: chunk start spacing; default L - 1 - burn_in (every transition trained exactly once).
  pad_to: whole-episode row length in steps (final observation included); None = the longest episode
    of the dataset (materialised stores); the streaming iterator needs it (one shape, one compilation).
  n_step, discount: the n-step backup (paper: 5 and 0.997 for DeepMind Lab); discount also sets G^B.
  """

  sequence_length: int | None = None
  burn_in: int = 0
  period: int | None = None
  pad_to: int | None = None
  n_step: int = DEFAULT_N_STEP
  discount: float = DEFAULT_DISCOUNT

  def __post_init__(self):
    if int(self.n_step) != self.n_step or self.n_step < 1:
      raise ConfigError(f"sequences: n_step={self.n_step}: expected an integer >= 1")
    if not 0.0 <= self.discount <= 1.0:
      raise ConfigError(f"sequences: discount={self.discount}: expected 0 <= discount <= 1")
    if self.burn_in < 0:
      raise ConfigError(f"sequences: burn_in={self.burn_in}: expected >= 0")
    if self.sequence_length is None:
      if self.burn_in or self.period is not None:
        raise ConfigError(
          "sequences: burn_in and period apply to chunks; set sequence_length=L, or leave "
          "them out for whole episodes (which start from the exact initial state)"
        )
      if self.pad_to is not None and self.pad_to < 2:
        raise ConfigError(f"sequences: pad_to={self.pad_to}: expected >= 2 steps (one transition)")
    else:
      if self.sequence_length < 2:
        raise ConfigError(f"sequences: sequence_length={self.sequence_length}: expected >= 2 steps")
      if self.burn_in > self.sequence_length - 2:
        raise ConfigError(
          f"sequences: burn_in={self.burn_in} leaves no trained transition in chunks of "
          f"{self.sequence_length} steps; expected burn_in <= sequence_length - 2"
        )
      if self.chunk_period < 1:
        raise ConfigError(f"sequences: period={self.period}: expected >= 1")

  @property
  def chunk_period(self) -> int:
    assert self.sequence_length is not None
    return self.period if self.period is not None else self.sequence_length - 1 - self.burn_in


def sequence_rows(episodes: Episodes, config: SequenceConfig) -> tuple[np.ndarray, Sequences]:
  """Rows of `episodes` (vectorised over all episodes and rows).

  Returns (step [N, L] global step positions into `episodes.steps`, -1 on padding; `Sequences` whose
  observation field is left None and whose other fields are [N, L]).
  """
  offsets = episodes.offsets
  lengths = episodes.lengths
  if np.any(lengths < 2):
    e = int(np.flatnonzero(lengths < 2)[0])
    raise DatasetError(
      f"{episodes.describe(e)}: expected at least 2 steps (one transition), found "
      f"{int(lengths[e])}. Fix: drop one-step episodes before writing"
    )
  gamma = float(config.discount)
  num_steps = int(offsets[-1])
  first, last = offsets[:-1], offsets[1:] - 1
  action = np.asarray(episodes.steps["action"]).astype(np.int64)
  reward = np.asarray(episodes.steps["reward"], np.float32).copy()
  discount = np.asarray(episodes.steps["discount"], np.float32).copy()
  reward[last] = 0.0  # RLDS: the final step's action/reward/discount are padding
  discount[last] = 0.0
  terminal = np.zeros(len(last), bool)
  if "is_terminal" in episodes.steps:  # a terminal s_T is never bootstrapped from
    terminal = np.asarray(episodes.steps["is_terminal"], bool)[last]
    discount[last[terminal] - 1] = 0.0
  padded_action = np.zeros(num_steps, bool)  # the stored action is padding where a backup may use it
  padded_action[last[~terminal]] = True
  mid = np.ones(num_steps, bool)
  mid[last] = False
  if np.any(action[mid] < 0):
    raise DatasetError(
      f"{episodes.source}: negative action {int(action[mid].min())}; expected action "
      "indices >= 0. Fix: store discrete actions as 0..A-1"
    )
  is_start = np.zeros(num_steps, bool)
  is_start[first] = True
  if "prev_action" in episodes.steps:  # the dataset's own (e.g. RLU DMLab's last_action)
    prev_action = np.asarray(episodes.steps["prev_action"]).astype(np.int64)
  else:
    prev_action = np.where(is_start, 0, np.roll(action, 1))
  if "prev_reward" in episodes.steps:
    prev_reward = np.asarray(episodes.steps["prev_reward"], np.float32)
  else:
    prev_reward = np.where(is_start, 0.0, np.roll(reward, 1)).astype(np.float32)
  rtg = transforms.returns_to_go(reward, discount, offsets, gamma).astype(np.float32)
  ep_return = np.add.reduceat(reward.astype(np.float64), first).astype(np.float32)

  if config.sequence_length is None:
    length = config.pad_to if config.pad_to is not None else int(lengths.max())
    too_long = np.flatnonzero(lengths > length)
    if too_long.size:
      e = int(too_long[0])
      raise DatasetError(
        f"{episodes.describe(e)}: does not fit rows of pad_to={length} steps "
        f"({too_long.size} such episodes). Fix: raise pad_to or use chunks "
        "(sequence_length=...)"
      )
    row_episode = np.arange(len(lengths))
    row_start = np.zeros(len(lengths), np.int64)
  else:
    length = config.sequence_length
    period = config.chunk_period
    counts = (lengths - 2) // period + 1  # starts 0, p, 2p, ... below the last transition T - 1
    row_episode = np.repeat(np.arange(len(lengths)), counts)
    row_first = np.concatenate([[0], np.cumsum(counts)])[:-1]
    row_start = (np.arange(int(counts.sum())) - row_first[row_episode]) * period
  burn = np.where(row_start > 0, config.burn_in, 0)
  row_length = lengths[row_episode]
  keep = row_start + burn < row_length - 1  # a transition remains after burn-in
  row_episode, row_start, burn, row_length = (x[keep] for x in (row_episode, row_start, burn, row_length))

  pos = np.arange(length)
  local = row_start[:, None] + pos[None, :]
  valid = local < row_length[:, None]
  row_last = np.minimum(row_start + length, row_length) - 1 - row_start  # last valid position
  step = np.where(valid, first[row_episode][:, None] + local, -1)
  safe = np.maximum(step, 0)

  def take(x, dtype):
    return np.where(valid, x[safe], 0).astype(dtype)

  r = take(reward, np.float32)
  d = take(discount, np.float32)
  n_ret, n_disc, boot = n_step_components(r, d, row_last, config.n_step, gamma)
  boot_step = np.take_along_axis(safe, boot.astype(np.int64), axis=1)
  boot_valid = ~(valid & (n_disc > 0) & padded_action[boot_step])
  rows = Sequences(
    observation=None,
    action=take(action, np.int32),
    reward=r,
    discount=d,
    prev_action=take(prev_action, np.int32),
    prev_reward=take(prev_reward, np.float32),
    is_first=valid & (local == 0),
    valid=valid,
    mask=(valid & (pos[None, :] < row_last[:, None]) & (pos[None, :] >= burn[:, None])).astype(np.float32),
    return_to_go=take(rtg, np.float32),
    episode_return=np.where(valid, ep_return[row_episode][:, None], 0.0).astype(np.float32),
    n_step_return=n_ret.astype(np.float32),
    n_step_discount=n_disc.astype(np.float32),
    bootstrap_index=boot.astype(np.int32),
    bootstrap_action_valid=boot_valid,
  )
  return step, rows


def as_episodes(
  episodes: Episodes | Iterable[Mapping[str, Any]], source: str = "episodes", validate: bool = True
) -> Episodes:
  """`Episodes` from episode dicts (the layout write_rlds takes), validated by the shared reader's checks."""
  if not isinstance(episodes, Episodes):
    episodes = Episodes.concatenate(source, list(episodes))
  if validate:
    validate_episodes(episodes)
  return episodes


# --------------------------------------------------------------------------------------------------
# Materialised store (numpy) and its device-resident twin.


@dataclasses.dataclass(frozen=True, eq=False)
class SequenceStore:
  """Rows of sequences with observation frames stored once.

  frames [F, ...] (frames[0] is an all-zero padding frame; stored dtype); steps: a `Sequences` whose
  `observation` holds int32 frame indices [N, L] and whose other fields are the rows' arrays [N, L].
  """

  frames: np.ndarray
  steps: Sequences
  config: SequenceConfig
  num_actions: int
  source: str = ""
  metadata: dict[str, Any] = dataclasses.field(default_factory=dict)

  def __len__(self) -> int:
    return int(self.steps.action.shape[0])

  @property
  def sequence_length(self) -> int:
    return int(self.steps.action.shape[1])

  @property
  def observation_spec(self) -> ObservationSpec:
    """Shape and dtype of one observation (one step)."""
    return ObservationSpec(tuple(self.frames.shape[1:]), self.frames.dtype)

  @property
  def num_transitions(self) -> int:
    """Trained transitions (mask = 1) over all rows."""
    return int(np.sum(self.steps.mask))

  def gather(self, rows: Sequence[int] | np.ndarray) -> Sequences:
    """Rows `rows` [B] as numpy `Sequences` [B, L, ...]."""
    rows = np.asarray(rows)
    steps = Sequences(*(x[rows] for x in self.steps))
    return steps._replace(observation=self.frames[steps.observation])

  def materialize(self) -> Sequences:
    return self.gather(np.arange(len(self)))

  @classmethod
  def from_episodes(
    cls, episodes: Episodes, config: SequenceConfig | None = None, *, num_actions: int | None = None
  ) -> "SequenceStore":
    config = config or SequenceConfig()
    step, rows = sequence_rows(episodes, config)
    observation = np.asarray(episodes.steps["observation"])
    frames = np.concatenate([np.zeros((1,) + observation.shape[1:], observation.dtype), observation])
    frames = frames.astype(canonical_dtype(frames.dtype), copy=False)
    if len(frames) >= 2**31:
      raise DatasetError(
        f"{episodes.source}: {len(frames)} frames exceed the int32 index range; expected "
        "fewer than 2**31. Fix: pass fraction= or stream (sequence_iterator)"
      )
    steps = rows._replace(observation=(step + 1).astype(np.int32))  # padding (-1) -> the zero frame
    if num_actions is None:
      num_actions = store_lib._num_actions(episodes)
    if len(rows.action) and int(rows.action.max()) >= num_actions:
      raise DatasetError(
        f"{episodes.source}: action {int(rows.action.max())} out of range for "
        f"num_actions={num_actions}. Fix: pass the right num_actions"
      )
    return cls(frames, steps, config, int(num_actions), episodes.source, dict(episodes.metadata))


class DeviceSequenceStore(NamedTuple):
  """A `SequenceStore` as jax arrays (a pytree): frames [F, ...] and steps (observation = indices)."""

  frames: Any
  steps: Sequences

  def __len__(self) -> int:
    return int(self.steps.action.shape[0])

  @property
  def size(self) -> int:
    return len(self)

  def sample(self, key, batch_size: int) -> Sequences:
    """`batch_size` rows uniformly with replacement; pure, jit/vmap-safe. -> Sequences [B, L, ...]."""
    import jax

    rows = jax.random.randint(key, (batch_size,), 0, len(self))
    steps = jax.tree_util.tree_map(lambda x: x[rows], self.steps)
    return steps._replace(observation=self.frames[steps.observation])


def device_sequence_store(store: SequenceStore, device: Any = None) -> DeviceSequenceStore:
  """Puts a `SequenceStore` on the accelerator (frames stay in their stored dtype)."""
  import jax

  def put(x):
    return jax.device_put(x, device)

  return DeviceSequenceStore(put(store.frames), Sequences(*(put(x) for x in store.steps)))


def load_sequences(
  source: str | os.PathLike | Episodes | Iterable[Mapping[str, Any]],
  *,
  sequence_length: int | None = None,
  burn_in: int = 0,
  period: int | None = None,
  pad_to: int | None = None,
  n_step: int = DEFAULT_N_STEP,
  discount: float = DEFAULT_DISCOUNT,
  fraction: float = 1.0,
  seed: int = 0,
  num_actions: int | None = None,
  data_dir: str | os.PathLike | None = None,
  split: str = "train",
) -> SequenceStore:
  """An RLDS source (TFDS directory / registered name, `Episodes`, or episode dicts) as a SequenceStore.

  fraction < 1 keeps a seeded fraction of the episodes (chosen before reading, as for transitions).
  """
  config = SequenceConfig(sequence_length, burn_in, period, pad_to, n_step, discount)
  if isinstance(source, (str, os.PathLike)):
    episodes = read_episodes(source, data_dir=data_dir, split=split, fraction=fraction, seed=seed)
  else:
    episodes = as_episodes(source)
  return SequenceStore.from_episodes(episodes, config, num_actions=num_actions)


# --------------------------------------------------------------------------------------------------
# Streaming.


def sequence_iterator(
  source: str | os.PathLike | Callable[[int], Iterable[Mapping[str, Any]]],
  batch_size: int,
  *,
  config: SequenceConfig | None = None,
  shuffle_buffer: int = 1000,
  prefetch: int = 2,
  seed: int = 0,
  repeat: bool = True,
  data_dir: str | os.PathLike | None = None,
  split: str = "train",
  episode_transform: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
) -> Iterator[Sequences]:
  """Streams numpy `Sequences` batches [B, L, ...], the structure `DeviceSequenceStore.sample` returns.

  source: an RLDS TFDS directory / registered name (episodes decoded one at a time, files reshuffled
  on every pass after the first), or a callable pass -> iterable of episode dicts. Rows enter a buffer
  of `shuffle_buffer` rows and leave it in a seeded random order; a background thread keeps `prefetch`
  batches ready. Whole-episode rows need `config.pad_to`: every batch has one shape, so a jitted update
  compiles once. `episode_transform` maps each episode dict first (e.g. picking DMLab's pixels).
  """
  config = config or SequenceConfig()
  if config.sequence_length is None and config.pad_to is None:
    raise ConfigError(
      "sequence_iterator: streaming whole episodes needs SequenceConfig(pad_to=...) "
      "(the longest episode, in steps), or use chunks (sequence_length=...)"
    )
  if batch_size < 1 or shuffle_buffer < 1:
    raise ConfigError(
      f"sequence_iterator: batch_size={batch_size}, shuffle_buffer={shuffle_buffer}: expected both >= 1"
    )
  if isinstance(source, (str, os.PathLike)):
    opened = rlds_reader.open_source(source, data_dir=data_dir, split=split)
    name = opened.name

    def episodes_of(epoch: int) -> Iterable[Mapping[str, Any]]:
      return (ep for _, ep in rlds_reader.iter_episodes(opened, shuffle_files=epoch > 0, seed=seed + epoch))
  else:
    name = "streamed episodes"
    episodes_of = source
  rng = np.random.default_rng(seed)

  def rows_of_pass(epoch: int) -> Iterator[dict[str, np.ndarray]]:
    for i, episode in enumerate(episodes_of(epoch)):
      if episode_transform is not None:
        episode = episode_transform(dict(episode))
      episodes = as_episodes([episode], f"{name} (pass {epoch}, episode {i})")
      step, rows = sequence_rows(episodes, config)
      obs = np.asarray(episodes.steps["observation"])
      padded = np.concatenate([np.zeros((1,) + obs.shape[1:], obs.dtype), obs])
      rows = rows._replace(observation=padded[step + 1])
      for j in range(step.shape[0]):
        yield {k: v[j] for k, v in zip(Sequences._fields, rows)}

  def shuffled() -> Iterator[dict[str, np.ndarray]]:
    buffer: list[dict[str, np.ndarray]] = []
    epoch = 0
    while True:
      produced = False
      for row in rows_of_pass(epoch):
        produced = True
        if len(buffer) < shuffle_buffer:
          buffer.append(row)
          continue
        j = int(rng.integers(len(buffer)))
        out, buffer[j] = buffer[j], row
        yield out
      if not produced:
        raise DatasetError(f"{name}: yielded no episodes; expected at least one. Fix: check the source")
      epoch += 1
      if not repeat:
        break
    order = rng.permutation(len(buffer))
    for j in order:
      yield buffer[j]

  def batched() -> Iterator[Sequences]:
    chunk: list[dict[str, np.ndarray]] = []
    for row in shuffled():
      chunk.append(row)
      if len(chunk) == batch_size:
        yield Sequences(**{k: np.stack([r[k] for r in chunk]) for k in Sequences._fields})
        chunk = []

  return _prefetch(batched(), prefetch)


def _prefetch(iterator: Iterator[Any], size: int) -> Iterator[Any]:
  if size <= 0:
    yield from iterator
    return
  q: queue.Queue = queue.Queue(maxsize=size)
  done = object()
  stop = threading.Event()

  def worker():
    try:
      for item in iterator:
        while not stop.is_set():
          try:
            q.put(item, timeout=0.1)
            break
          except queue.Full:
            continue
        if stop.is_set():
          return
      q.put(done)
    except BaseException as e:  # surfaced in the consumer
      q.put(e)

  thread = threading.Thread(target=worker, daemon=True)
  thread.start()
  try:
    while True:
      item = q.get()
      if item is done:
        return
      if isinstance(item, BaseException):
        raise item
      yield item
  finally:
    stop.set()
