"""Local Atari datasets of the RL Unplugged schema, played on ALE with the RLU protocol.

A behaviour policy (uniform random, or a trained agent's greedy policy played epsilon-greedily) plays the
evaluation environment of rbve.environments.atari_envs; each step logs the newest single 84x84x1 frame (not the
stack, as RLU does) and the dataset is written with rbve.datasets.write_rlds in the exact RLU schema:

  steps:   observation uint8 (84, 84, 1) PNG, action int64, reward float32 = clip(r, -1, 1),
           discount float32, is_first / is_last / is_terminal bool
  episode: episode_id int64 (index within its checkpoint), episode_return float32 (sum of clipped rewards),
           checkpoint_id int64

RLDS alignment as RLU: step t holds s_t, a_t, clip(r_t) and the discount d_t of the transition (0 for the
transition into a game-over state, else 1); the last step holds s_T with action 0, reward 0 and discount
d_{T-1}; is_terminal is set on it on game over, not on truncation at the frame cap.

Layout (TFDS): `<out>/<variant>/<Game>_run_<run>/<version>/` with dataset_info.json naming the dataset
`<variant>`, the config `<Game>_run_<run>` and the version of the TFDS builder, so it reads both as a
directory (tfds.builder_from_directory) and as `tfds.builder('rlu_atari/Pong_run_1', data_dir=<out>)`.
`rlu_atari` keeps every episode in split 'train'; `rlu_atari_checkpoints[_ordered]` have one split per
checkpoint, 'checkpoint_00', 'checkpoint_01', ...
"""

from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np

from rbve.datasets import rlds_writer
from rbve.datasets.rlds_writer import METADATA_FILE, write_rlds
from rbve.environments import atari_envs
from rbve.errors import ConfigError, DatasetError

# uint8 [84, 84, 4] stack -> action; a trained agent's greedy policy is
# rbve.experiments.restore.checkpoint_policy(RUN, ...), which `rbve dataset atari --policy checkpoint RUN`
# passes in.
Policy = Callable[[np.ndarray], int]

# TFDS builder versions in tensorflow-datasets 4.9 (tensorflow_datasets/rl_unplugged/rlu_atari*).
VERSIONS: dict[str, str] = {
  "rlu_atari": "1.3.0",
  "rlu_atari_checkpoints": "1.1.0",
  "rlu_atari_checkpoints_ordered": "1.1.0",
}


def config_name(game: str, run: int) -> str:
  """'pong', 1 -> 'Pong_run_1' (the TFDS config of RLU Atari)."""
  if int(run) not in range(1, 6):
    raise ConfigError(f"RLU Atari run: expected 1..5, found {run}")
  return f"{atari_envs.canonical_game(game)}_run_{int(run)}"


def checkpoint_split(checkpoint_id: int) -> str:
  return f"checkpoint_{int(checkpoint_id):02d}"


def dataset_dir(root: str | os.PathLike, game: str, run: int = 1, variant: str = "rlu_atari") -> Path:
  """`<root>/<variant>/<Game>_run_<run>/<version>`: where `generate_dataset` writes."""
  _check_variant(variant)
  return Path(root) / variant / config_name(game, run) / VERSIONS[variant]


def _check_variant(variant: str) -> None:
  if variant not in VERSIONS:
    raise ConfigError(f"RLU Atari dataset: expected one of {sorted(VERSIONS)}, found {variant!r}")


# ------------------------------------------------------------------------------------------- policies


def random_policy(num_actions: int, seed: int = 0) -> Policy:
  """Uniform over the `num_actions` actions."""
  rng = np.random.default_rng(np.random.SeedSequence([int(seed), 11]))
  return lambda obs: int(rng.integers(num_actions))


def epsilon_greedy(policy: Policy, num_actions: int, epsilon: float, seed: int = 0) -> Policy:
  """With probability epsilon a uniform action, else policy(obs)."""
  if not 0.0 <= epsilon <= 1.0:
    raise ConfigError(f"--epsilon must lie in [0, 1]; found {epsilon}")
  rng = np.random.default_rng(np.random.SeedSequence([int(seed), 12]))

  def act(obs: np.ndarray) -> int:
    if rng.random() < epsilon:
      return int(rng.integers(num_actions))
    return int(policy(obs))

  return act


# ----------------------------------------------------------------------------------------- generation


