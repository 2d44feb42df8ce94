"""Load options: one dataclass per kind of loader, checked when built, given to the readers whole."""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from rbve.agents.config import agent_config, atari_config
from rbve.datasets import learner_data, loaders, minari_loader, rlu_atari, rlu_control, rlu_dmlab, sequences, store
from rbve.datasets import options as O
from rbve.datasets import testing as helpers_rlds
from rbve.errors import ConfigError


@pytest.fixture(scope="module")
def episodes_dataset(tmp_path_factory):
  path = tmp_path_factory.mktemp("rand") / "ds"
  return str(helpers_rlds.write_episodes(path, helpers_rlds.random_episodes(30, seed=5, max_len=25)))


READERS = {
  "rlds": store.load_store,
  "rlu_atari": rlu_atari.load_rlu_atari,
  "sequences": sequences.load_sequences,
  "rlu_dmlab": rlu_dmlab.load_rlu_dmlab,
  "rlu_control": rlu_control.load_rlu_control,
  "minari": minari_loader.load_minari,
}


@pytest.mark.parametrize("loader", sorted(READERS))
def test_every_option_is_a_keyword_of_its_reader_with_the_readers_default(loader):
  params = inspect.signature(READERS[loader]).parameters
  defaults = O.options_class(loader)()
  for name, value in defaults.kwargs().items():
    if loader == "rlu_dmlab" and name == "seed":
      continue  # only the stream takes it (the store holds every episode read)
    assert name in params, f"{loader}: option {name} is not a keyword of {READERS[loader].__name__}"
    assert params[name].default == value, (
      f"{loader}: {name} defaults to {value!r}, the reader to {params[name].default!r}"
    )
  assert set(O.OPTIONS) == set(loaders.LOADERS)


def test_the_agent_gives_discount_n_step_and_frame_stack_and_the_user_wins():
  atari = atari_config("DDQN", n_step=3)
  opts = O.options_for("rlu_atari", atari, {"fraction": 0.5, "checkpoints": [1, 2]})
  assert (opts.discount, opts.n_step, opts.frame_stack, opts.fraction) == (0.99, 3, 4, 0.5)
  assert opts.checkpoints == (1, 2)  # a JSON list becomes a tuple
  assert O.options_for("rlds", agent_config("B"), {"discount": 0.9}).discount == 0.9
  seq = O.options_for("sequences", agent_config("B", discount=0.95, frame_stack=2))
  assert seq.discount == 0.95 and not hasattr(seq, "frame_stack")  # sequences stack no frames


def test_unknown_keys_and_bad_values_name_the_loader_and_the_fix():
  with pytest.raises(
    ConfigError, match=r"\['return_bin'\] are not options of loader 'rlds': it takes discount, n_step"
  ):
    O.options_for("rlds", values={"return_bin": "above_mean"})
  with pytest.raises(ConfigError, match="loader 'parquet': expected one of rlds"):
    O.options_for("parquet")
  with pytest.raises(ConfigError, match="n_step=0: expected an integer >= 1"):
    O.options_for("rlds", n_step=0)
  with pytest.raises(ConfigError, match=r"subsample='checkpoints' \(rlu_atari\)|subsample='checkpoints'"):
    O.options_for("rlds", subsample="checkpoints")
  assert O.options_for("rlu_atari", subsample="checkpoints").subsample == "checkpoints"
  with pytest.raises(ConfigError, match=r"variant='rlu' \(rlu_atari\): expected one of"):
    O.options_for("rlu_atari", variant="rlu")
  with pytest.raises(ConfigError, match=r"previous_inputs='last' \(rlu_dmlab\)"):
    O.options_for("rlu_dmlab", previous_inputs="last")
  with pytest.raises(ConfigError, match=r"burn_in=-1 \(sequences\): expected an integer >= 0"):
    O.options_for("sequences", burn_in=-1)
  with pytest.raises(ConfigError, match="wrong type"):
    O.options_for("rlds", fraction="half")


def test_a_loader_takes_only_its_own_options(episodes_dataset):
  read = loaders.get("rlds")
  with pytest.raises(ConfigError, match="loader 'rlds' takes TransitionOptions, found SequenceOptions"):
    read.load(episodes_dataset, O.SequenceOptions())
  half = O.options_for("rlds", fraction=0.5, seed=3)
  kept = read.load(episodes_dataset, half)
  assert np.array_equal(kept.episode_ids, store.load_store(episodes_dataset, fraction=0.5, seed=3).episode_ids)
  device = learner_data.device_data(episodes_dataset, "rlds", half)
  assert device.size == len(kept)


def test_a_stream_of_stacked_batches_keeps_its_position(episodes_dataset, tmp_path):
  opts = O.options_for("rlds", seed=1)
  stream = learner_data.batch_stream(episodes_dataset, 8, 3, "rlds", opts, shuffle_buffer=64)
  first = next(stream)
  assert first.observation.shape[:2] == (3, 8)
  stream.save_state(tmp_path / "pos")
  want = next(stream)
  again = learner_data.batch_stream(episodes_dataset, 8, 3, "rlds", opts, shuffle_buffer=64)
  again.restore_state(tmp_path / "pos")
  np.testing.assert_array_equal(next(again).observation, want.observation)
  plain = learner_data.stacked_batches(iter([{"x": np.zeros(2)}] * 4), 2)
  assert not hasattr(plain, "save_state")  # an iterator without a position gives none
