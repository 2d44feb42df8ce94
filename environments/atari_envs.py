"""Atari evaluation environment of the RL Unplugged / Dopamine protocol, as a dm_env over ale-py.

Protocol (Machado et al. 2018; Dopamine's `AtariPreprocessing`, used to record the DQN Replay data
that RL Unplugged Atari republishes):
  * sticky actions: ALE repeats the previous action with probability 0.25 on every emulator frame;
  * frame skip 4: an agent action is applied for 4 frames and the 4 rewards are summed;
  * the observation is the pixel-wise max of the grayscale screens of the last two of those frames,
    x_t = max(f_{4t+3}, f_{4t+4}), resized to 84x84 with cv2.INTER_AREA and cast to uint8;
  * the agent sees the stack of the last 4 observations, uint8 [84, 84, 4], oldest first; at the episode
    start the first frame is repeated (as the loader stacks dataset frames, so training and evaluation agree);
  * at most 108,000 frames (27,000 agent steps) per episode, then truncation (discount 1);
  * the reward is the unclipped game score (evaluation); no episode end on the loss of a life;
  * action set: 'minimal' (the game's minimal action set, what Dopamine and hence the RLU/DQN Replay data
    use: action indices of the datasets index into it) or 'full' (the 18 ALE actions).
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any

import dm_env
import numpy as np
from dm_env import specs

from rbve.errors import ConfigError

# The 46 RL Unplugged Atari games, spelled as in the TFDS configs `{Game}_run_{1..5}`.
RLU_GAMES: tuple[str, ...] = (
  "Alien",
  "Amidar",
  "Assault",
  "Asterix",
  "Atlantis",
  "BankHeist",
  "BattleZone",
  "BeamRider",
  "Boxing",
  "Breakout",
  "Carnival",
  "Centipede",
  "ChopperCommand",
  "CrazyClimber",
  "DemonAttack",
  "DoubleDunk",
  "Enduro",
  "FishingDerby",
  "Freeway",
  "Frostbite",
  "Gopher",
  "Gravitar",
  "Hero",
  "IceHockey",
  "Jamesbond",
  "Kangaroo",
  "Krull",
  "KungFuMaster",
  "MsPacman",
  "NameThisGame",
  "Phoenix",
  "Pong",
  "Pooyan",
  "Qbert",
  "Riverraid",
  "RoadRunner",
  "Robotank",
  "Seaquest",
  "SpaceInvaders",
  "StarGunner",
  "TimePilot",
  "UpNDown",
  "VideoPinball",
  "WizardOfWor",
  "YarsRevenge",
  "Zaxxon",
)
# The 9 games RL Unplugged uses for hyperparameter tuning ("online policy selection").
ONLINE_SELECTION_GAMES: tuple[str, ...] = (
  "BeamRider",
  "DemonAttack",
  "DoubleDunk",
  "IceHockey",
  "MsPacman",
  "Pooyan",
  "RoadRunner",
  "Robotank",
  "Zaxxon",
)
OFFLINE_SELECTION_GAMES: tuple[str, ...] = tuple(g for g in RLU_GAMES if g not in ONLINE_SELECTION_GAMES)
FULL_ACTION_SET_SIZE = 18


def snake_case(game: str) -> str:
  """'UpNDown' -> 'up_n_down' (the ALE ROM id and the key of the reference-score JSON)."""
  return re.sub(r"(?<!^)(?=[A-Z])", "_", game).lower()


_BY_KEY = {g.lower(): g for g in RLU_GAMES}


def canonical_game(name: str) -> str:
  """The CamelCase RLU name of a game given in any spelling: 'pong', 'Pong', 'ms_pacman', 'MsPacman'."""
  key = str(name).replace("_", "").replace("-", "").replace(" ", "").lower()
  if key not in _BY_KEY:
    raise ConfigError(
      f"unknown Atari game {name!r}: expected one of the 46 RL Unplugged games "
      f"({', '.join(RLU_GAMES)}), in CamelCase or snake_case"
    )
  return _BY_KEY[key]


def rom_id(name: str) -> str:
  """The ale-py ROM id of an RLU game ('MsPacman' -> 'ms_pacman'); `ale_py.roms.get_rom_path(id)`."""
  return snake_case(canonical_game(name))


def rom_path(name: str) -> str:
  path = _import_ale().roms.get_rom_path(rom_id(name))
  if path is None:
    raise ConfigError(
      f"ale-py has no ROM {rom_id(name)!r} for game {name!r}; install ale-py>=0.9 (it bundles the ROMs)"
    )
  return str(path)


@dataclasses.dataclass(frozen=True)
class AtariConfig:
  """The RLU/Dopamine evaluation protocol; defaults are the protocol's values."""

  sticky_action_probability: float = 0.25
  frame_skip: int = 4
  screen_size: int = 84
  frame_stack: int = 4
  max_frames: int = 108_000  # per episode; 27,000 agent steps at frame skip 4
  action_set: str = "minimal"  # 'minimal' (RLU / DQN Replay data) or 'full' (18 actions)

  def __post_init__(self):
    if self.action_set not in ("minimal", "full"):
      raise ConfigError(f"AtariConfig.action_set: expected 'minimal' or 'full', found {self.action_set!r}")
    if self.frame_skip < 2 or self.frame_stack < 1 or self.max_frames < self.frame_skip:
      raise ConfigError(
        f"AtariConfig: need frame_skip >= 2 (max-pooling of the last two frames), frame_stack >= 1 and "
        f"max_frames >= frame_skip; found {self.frame_skip}, {self.frame_stack}, {self.max_frames}"
      )

  @property
  def max_episode_steps(self) -> int:
    return self.max_frames // self.frame_skip