def play_episode(
  env: atari_envs.AtariEnvironment,
  policy: Policy,
  *,
  episode_id: int,
  checkpoint_id: int,
) -> tuple[dict[str, Any], float]:
  """One episode as an RLU-schema RLDS episode dict, and its unclipped score."""
  ts = env.reset()
  frames = [ts.observation[:, :, -1:].copy()]
  actions, rewards, discounts = [], [], []
  while not ts.last():
    a = int(policy(ts.observation))
    ts = env.step(a)
    frames.append(ts.observation[:, :, -1:].copy())
    actions.append(a)
    rewards.append(float(np.clip(ts.reward, -1.0, 1.0)))
    discounts.append(float(ts.discount))
  episode = rlds_writer.episode_from_steps(
    frames,
    actions,
    rewards,
    discounts,
    observation_dtype=np.uint8,
    episode_id=np.int64(episode_id),
    checkpoint_id=np.int64(checkpoint_id),
  )
  return episode, env.episode_score


def rlu_features() -> dict[str, Any]:
  """write_rlds feature specs of the RLU Atari schema."""
  import tensorflow_datasets as tfds

  return dict(
    observation=tfds.features.Image(shape=(84, 84, 1), dtype=np.uint8, encoding_format="png"),
    action=np.int64,
    reward=np.float32,
    discount=np.float32,
    episode_metadata={"episode_id": np.int64, "episode_return": np.float32, "checkpoint_id": np.int64},
  )


def generate_dataset(
  game: str,
  out: str | os.PathLike,
  *,
  episodes: int,
  policy: Policy | Mapping[int, Policy] | None = None,
  epsilon: float = 0.0,
  seed: int = 0,
  run: int = 1,
  checkpoint_ids: Sequence[int] = (0,),
  variant: str = "rlu_atari",
  max_frames: int = 108_000,
  action_set: str = "minimal",
  overwrite: bool = False,
  progress: Callable[[str], None] | None = None,
  metadata: Mapping[str, Any] | None = None,
) -> Path:
  """Plays `episodes` episodes per checkpoint and writes them at `dataset_dir(out, game, run, variant)`.

  Args:
    game: any spelling of an RLU game.
    out: the data_dir root.
    episodes: episodes per checkpoint id.
    policy: None (uniform random), a Policy, or {checkpoint_id: Policy}; played epsilon-greedily.
    checkpoint_ids: the `checkpoint_id` of each block of episodes (one split each in the checkpoint
      variants).
    variant: 'rlu_atari', 'rlu_atari_checkpoints' or 'rlu_atari_checkpoints_ordered'.
    max_frames: the per-episode frame cap (108,000 in the protocol).

  Returns:
    The dataset's version directory.
  """
  _check_variant(variant)
  if episodes < 1:
    raise ConfigError(f"--episodes must be >= 1; found {episodes}")
  if not checkpoint_ids or len(set(checkpoint_ids)) != len(checkpoint_ids):
    raise ConfigError(f"checkpoint_ids must be distinct and non-empty; found {list(checkpoint_ids)}")
  game = atari_envs.canonical_game(game)
  final = dataset_dir(out, game, run, variant)
  if final.exists() and not overwrite:
    raise DatasetError(f"{final}: already exists; pass overwrite=True (--overwrite) or choose another --out")
  env = atari_envs.make_environment(game, seed=seed, max_frames=max_frames, action_set=action_set)
  n_act = env.num_actions
  scores: dict[int, list[float]] = {}
  clipped: dict[int, list[float]] = {}
  lengths: dict[int, list[int]] = {}
  start = time.time()

  def block(cid: int) -> Iterator[dict[str, Any]]:
    base = policy.get(cid) if isinstance(policy, Mapping) else policy
    if isinstance(policy, Mapping) and base is None:
      raise ConfigError(f"no policy for checkpoint_id {cid}; given for {sorted(policy)}")
    behaviour = (
      random_policy(n_act, seed + 1000 * cid)
      if base is None
      else epsilon_greedy(base, n_act, epsilon, seed + 1000 * cid)
    )
    for i in range(episodes):
      ep, score = play_episode(env, behaviour, episode_id=i, checkpoint_id=cid)
      scores.setdefault(cid, []).append(score)
      clipped.setdefault(cid, []).append(float(ep["episode_return"]))
      lengths.setdefault(cid, []).append(len(ep["steps"]["action"]) - 1)
      if progress:
        progress(
          f"{game} checkpoint {cid} episode {i + 1}/{episodes}: score {score:g}, "
          f"{lengths[cid][-1]} steps, {time.time() - start:.0f}s"
        )
      yield ep

  meta = {
    "source": "rbve.datasets.atari_generation",
    "game": game,
    "rom": atari_envs.rom_id(game),
    "run": int(run),
    "variant": variant,
    "policy": "random" if policy is None else "agent",
    "epsilon": float(epsilon) if policy is not None else 1.0,
    "seed": int(seed),
    "protocol": {
      "sticky_action_probability": env.config.sticky_action_probability,
      "frame_skip": env.config.frame_skip,
      "max_frames": int(max_frames),
      "action_set": action_set,
      "ale_actions": env.action_ids,
    },
    "num_actions": n_act,
    **dict(metadata or {}),
  }
  blocks = [(cid, block(cid)) for cid in checkpoint_ids]

  def final_metadata() -> dict[str, Any]:
    return dict(
      meta,
      unclipped_scores={str(k): v for k, v in scores.items()},
      clipped_returns={str(k): v for k, v in clipped.items()},
      episode_lengths={str(k): v for k, v in lengths.items()},
      seconds=round(time.time() - start, 1),
    )

  return write_rlu_dataset(out, game, blocks, run=run, variant=variant, metadata=final_metadata, overwrite=overwrite)


