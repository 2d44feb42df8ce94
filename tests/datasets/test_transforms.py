"""Episode -> transition transforms against hand-computed values (pure numpy, no TensorFlow)."""

import sys

import numpy as np
import pytest

from rbve.datasets import testing as helpers_rlds
from rbve.datasets import transforms  # noqa: E402
from rbve.datasets.rlds_reader import Episodes  # noqa: E402
from rbve.datasets.store import TransitionStore  # noqa: E402
from rbve.errors import ConfigError  # noqa: E402

GAMMA = 0.9


def standard(**kwargs) -> Episodes:
  return Episodes.concatenate("hand", helpers_rlds.standard_episodes(), metadata={"num_actions": 3})


def transitions(n_step=1, frame_stack=1, episodes=None, **kwargs):
  store = TransitionStore.from_episodes(
    episodes or standard(), discount=GAMMA, n_step=n_step, frame_stack=frame_stack, **kwargs
  )
  return store, store.materialize()


# Standard episodes (see helpers_rlds.standard_episodes):
#   ep0 terminal,  r = 1, 2, 3, 4,  a = 0, 1, 2, 0 (final 0), s = 0..4
#   ep1 truncated, r = 10, 20, 30,  a = 1, 1, 2   (final 2), s = 100..103
#   ep2 terminal,  r = 5,           a = 2         (final 0), s = 200, 201
EXPECTED = {
  1: dict(
    reward=[1, 2, 3, 4, 10, 20, 30, 5],
    discount=[0.9, 0.9, 0.9, 0, 0.9, 0.9, 0.9, 0],
    next_obs=[1, 2, 3, 4, 101, 102, 103, 201],
    next_action=[1, 2, 0, 0, 1, 2, 2, 0],
  ),
  2: dict(
    reward=[1 + 0.9 * 2, 2 + 0.9 * 3, 3 + 0.9 * 4, 4, 10 + 0.9 * 20, 20 + 0.9 * 30, 30, 5],
    discount=[0.81, 0.81, 0, 0, 0.81, 0.81, 0.9, 0],
    next_obs=[2, 3, 4, 4, 102, 103, 103, 201],
    next_action=[2, 0, 0, 0, 2, 2, 2, 0],
  ),
  3: dict(
    reward=[1 + 1.8 + 0.81 * 3, 2 + 2.7 + 0.81 * 4, 3 + 0.9 * 4, 4, 10 + 18 + 0.81 * 30, 20 + 27, 30, 5],
    discount=[0.729, 0, 0, 0, 0.729, 0.81, 0.9, 0],
    next_obs=[3, 4, 4, 4, 103, 103, 103, 201],
    next_action=[0, 0, 0, 0, 2, 2, 2, 0],
  ),
}
RETURN_TO_GO = [
  1 + 0.9 * (2 + 0.9 * (3 + 0.9 * 4)),
  2 + 0.9 * (3 + 0.9 * 4),
  3 + 0.9 * 4,
  4,
  10 + 0.9 * (20 + 0.9 * 30),
  20 + 0.9 * 30,
  30,
  5,
]


@pytest.mark.parametrize("n_step", [1, 2, 3])
def test_n_step_targets_match_hand_computed(n_step):
  _, t = transitions(n_step=n_step)
  want = EXPECTED[n_step]
  np.testing.assert_allclose(t.observation[:, 0], [0, 1, 2, 3, 100, 101, 102, 200])
  np.testing.assert_array_equal(t.action, [0, 1, 2, 0, 1, 1, 2, 2])
  np.testing.assert_allclose(t.reward, want["reward"], rtol=1e-6)
  np.testing.assert_allclose(t.discount, want["discount"], rtol=1e-6)
  np.testing.assert_allclose(t.next_observation[:, 0], want["next_obs"])
  np.testing.assert_array_equal(t.next_action, want["next_action"])
  np.testing.assert_allclose(t.return_to_go, RETURN_TO_GO, rtol=1e-6)  # independent of n
  np.testing.assert_allclose(t.episode_return, [10] * 4 + [60] * 3 + [5])
  # SARSA has no target where a_{t+n} is the truncated ep1's final padding action: its last n
  # transitions (those that bootstrap from s = 103); terminal ends are valid (discount 0 there)
  want_valid = [True] * 4 + [i < 3 - n_step for i in range(3)] + [True]
  np.testing.assert_array_equal(t.next_action_valid, want_valid)
  assert t.next_action_valid.dtype == bool


