"""RL Unplugged Atari: the generator writes the exact RLU schema; the loader stacks, n-steps, subsamples.

The loader tests read small hand-made datasets of the RLU schema (written with the generator's writer);
every frame is filled with one value that names its (episode, step), so a test sees which frames a
stacked observation holds.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("ale_py")

# rbve.agents imports rlax -> tensorflow_probability, which demands tf_keras when TensorFlow is already
# loaded; import it before any TensorFlow import (see docs/decisions/0002-tensorflow-and-tf-keras.md).
from rbve.agents import builders  # noqa: E402
from rbve.datasets import atari_generation as gen  # noqa: E402
from rbve.datasets import rlu_atari as rlu  # noqa: E402
from rbve.errors import ConfigError, DatasetError  # noqa: E402

GAMMA = 0.9


def frame_value(e: int, t: int) -> int:
  return 40 * e + 5 * t


def make_episode(e: int, rewards, *, terminal: bool, checkpoint: int) -> dict:
  """RLU-schema episode e with len(rewards) transitions; frame t is filled with frame_value(e, t)."""
  n = len(rewards) + 1
  frames = np.stack([np.full((84, 84, 1), frame_value(e, t), np.uint8) for t in range(n)])
  discounts = [1.0] * len(rewards)
  if terminal:
    discounts[-1] = 0.0
  idx = np.arange(n)
  steps = {
    "observation": frames,
    "action": np.asarray([(e + t) % 6 for t in range(n - 1)] + [0], np.int64),
    "reward": np.asarray(list(rewards) + [0.0], np.float32),
    "discount": np.asarray(discounts + [discounts[-1]], np.float32),
    "is_first": idx == 0,
    "is_last": idx == n - 1,
    "is_terminal": (idx == n - 1) & terminal,
  }
  return {
    "steps": steps,
    "episode_id": np.int64(e),
    "episode_return": np.float32(sum(rewards)),
    "checkpoint_id": np.int64(checkpoint),
  }


# episode: (rewards, terminal, checkpoint)
EPISODES = {
  0: ([1.0, 0.0, -1.0, 1.0, 1.0], True, 0),
  1: ([0.0, 1.0, 0.0, 1.0], False, 0),  # truncated (frame cap): discount 1 at the end
  2: ([1.0, 1.0, 1.0], True, 1),
  3: ([-1.0, 0.0], False, 2),
}


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
  root = tmp_path_factory.mktemp("rlu")
  blocks = {}
  for e, (rewards, terminal, cid) in EPISODES.items():
    blocks.setdefault(cid, []).append(make_episode(e, rewards, terminal=terminal, checkpoint=cid))
  for variant in ("rlu_atari", "rlu_atari_checkpoints"):
    gen.write_rlu_dataset(root, "pong", sorted(blocks.items()), variant=variant, metadata={"test": True})
  return root


def _by_frame(store, e: int, t: int) -> int:
  """Index of the transition whose newest frame is frame (e, t)."""
  newest = store.frames[store.obs_index[:, -1], 0, 0, 0]
  hits = np.flatnonzero(newest == frame_value(e, t))
  assert len(hits) == 1, (e, t, hits)
  return int(hits[0])


def _channels(obs: np.ndarray) -> list[int]:
  return [int(v) for v in obs[0, 0, :]]


def test_names_and_layout(data_dir):
  assert rlu.tfds_name("ms_pacman", 3) == "rlu_atari/MsPacman_run_3"
  ordered = rlu.tfds_name("Pong", variant="rlu_atari_checkpoints_ordered")
  assert ordered == "rlu_atari_checkpoints_ordered/Pong_run_1"
  assert rlu.parse_config("UpNDown_run_5") == ("UpNDown", 5)
  assert rlu.num_checkpoints("StarGunner") == 49 and rlu.num_checkpoints("pong") == 50
  assert gen.dataset_dir(data_dir, "pong") == data_dir / "rlu_atari" / "Pong_run_1" / "1.3.0"
  src = rlu.resolve_source("pong", run=2, variant="rlu_atari_checkpoints", data_dir="gs://bucket/tfds")
  assert src == rlu.RLUSource(
    "rlu_atari_checkpoints/Pong_run_2", "gs://bucket/tfds", "rlu_atari_checkpoints", "Pong", 2
  )
  with pytest.raises(ConfigError, match="run"):
    rlu.tfds_name("pong", 6)
  with pytest.raises(ConfigError, match="variant"):
    rlu.resolve_source("rlu_atarix/Pong_run_1")
  info_file = gen.dataset_dir(data_dir, "pong", variant="rlu_atari_checkpoints") / "dataset_info.json"
  info = json.loads(info_file.read_text())
  assert info["name"] == "rlu_atari_checkpoints" and info["configName"] == "Pong_run_1"
  assert sorted(s["name"] for s in info["splits"]) == ["checkpoint_00", "checkpoint_01", "checkpoint_02"]


def test_stacking_n_step_and_ends(data_dir):
  store = rlu.load_rlu_atari("rlu_atari/Pong_run_1", data_dir=data_dir, frame_stack=4, n_step=3, discount=GAMMA)
  assert len(store) == 5 + 4 + 3 + 2
  assert store.frames.dtype == np.uint8 and store.frames.shape == (14 + 4, 84, 84, 1)  # each frame once
  assert store.observation_spec.shape == (84, 84, 4)
  assert store.num_actions == 6  # Pong's minimal action set
  batch = store.materialize()
  assert batch.observation.dtype == np.uint8 and batch.observation.shape == (14, 84, 84, 4)
  v = frame_value
  # stacking at the episode start: the first frame repeated, oldest first
  i0 = _by_frame(store, 0, 0)
  assert _channels(batch.observation[i0]) == [v(0, 0)] * 4
  assert _channels(batch.observation[_by_frame(store, 0, 2)]) == [v(0, 0), v(0, 0), v(0, 1), v(0, 2)]
  assert _channels(batch.observation[_by_frame(store, 1, 0)]) == [v(1, 0)] * 4  # no frame of episode 0
  # 3-step from t=0 of episode 0: r = 1 + 0.9 * 0 + 0.81 * (-1), bootstrap 0.9^3 from s_3
  assert batch.reward[i0] == pytest.approx(1.0 - 0.81)
  assert batch.discount[i0] == pytest.approx(GAMMA**3)
  assert _channels(batch.next_observation[i0]) == [v(0, 0), v(0, 1), v(0, 2), v(0, 3)]
  assert batch.next_action[i0] == (0 + 3) % 6
  # across the terminal end: t=3 of episode 0 sums 2 rewards and does not bootstrap
  i = _by_frame(store, 0, 3)
  assert batch.reward[i] == pytest.approx(1.0 + GAMMA * 1.0) and batch.discount[i] == 0.0
  assert _channels(batch.next_observation[i]) == [v(0, 2), v(0, 3), v(0, 4), v(0, 5)]
  # across the truncated end: t=2 of episode 1 sums 2 rewards and bootstraps gamma^2 from the last frame
  i = _by_frame(store, 1, 2)
  assert batch.reward[i] == pytest.approx(0.0 + GAMMA * 1.0) and batch.discount[i] == pytest.approx(GAMMA**2)
  assert _channels(batch.next_observation[i]) == [v(1, 1), v(1, 2), v(1, 3), v(1, 4)]
  i = _by_frame(store, 1, 3)  # last transition of the truncated episode: 1-step, discount gamma
  assert batch.discount[i] == pytest.approx(GAMMA)
  # return to go and episode return (clipped rewards, as stored)
  assert batch.return_to_go[i0] == pytest.approx(1 + 0 - 0.81 + 0.729 + 0.6561)
  assert batch.episode_return[i0] == pytest.approx(2.0)
  # the RAM figure stated for the in-memory path matches what the store holds
  per = rlu.ram_bytes_per_transition(4, mean_episode_length=14 / 4)
  assert store.nbytes / len(store) == pytest.approx(per, rel=0.01)
  assert rlu.ram_gb_per_million() == pytest.approx(7.12, abs=0.01)


def test_directory_and_checkpoint_variant_read_the_same(data_dir):
  a = rlu.load_rlu_atari(data_dir / "rlu_atari", frame_stack=4)  # a directory above the version folder
  b = rlu.load_rlu_atari("pong", variant="rlu_atari_checkpoints", data_dir=data_dir, frame_stack=4)
  assert b.options["splits"] == ["checkpoint_00", "checkpoint_01", "checkpoint_02"]
  assert len(a) == len(b) == 14
  for x, y in ((a.materialize(), b.materialize()),):
    order_x, order_y = np.argsort(x.observation[:, 0, 0, -1]), np.argsort(y.observation[:, 0, 0, -1])
    np.testing.assert_array_equal(x.observation[order_x], y.observation[order_y])
    np.testing.assert_array_equal(x.reward[order_x], y.reward[order_y])
  # an ordered-checkpoints dataset holding checkpoint 2 alone (no 'train', no 'checkpoint_00' split)
  rewards, terminal, cid = EPISODES[3]
  episode = make_episode(3, rewards, terminal=terminal, checkpoint=cid)
  gen.write_rlu_dataset(data_dir, "pong", [(cid, [episode])], variant="rlu_atari_checkpoints_ordered")
  c = rlu.load_rlu_atari("rlu_atari_checkpoints_ordered/Pong_run_1", data_dir=data_dir)
  assert c.options["splits"] == ["checkpoint_02"] and len(c) == 2


def test_subsampling_by_episodes_and_checkpoints(data_dir):
  half = rlu.load_rlu_atari("pong", data_dir=data_dir, fraction=0.5, seed=3)
  assert len(np.unique(half.episode_index)) == 2
  again = rlu.load_rlu_atari("pong", data_dir=data_dir, fraction=0.5, seed=3)
  np.testing.assert_array_equal(half.episode_ids, again.episode_ids)
  # explicit checkpoints: rlu_atari filters on the checkpoint_id field, the variant reads the split
  one = rlu.load_rlu_atari("pong", data_dir=data_dir, checkpoints=[1])
  assert len(one) == 3 and one.episode_fields["checkpoint_id"].tolist() == [1]
  split = rlu.load_rlu_atari("pong", variant="rlu_atari_checkpoints", data_dir=data_dir, checkpoints=[1])
  assert len(split) == 3 and split.options["splits"] == ["checkpoint_01"]
  # a fraction of the checkpoints: round(3 / 3) = 1 of {0, 1, 2}, seeded
  for variant in ("rlu_atari", "rlu_atari_checkpoints"):
    sub = rlu.load_rlu_atari(
      "pong", variant=variant, data_dir=data_dir, subsample="checkpoints", fraction=1 / 3, seed=0
    )
    (cid,) = sub.options["checkpoints"]
    assert sub.episode_fields["checkpoint_id"].tolist() == [cid] * len(sub.episode_fields["checkpoint_id"])
    assert len(sub) == sum(len(r) for r, _, c in EPISODES.values() if c == cid)
  assert rlu.select_checkpoints(range(50), fraction=0.1) == rlu.select_checkpoints(range(50), fraction=0.1)
  assert len(rlu.select_checkpoints(range(50), fraction=0.1)) == 5
  with pytest.raises(DatasetError, match="checkpoints"):
    rlu.load_rlu_atari("pong", data_dir=data_dir, checkpoints=[7])


def test_return_bins_split_the_episodes_at_the_mean_return(data_dir):
  """Figure 10's bins. Returns 2, 2, 3, -1 (mean 1.5): below = {3}, above = {0, 1, 2}. Within
  checkpoints 0 and 1 (returns 2, 2, 3, mean 7/3): below = {0, 1}, above = {2}. The same split of the
  checkpoint variant, and streamed, gives the same transitions."""

  def episodes(store):
    return sorted(set(store.episode_ids[store.episode_index].tolist()))

  below = rlu.load_rlu_atari("pong", data_dir=data_dir, return_bin="below_mean")
  above = rlu.load_rlu_atari("pong", data_dir=data_dir, return_bin="above_mean")
  assert episodes(below) == [3] and episodes(above) == [0, 1, 2]
  assert below.options["mean_return"] == pytest.approx(1.5) and below.options["return_bin"] == "below_mean"
  for variant in ("rlu_atari", "rlu_atari_checkpoints"):
    low = rlu.load_rlu_atari("pong", variant=variant, data_dir=data_dir, checkpoints=[0, 1], return_bin="below_mean")
    high = rlu.load_rlu_atari("pong", variant=variant, data_dir=data_dir, checkpoints=[0, 1], return_bin="above_mean")
    assert low.options["mean_return"] == pytest.approx(7 / 3)
    assert len(low) == 5 + 4 and len(high) == 3
  stream = rlu.stream_rlu_atari(
    "pong",
    2,
    variant="rlu_atari_checkpoints",
    data_dir=data_dir,
    checkpoints=[0, 1],
    return_bin="below_mean",
    repeat=False,
    drop_remainder=False,
    shuffle_buffer=20,
    frame_stack=4,
  )
  got = type(below.materialize())(*[np.concatenate(f) for f in zip(*list(stream))])
  want = rlu.load_rlu_atari(
    "pong",
    variant="rlu_atari_checkpoints",
    data_dir=data_dir,
    checkpoints=[0, 1],
    return_bin="below_mean",
    frame_stack=4,
  ).materialize()
  assert _rows(got) == _rows(want)
  with pytest.raises(ConfigError, match="return_bin='median'"):
    rlu.load_rlu_atari("pong", data_dir=data_dir, return_bin="median")


def _rows(t) -> list[tuple]:
  """Each transition as (stacked frame values, action, reward, discount, next frame values), sorted."""
  return sorted(
    zip(
      map(tuple, t.observation[:, 0, 0, :].tolist()),
      t.action.tolist(),
      np.round(t.reward, 5).tolist(),
      np.round(t.discount, 5).tolist(),
      map(tuple, t.next_observation[:, 0, 0, :].tolist()),
    )
  )


def test_streaming_yields_the_in_memory_transitions(data_dir):
  kwargs = dict(data_dir=data_dir, frame_stack=4, n_step=3, discount=GAMMA)
  memory = rlu.load_rlu_atari("pong", **kwargs).materialize()
  stream = rlu.stream_rlu_atari("pong", 4, repeat=False, drop_remainder=False, shuffle_buffer=100, **kwargs)
  batches = list(stream)
  assert batches[0].observation.shape == (4, 84, 84, 4) and batches[0].observation.dtype == np.uint8
  assert batches[0]._fields == memory._fields
  assert [b.action.dtype for b in batches[:1]] == [memory.action.dtype]
  streamed = type(memory)(*[np.concatenate([getattr(b, f) for b in batches]) for f in memory._fields])
  assert _rows(streamed) == _rows(memory)
  # several checkpoint splits with a selection, one mixed stream: same transitions again
  sel = rlu.stream_rlu_atari(
    "pong",
    3,
    variant="rlu_atari_checkpoints",
    checkpoints=[0, 2],
    repeat=False,
    drop_remainder=False,
    shuffle_buffer=50,
    **kwargs,
  )
  batches = list(sel)
  got = type(memory)(*[np.concatenate([getattr(b, f) for b in batches]) for f in memory._fields])
  want = rlu.load_rlu_atari("pong", variant="rlu_atari_checkpoints", checkpoints=[0, 2], **kwargs)
  want = want.materialize()
  assert len(got) == 5 + 4 + 2 and _rows(got) == _rows(want)


def test_streaming_several_checkpoints_resumes_exactly(data_dir, tmp_path):
  """A repeated stream over two checkpoint splits, saved mid-stream and restored into a fresh one,
  continues with the same batches; it only ever draws transitions of the selected checkpoints."""
  kwargs = dict(
    variant="rlu_atari_checkpoints",
    checkpoints=[0, 2],
    data_dir=data_dir,
    frame_stack=4,
    seed=4,
    shuffle_buffer=6,
    prefetch=1,
  )
  allowed = set(
    _rows(
      rlu.load_rlu_atari(
        "pong", variant="rlu_atari_checkpoints", checkpoints=[0, 2], data_dir=data_dir, frame_stack=4
      ).materialize()
    )
  )
  it = rlu.stream_rlu_atari("pong", 3, **kwargs)
  for _ in range(7):  # 11 transitions per epoch: past the first epoch
    assert set(_rows(next(it))) <= allowed
  it.save_state(tmp_path / "position")
  want = [next(it) for _ in range(6)]
  fresh = rlu.stream_rlu_atari("pong", 3, **kwargs)
  fresh.restore_state(tmp_path / "position")
  for a, b in zip(want, [next(fresh) for _ in range(6)]):
    for x, y in zip(a, b):
      np.testing.assert_array_equal(x, y)


class _StubEnv:
  """Scripted rewards beyond [-1, 1] to check clipping; ends by game over after len(rewards) steps."""

  def __init__(self, rewards):
    self._rewards = rewards
    self.episode_score = 0.0

  def reset(self):
    import dm_env

    self._t = 0
    self.episode_score = 0.0
    return dm_env.restart(np.zeros((84, 84, 4), np.uint8))

  def step(self, action):
    import dm_env

    r = self._rewards[self._t]
    self._t += 1
    self.episode_score += r
    obs = np.full((84, 84, 4), self._t, np.uint8)
    return (
      dm_env.termination(np.float32(r), obs) if self._t == len(self._rewards) else dm_env.transition(np.float32(r), obs)
    )


def test_play_episode_clips_rewards():
  ep, score = gen.play_episode(_StubEnv([4.0, -7.0, 0.5, 1.0]), lambda obs: 2, episode_id=5, checkpoint_id=9)
  assert score == pytest.approx(-1.5)
  np.testing.assert_allclose(ep["steps"]["reward"], [1.0, -1.0, 0.5, 1.0, 0.0])
  assert ep["episode_return"] == pytest.approx(1.5) and ep["episode_return"].dtype == np.float32
  np.testing.assert_array_equal(ep["steps"]["discount"], [1, 1, 1, 0, 0])
  assert ep["steps"]["is_terminal"].tolist() == [False] * 4 + [True]
  assert ep["steps"]["observation"].shape == (5, 84, 84, 1)
  assert int(ep["checkpoint_id"]) == 9 and int(ep["episode_id"]) == 5


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> Path:
  """A real Pong dataset: 2 random-policy episodes for each of checkpoints 0 and 4, 160 frames each."""
  root = tmp_path_factory.mktemp("generated")
  gen.generate_dataset("pong", root, episodes=2, max_frames=160, seed=1, checkpoint_ids=(0, 4))
  return root


def test_generator_writes_the_rlu_schema(generated):
  import tensorflow_datasets as tfds

  tmp_path = generated
  path = gen.dataset_dir(generated, "pong")
  assert path == tmp_path / "rlu_atari" / "Pong_run_1" / "1.3.0"
  builder = tfds.builder("rlu_atari/Pong_run_1", data_dir=str(tmp_path))  # the registered TFDS builder
  features = tfds.builder_from_directory(str(path)).info.features
  steps = features["steps"]
  assert isinstance(steps["observation"], tfds.features.Image)
  assert steps["observation"].shape == (84, 84, 1) and steps["observation"].np_dtype == np.uint8
  assert steps["observation"].encoding_format == "png"
  want = {
    "action": np.int64,
    "reward": np.float32,
    "discount": np.float32,
    "is_first": np.bool_,
    "is_last": np.bool_,
    "is_terminal": np.bool_,
  }
  assert sorted(steps.keys()) == sorted(list(want) + ["observation"])
  for k, dtype in want.items():
    assert steps[k].np_dtype == dtype, k
  episode_fields = sorted(k for k in features.keys() if k != "steps")
  assert episode_fields == ["checkpoint_id", "episode_id", "episode_return"]
  assert features["episode_id"].np_dtype == np.int64 and features["checkpoint_id"].np_dtype == np.int64
  assert features["episode_return"].np_dtype == np.float32
  episodes = list(tfds.as_numpy(builder.as_dataset(split="train")))
  assert len(episodes) == 4 and sorted(int(e["checkpoint_id"]) for e in episodes) == [0, 0, 4, 4]
  for e in episodes:
    st = {k: np.stack([s[k] for s in e["steps"]]) for k in want}
    obs = np.stack([s["observation"] for s in e["steps"]])
    assert obs.shape == (41, 84, 84, 1) and obs.dtype == np.uint8  # 160 frames = 40 steps + s_T
    assert st["is_first"][0] and st["is_last"][-1] and st["is_last"].sum() == 1
    assert not st["is_terminal"].any() and st["discount"][-1] == 1.0  # truncated by the frame cap
    assert np.all(np.abs(st["reward"]) <= 1.0)
    assert e["episode_return"] == pytest.approx(st["reward"][:-1].sum())
    assert st["action"].max() < 6
  meta = json.loads((path / "rbve_metadata.json").read_text())
  assert meta["num_actions"] == 6 and meta["protocol"]["action_set"] == "minimal"
  store = rlu.load_rlu_atari(tmp_path / "rlu_atari", frame_stack=4)
  assert len(store) == 4 * 40 and store.observation_spec.shape == (84, 84, 4)


def test_atari_agent_trains_on_generated_data(generated, tmp_path, monkeypatch):
  import jax

  from rbve import datasets
  from rbve.agents.config import ATARI_FIELDS
  from rbve.cli import main

  table5 = builders.builder_for("BRr", atari=True).config
  assert (
    table5.network,
    table5.batch_size,
    table5.target_update_period,
    table5.learning_rate,
    table5.discount,
    table5.frame_stack,
  ) == ("nature_dqn", 256, 2500, 1e-4, 0.99, 4)
  store = rlu.load_rlu_atari(generated / "rlu_atari", frame_stack=4)
  overrides = dict(ATARI_FIELDS, batch_size=8)
  builder = builders.builder_for("BRr", **overrides)
  spec = builders.EnvironmentSpec.from_store(store)
  assert spec == builders.EnvironmentSpec((84, 84, 4), np.dtype(np.uint8), 6)
  networks = builder.make_networks(spec)
  learner = builder.make_learner(networks, spec, updates_per_call=1)
  state = learner.init(jax.random.PRNGKey(0))
  start = jax.tree.map(np.asarray, state.params)
  ds = datasets.device_store(store)
  for _ in range(3):
    state, metrics = learner.update(state, ds)
  assert np.isfinite(metrics["loss"])
  moved = jax.tree.map(lambda a, b: float(np.abs(np.asarray(a) - b).max()), state.params, start)
  assert max(jax.tree.leaves(moved)) > 0.0
  # The update loop as it runs on a GPU (K = 100 there, 3 here): K updates in one compiled call that
  # samples the device store inside it. Under a transfer guard nothing moves between host and device
  # implicitly, and the call fetches once: its K-averaged metrics, a few scalars.
  learner_k = builder.make_learner(networks, spec, updates_per_call=3)
  state_k = learner_k.init(jax.random.PRNGKey(0))
  learner_k.update(state_k, ds)  # compiles
  real_get, fetched = jax.device_get, []
  monkeypatch.setattr(jax, "device_get", lambda x: fetched.append(jax.tree.leaves(x)) or real_get(x))
  with jax.transfer_guard("disallow"):
    after, _ = learner_k.update(state_k, ds)
  monkeypatch.undo()
  assert int(real_get(after.step)) == int(real_get(state_k.step)) + 3
  assert len(fetched) == 1 and all(np.size(leaf) == 1 for leaf in fetched[0])
  # A trained run's checkpoint as the behaviour policy of a new dataset: tests/experiments/test_restore.py.
  out = tmp_path / "agent_data"
  assert (
    main(["dataset", "atari", "--game", "pong", "--episodes", "1", "--out", str(out), "--policy", "checkpoint"]) == 2
  )  # a path is missing: a clear error, no traceback