def write_rlu_dataset(
  out: str | os.PathLike,
  game: str,
  blocks: Sequence[tuple[int, Iterable[Mapping[str, Any]]]],
  *,
  run: int = 1,
  variant: str = "rlu_atari",
  metadata: Mapping[str, Any] | Callable[[], Mapping[str, Any]] | None = None,
  overwrite: bool = False,
) -> Path:
  """Writes RLU-schema episodes at `dataset_dir(out, game, run, variant)`, atomically.

  Args:
    blocks: (checkpoint_id, episodes) pairs; episodes are RLDS episode dicts of the RLU schema (see the
      module docstring), consumed lazily. 'rlu_atari' puts all of them in split 'train'; the checkpoint
      variants write split 'checkpoint_<id:02d>' per block.
    metadata: a dict, or a callable giving it once every episode is written (rbve_metadata.json).
  """

  _check_variant(variant)
  game = atari_envs.canonical_game(game)
  final = dataset_dir(out, game, run, variant)
  if final.exists() and not overwrite:
    raise DatasetError(f"{final}: already exists; pass overwrite=True (--overwrite) or choose another --out")
  features = rlu_features()
  final.parent.mkdir(parents=True, exist_ok=True)
  tmp = final.parent / f".{final.name}.tmp-{uuid.uuid4().hex[:8]}"
  try:
    if variant == "rlu_atari":
      write_rlds(tmp, (ep for _, eps in blocks for ep in eps), name=variant, **features)
    else:
      parts = []
      for cid, eps in blocks:
        part = tmp.parent / f"{tmp.name}-{cid}"
        write_rlds(part, eps, name=variant, **features)
        parts.append((checkpoint_split(cid), part))
      _merge_splits(parts, tmp)
    meta = metadata() if callable(metadata) else metadata
    _set_identity(tmp, variant, config_name(game, run), dict(meta or {}))
    if final.exists():
      shutil.rmtree(final)
    os.replace(tmp, final)
  finally:
    shutil.rmtree(tmp, ignore_errors=True)
    for p in tmp.parent.glob(f"{tmp.name}-*"):
      shutil.rmtree(p, ignore_errors=True)
  return final


def _merge_splits(parts: Sequence[tuple[str, Path]], out: Path) -> None:
  """Joins single-split ('train') datasets into one dataset whose splits carry the given names."""
  out.mkdir(parents=True)
  info = None
  splits = []
  for split, part in parts:
    part_info = json.loads((part / "dataset_info.json").read_text())
    for f in part.iterdir():
      if "-train." in f.name:
        os.replace(f, out / f.name.replace("-train.", f"-{split}."))
    for s in part_info.get("splits", []):
      if s["name"] == "train":
        splits.append(dict(s, name=split))
    if info is None:
      info = part_info
      for f in part.iterdir():
        if f.is_file() and f.name != "dataset_info.json" and not (out / f.name).exists():
          shutil.copy2(f, out / f.name)
    shutil.rmtree(part)
  assert info is not None
  info["splits"] = splits
  (out / "dataset_info.json").write_text(json.dumps(info, indent=2))


def _set_identity(path: Path, name: str, config: str, metadata: Mapping[str, Any]) -> None:
  """Names the dataset `name`/`config` at the TFDS builder's version in dataset_info.json."""

  f = path / "dataset_info.json"
  info = json.loads(f.read_text())
  info["name"] = name
  info["configName"] = config
  info["version"] = VERSIONS[name]
  info["moduleName"] = f"tensorflow_datasets.rl_unplugged.{name}.{name}"
  f.write_text(json.dumps(info, indent=2))
  (path / METADATA_FILE).write_text(json.dumps(metadata, indent=2, sort_keys=True, default=str))