def _import_ale():
  """ale_py, the Atari emulator: the optional `atari` extra, imported when a game is played."""
  try:
    import ale_py
    import ale_py.roms
  except ImportError as e:
    raise ConfigError(f"Atari games need the Atari extra: pip install 'rbve[atari]' ({e})") from e
  return ale_py


def _new_ale(game: str, seed: int, sticky: float):
  ale_py = _import_ale()
  ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Error)
  ale = ale_py.ALEInterface()
  ale.setInt("random_seed", int(seed) % (2**31 - 1))
  ale.setFloat("repeat_action_probability", float(sticky))
  ale.setInt("frame_skip", 1)  # skipping and pooling are done here, as Dopamine does
  ale.setInt("max_num_frames_per_episode", 0)  # the frame cap is applied here (truncation, not game over)
  ale.loadROM(rom_path(game))
  return ale


def action_ids(game: str, action_set: str = "minimal") -> list[int]:
  """ALE action ids that agent actions 0..A-1 stand for (minimal set in ALE's order, or all 18)."""
  ale = _new_ale(game, 0, 0.0)
  actions = ale.getMinimalActionSet() if action_set == "minimal" else ale.getLegalActionSet()
  return [int(a.value) if hasattr(a, "value") else int(a) for a in actions]


def num_actions(game: str, action_set: str = "minimal") -> int:
  """Number of agent actions of `game` under `action_set` (18 for 'full')."""
  return FULL_ACTION_SET_SIZE if action_set == "full" else len(action_ids(game, action_set))


def pool_and_resize(frame_a: np.ndarray, frame_b: np.ndarray, size: int = 84) -> np.ndarray:
  """x = resize_84x84_area(max(frame_a, frame_b)) as uint8 [size, size]."""
  import cv2

  pooled = np.maximum(frame_a, frame_b)
  return np.asarray(cv2.resize(pooled, (size, size), interpolation=cv2.INTER_AREA), dtype=np.uint8)