def test_dtypes_and_spec():
  store, t = transitions()
  assert t.observation.dtype == np.float32 and t.action.dtype == np.int32 and t.next_action.dtype == np.int32
  for f in ("reward", "discount", "return_to_go", "episode_return"):
    assert getattr(t, f).dtype == np.float32
  assert store.num_actions == 3 and len(store) == 8
  assert store.frames.shape == (11, 2)  # every step's observation once (8 transitions + 3 final steps)
  assert store.obs_index.dtype == np.int32 and store.obs_index.shape == (8, 1)


def test_terminal_by_is_terminal_alone_and_truncation_by_dataset_discount():
  # ep a: terminal but the dataset discount stays 1: is_terminal alone cuts the bootstrap.
  # ep b: truncated with a dataset discount 0.5 on its first transition (kept in the product).
  eps = [
    helpers_rlds.make_episode([1, 1], terminal=True, discounts=[1, 1]),
    helpers_rlds.make_episode([2, 4], terminal=False, discounts=[0.5, 1.0], base=10),
  ]
  _, t = transitions(n_step=2, episodes=Episodes.concatenate("x", eps))
  np.testing.assert_allclose(t.discount, [0, 0, 0.81 * 0.5, 0.9], rtol=1e-6)
  np.testing.assert_allclose(t.reward, [1 + 0.9, 1, 2 + 0.9 * 0.5 * 4, 4], rtol=1e-6)
  np.testing.assert_allclose(t.return_to_go, [1 + 0.9, 1, 2 + 0.45 * 4, 4], rtol=1e-6)
  np.testing.assert_array_equal(t.next_action_valid, [True, True, False, False])
  # A truncated end whose dataset discount is 0 needs no next action: its SARSA target r stays.
  cut = [helpers_rlds.make_episode([2, 4], terminal=False, discounts=[1.0, 0.0], base=10)]
  _, t = transitions(n_step=1, episodes=Episodes.concatenate("x", cut))
  np.testing.assert_allclose(t.discount, [0.9, 0])
  np.testing.assert_array_equal(t.next_action_valid, [True, True])


def test_frame_stacking_repeats_first_frame_within_episode():
  store, t = transitions(frame_stack=2)
  assert store.observation_spec.shape == (4,)  # (2,) frames concatenated on the last axis
  np.testing.assert_allclose(
    t.observation[:5], [[0, 0, 0, 0], [0, 0, 1, 1], [1, 1, 2, 2], [2, 2, 3, 3], [100, 100, 100, 100]]
  )
  np.testing.assert_allclose(
    t.next_observation[:5], [[0, 0, 1, 1], [1, 1, 2, 2], [2, 2, 3, 3], [3, 3, 4, 4], [100, 100, 101, 101]]
  )
  store, t = transitions(frame_stack=4, n_step=3)
  first = t.observation[:, ::2]  # one entry per frame
  np.testing.assert_allclose(
    first,
    [
      [0, 0, 0, 0],
      [0, 0, 0, 1],
      [0, 0, 1, 2],
      [0, 1, 2, 3],
      [100, 100, 100, 100],
      [100, 100, 100, 101],
      [100, 100, 101, 102],
      [200, 200, 200, 200],
    ],
  )
  np.testing.assert_allclose(
    t.next_observation[:, ::2],
    [
      [0, 1, 2, 3],
      [1, 2, 3, 4],
      [1, 2, 3, 4],
      [1, 2, 3, 4],
      [100, 101, 102, 103],
      [100, 101, 102, 103],
      [100, 101, 102, 103],
      [200, 200, 200, 201],
    ],
  )
  assert store.frames.shape == (11, 2)  # stacking never copies frames into the store


def test_image_frames_stack_on_channel_axis():
  eps = [helpers_rlds.make_episode([0, 0, 0], terminal=True, obs_shape=(3, 3, 1), obs_dtype=np.uint8, base=7)]
  store, t = transitions(frame_stack=4, episodes=Episodes.concatenate("img", eps))
  assert store.observation_spec == ((3, 3, 4), np.uint8)
  assert t.observation.shape == (3, 3, 3, 4) and t.observation.dtype == np.uint8
  np.testing.assert_array_equal(t.observation[:, 1, 2, :], [[7, 7, 7, 7], [7, 7, 7, 8], [7, 7, 8, 9]])
  np.testing.assert_array_equal(t.next_observation[:, 0, 0, :], [[7, 7, 7, 8], [7, 7, 8, 9], [7, 8, 9, 10]])


