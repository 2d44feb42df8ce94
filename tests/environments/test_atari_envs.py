"""The RLU-protocol Atari environment on real ROMs (ale-py bundles them)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import dm_env
import numpy as np
import pytest

ale_py = pytest.importorskip("ale_py")

from rbve.environments import atari_envs as ae  # noqa: E402
from rbve.errors import ConfigError  # noqa: E402

REFERENCE = Path(__file__).resolve().parents[2] / "core" / "data" / "rlu_atari_reference_scores.json"


def _play(env, actions):
  frames = [env.reset().observation]
  for a in actions:
    frames.append(env.step(a).observation)
  return np.stack(frames)


def test_game_names_map_to_roms():
  keys = set(json.loads(REFERENCE.read_text())["games"])
  assert len(ae.RLU_GAMES) == 46
  assert {ae.snake_case(g) for g in ae.RLU_GAMES} == keys
  assert len(ae.ONLINE_SELECTION_GAMES) == 9 and len(ae.OFFLINE_SELECTION_GAMES) == 37
  for game in ae.RLU_GAMES:
    assert Path(ae.rom_path(game)).exists(), game
  assert ae.rom_id("UpNDown") == "up_n_down"
  assert ae.canonical_game("ms_pacman") == ae.canonical_game("MsPacman") == "MsPacman"
  assert ae.canonical_game("jamesbond") == "Jamesbond"
  with pytest.raises(ConfigError, match="unknown Atari game"):
    ae.canonical_game("pacman")


def test_specs_and_action_sets():
  full = ae.make_environment("pong", action_set="full")
  assert full.num_actions == 18 and full.action_spec().num_values == 18
  assert full.action_ids == list(range(18))
  minimal = ae.make_environment("Pong")
  assert minimal.action_ids == [0, 1, 3, 4, 11, 12]  # NOOP FIRE RIGHT LEFT RIGHTFIRE LEFTFIRE
  assert ae.num_actions("pong") == 6 and ae.num_actions("pong", "full") == 18
  ts = minimal.reset()
  assert ts.first()
  assert ts.observation.shape == (84, 84, 4) and ts.observation.dtype == np.uint8
  assert minimal.observation_spec().shape == (84, 84, 4)
  # the first frame is repeated at the episode start
  assert all((ts.observation[..., i] == ts.observation[..., 3]).all() for i in range(3))
  ts = minimal.step(0)
  assert ts.mid() and isinstance(ts.reward, np.floating) and ts.discount == 1.0
  assert ae.AtariConfig().max_episode_steps == 27_000


def test_sticky_actions_are_seeded():
  actions = np.random.default_rng(0).integers(6, size=150)
  a = _play(ae.make_environment("pong", seed=3), actions)
  b = _play(ae.make_environment("pong", seed=3), actions)
  c = _play(ae.make_environment("pong", seed=4), actions)
  np.testing.assert_array_equal(a, b)
  assert not np.array_equal(a, c)
  # without sticky actions Pong is deterministic, so the seed alone changes nothing
  d = _play(ae.make_environment("pong", seed=3, sticky_action_probability=0.0), actions)
  e = _play(ae.make_environment("pong", seed=4, sticky_action_probability=0.0), actions)
  np.testing.assert_array_equal(d, e)
  assert not np.array_equal(a, d)


def test_frame_cap_truncates():
  env = ae.make_environment("pong", max_frames=40)
  ts = env.reset()
  steps = 0
  while not ts.last():
    ts = env.step(0)
    steps += 1
  assert steps == 10 and ts.discount == 1.0  # truncation, not termination
  assert env.step(0).first()  # next step starts a new episode


def test_max_pooling_of_last_two_frames():
  seed = 5
  env = ae.make_environment("pong", seed=seed)
  ale = ale_py.ALEInterface()
  ale.setInt("random_seed", seed)
  ale.setFloat("repeat_action_probability", 0.25)
  ale.setInt("frame_skip", 1)
  ale.loadROM(ale_py.roms.get_rom_path("pong"))
  actions = ale.getMinimalActionSet()
  ts = env.reset()
  ale.reset_game()
  first = cv2.resize(ale.getScreenGrayscale(), (84, 84), interpolation=cv2.INTER_AREA)
  np.testing.assert_array_equal(ts.observation[..., -1], first)
  rng = np.random.default_rng(1)
  pooling_mattered = False
  for _ in range(120):
    a = int(rng.integers(6))
    screens = []
    for _ in range(4):
      ale.act(actions[a])
      screens.append(ale.getScreenGrayscale().copy())
    manual = cv2.resize(np.maximum(screens[2], screens[3]), (84, 84), interpolation=cv2.INTER_AREA)
    last_only = cv2.resize(screens[3], (84, 84), interpolation=cv2.INTER_AREA)
    ts = env.step(a)
    np.testing.assert_array_equal(ts.observation[..., -1], manual)
    pooling_mattered |= not np.array_equal(manual, last_only)
  assert pooling_mattered
  assert ts.observation.dtype == np.uint8


def test_no_end_on_life_loss_and_unclipped_score():
  env = ae.make_environment("breakout", seed=0)
  ts = env.reset()
  lives0 = env.ale.lives()
  rng = np.random.default_rng(0)
  lost_life_mid_episode = False
  total = 0.0
  while not ts.last():
    ts = env.step(int(rng.integers(env.num_actions)))
    total += float(ts.reward)
    if not ts.last() and env.ale.lives() < lives0:
      lost_life_mid_episode = True
  assert lost_life_mid_episode
  assert ts.discount == 0.0 and env.ale.lives() == 0  # only game over ends the episode
  assert env.episode_score == total


def test_bad_config():
  with pytest.raises(ConfigError, match="action_set"):
    ae.make_environment("pong", action_set="tiny")
  env = ae.make_environment("pong")
  env.reset()
  with pytest.raises(ConfigError, match="outside"):
    env.step(6)
  assert isinstance(env.reset(), dm_env.TimeStep)