class AtariEnvironment(dm_env.Environment):
  """dm_env over ale_py.ALEInterface with the RLU/Dopamine protocol (see the module docstring).

  Observations: uint8 [84, 84, frame_stack]; rewards: float32 unclipped scores; discount 0 on game over,
  1 on truncation at `max_frames`. `episode_score` is the unclipped return of the current episode.
  """

  def __init__(self, game: str, *, seed: int = 0, config: AtariConfig = AtariConfig()):
    self.game = canonical_game(game)
    self.config = config
    self.seed = int(seed)
    self._ale = _new_ale(self.game, self.seed, config.sticky_action_probability)
    actions = self._ale.getMinimalActionSet() if config.action_set == "minimal" else self._ale.getLegalActionSet()
    self._actions = list(actions)
    h, w = self._ale.getScreenDims()
    self._buffers = [np.zeros((h, w), np.uint8), np.zeros((h, w), np.uint8)]
    self._stack = np.zeros((config.screen_size, config.screen_size, config.frame_stack), np.uint8)
    self._steps = 0
    self._score = 0.0
    self._reset_next = True

  @property
  def ale(self):
    return self._ale

  @property
  def num_actions(self) -> int:
    return len(self._actions)

  @property
  def action_ids(self) -> list[int]:
    return [int(a.value) if hasattr(a, "value") else int(a) for a in self._actions]

  @property
  def episode_score(self) -> float:
    return self._score

  @property
  def episode_steps(self) -> int:
    return self._steps

  def observation_spec(self) -> specs.BoundedArray:
    c = self.config
    return specs.BoundedArray((c.screen_size, c.screen_size, c.frame_stack), np.uint8, 0, 255, "observation")

  def action_spec(self) -> specs.DiscreteArray:
    return specs.DiscreteArray(self.num_actions, dtype=np.int64, name="action")

  def reward_spec(self) -> specs.Array:
    return specs.Array((), np.float32, "reward")

  def discount_spec(self) -> specs.BoundedArray:
    return specs.BoundedArray((), np.float32, 0.0, 1.0, "discount")

  def _frame(self) -> np.ndarray:
    return pool_and_resize(self._buffers[0], self._buffers[1], self.config.screen_size)

  def reset(self) -> dm_env.TimeStep:
    self._ale.reset_game()
    self._ale.getScreenGrayscale(self._buffers[0])
    self._buffers[1].fill(0)
    frame = self._frame()
    self._stack[...] = frame[:, :, None]  # first frame repeated
    self._steps = 0
    self._score = 0.0
    self._reset_next = False
    return dm_env.restart(self._stack.copy())

  def step(self, action: Any) -> dm_env.TimeStep:
    if self._reset_next:
      return self.reset()
    a = int(action)
    if not 0 <= a < len(self._actions):
      raise ConfigError(f"{self.game}: action {a} outside [0, {len(self._actions)})")
    ale_action = self._actions[a]
    skip = self.config.frame_skip
    reward = 0.0
    game_over = False
    for t in range(skip):
      reward += self._ale.act(ale_action)
      game_over = self._ale.game_over(with_truncation=False)
      if game_over:
        break
      if t >= skip - 2:
        self._ale.getScreenGrayscale(self._buffers[t - (skip - 2)])
    frame = self._frame()
    self._stack = np.roll(self._stack, -1, axis=-1)
    self._stack[:, :, -1] = frame
    self._steps += 1
    self._score += reward
    obs = self._stack.copy()
    r = np.float32(reward)
    if game_over:
      self._reset_next = True
      return dm_env.termination(r, obs)
    if self._steps >= self.config.max_episode_steps:
      self._reset_next = True
      return dm_env.truncation(r, obs)
    return dm_env.transition(r, obs)


def make_environment(game: str, *, seed: int = 0, **overrides: Any) -> AtariEnvironment:
  """The RLU-protocol evaluation environment; `overrides` are AtariConfig fields (e.g. max_frames=1000)."""
  return AtariEnvironment(game, seed=seed, config=AtariConfig(**overrides))