def test_suffix_scan_matches_loop_on_long_random_segments():
  rng = np.random.default_rng(0)
  lengths = rng.integers(1, 300, size=40)
  offsets = np.concatenate([[0], np.cumsum(lengths)])
  reward = rng.normal(size=offsets[-1])
  discount = rng.choice([1.0, 1.0, 1.0, 0.5, 0.0], size=offsets[-1])
  got = transforms.returns_to_go(reward, discount, offsets, 0.97)
  want = np.zeros_like(reward)
  for lo, hi in zip(offsets[:-1], offsets[1:]):  # reference: the plain backward recursion
    g = 0.0
    for i in range(hi - 1, lo - 1, -1):
      g = 0.0 if i == hi - 1 else reward[i] + 0.97 * discount[i] * g
      want[i] = g
  np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)


def test_transition_subsampling_is_seeded_and_close_to_fraction():
  eps = Episodes.concatenate("r", helpers_rlds.random_episodes(60, seed=3, max_len=60))
  full = transforms.build_transitions(eps)
  a = transforms.build_transitions(eps, fraction=0.3, subsample="transitions", seed=1)
  b = transforms.build_transitions(eps, fraction=0.3, subsample="transitions", seed=1)
  c = transforms.build_transitions(eps, fraction=0.3, subsample="transitions", seed=2)
  np.testing.assert_array_equal(a.step, b.step)
  assert not np.array_equal(a.step, c.step)
  assert abs(len(a.step) / len(full.step) - 0.3) < 0.05
  kept = np.isin(full.step, a.step)  # the kept transitions carry their whole-episode targets
  np.testing.assert_array_equal(full.return_to_go[kept], a.return_to_go)
  np.testing.assert_array_equal(full.reward[kept], a.reward)


def test_transition_subsampling_compacts_frames():
  eps = Episodes.concatenate("r", helpers_rlds.random_episodes(40, seed=4))
  full = TransitionStore.from_episodes(eps, frame_stack=2)
  part = TransitionStore.from_episodes(eps, frame_stack=2, fraction=0.25, subsample="transitions", seed=0)
  used = np.unique(np.concatenate([part.obs_index.ravel(), part.next_obs_index.ravel()]))
  np.testing.assert_array_equal(used, np.arange(len(part.frames)))  # only referenced frames are kept
  assert len(part.frames) < len(full.frames)
  sub, ref = part.materialize(), full.materialize()
  rows = {tuple(r) for r in np.concatenate([ref.observation, ref.next_observation], 1)}
  assert all(tuple(r) in rows for r in np.concatenate([sub.observation, sub.next_observation], 1))


@pytest.mark.parametrize(
  "kwargs", [dict(n_step=0), dict(frame_stack=0), dict(discount=1.5), dict(fraction=0.0), dict(subsample="steps")]
)
def test_bad_options_raise_config_error(kwargs):
  with pytest.raises(ConfigError):
    transforms.build_transitions(standard(), **kwargs)


def test_importing_the_data_layer_loads_neither_tensorflow_nor_jax():
  import subprocess

  code = (
    "import sys, rbve.datasets; "
    "print(sorted(m for m in ('tensorflow', 'jax', 'tensorflow_datasets') if m in sys.modules))"
  )
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
  assert out.strip() == "[]"


def test_tensorflow_is_imported_without_keras_and_keras_still_imports_afterwards():
  """tf_module() keeps TensorFlow's eager Keras import out of start-up (decision 0123); a user's
  `import keras` and `tf.keras` work afterwards, and a Keras the process imported first is left alone."""
  import subprocess

  code = (
    "import sys\n"
    "from rbve.datasets.tensorflow_import import tfds_module, tf_module\n"
    "tf = tf_module(); tfds_module()\n"
    "before = 'keras' in sys.modules\n"
    "import keras\n"
    "print(before, tf.keras.layers.Dense(2).units, type(keras.layers.Dense(3)).__name__)\n"
  )
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
  assert out.split() == ["False", "2", "Dense"]
  first = (
    "import sys, keras\n"
    "from rbve.datasets.tensorflow_import import tf_module\n"
    "tf_module()\n"
    "print(sys.modules['keras'] is keras)\n"
  )
  out = subprocess.run([sys.executable, "-c", first], capture_output=True, text=True, check=True).stdout
  assert out.strip() == "True"
