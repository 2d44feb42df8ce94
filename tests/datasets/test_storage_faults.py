"""Storage faults in real TFDS files written by write_rlds: one DatasetError naming the shard, in every
reading path (in memory, streaming, the CLI), and `rbve dataset verify` listing each bad shard.

The dataset has 12 episodes in 3 shards of 4 (episodes 0-3, 4-7, 8-11). Each fault damages a copy.
"""

import os
import shutil
import struct
from pathlib import Path

import jax
import numpy as np
import pytest

from rbve import cli  # noqa: E402
from rbve.datasets import read_episodes  # noqa: E402
from rbve.datasets import testing as helpers_rlds
from rbve.datasets.iterators import streaming_iterator  # noqa: E402
from rbve.datasets.rlds_reader import iter_episodes, open_source, read_failure, tf_module  # noqa: E402
from rbve.datasets.verify import verify_dataset  # noqa: E402
from rbve.errors import DatasetError  # noqa: E402

SHARD = "rbve_dataset-train.tfrecord-{:05d}"


@pytest.fixture(scope="module")
def sound(tmp_path_factory):
  episodes = helpers_rlds.random_episodes(12, seed=1, min_len=3, max_len=10, obs_shape=(50,))  # catch-shaped
  return helpers_rlds.write_episodes(
    tmp_path_factory.mktemp("sound") / "ds", episodes, max_examples_per_shard=4, metadata={"num_actions": 3}
  )


def record_offsets(path: Path) -> list[tuple[int, int]]:
  """(start, length of data) of each TFRecord: [u64 length][u32 crc][data][u32 crc]."""
  data, out, at = path.read_bytes(), [], 0
  while at < len(data):
    (n,) = struct.unpack("<Q", data[at : at + 8])
    out.append((at, n))
    at += 8 + 4 + n + 4
  return out


def truncate(ds: Path, shard: int) -> None:
  """Cuts the shard in the middle of its third record (two whole records stay)."""
  f = ds / SHARD.format(shard)
  start, n = record_offsets(f)[2]
  os.truncate(f, start + 12 + n // 2)


def corrupt(ds: Path, shard: int) -> None:
  """Overwrites 8 bytes in the middle of the data of the shard's second record."""
  f = ds / SHARD.format(shard)
  start, n = record_offsets(f)[1]
  with open(f, "r+b") as fh:
    fh.seek(start + 12 + n // 2)
    fh.write(b"\xde\xad\xbe\xef" * 2)


def remove(ds: Path, shard: int) -> None:
  (ds / SHARD.format(shard)).unlink()


def unreadable(ds: Path, shard: int) -> None:
  f = ds / SHARD.format(shard)
  f.chmod(0)
  if os.access(f, os.R_OK):
    pytest.skip("running as a user who reads any file (root): permission faults cannot be made")


def bad_info(ds: Path, shard: int) -> None:
  (ds / "dataset_info.json").write_text("{not json")


FAULTS = {"truncated": truncate, "corrupt": corrupt, "missing": remove, "permission": unreadable}
CLI_FAULTS = dict(FAULTS, info=bad_info)
# the record of the shard that is the first that cannot be read (the message names its episode)
FIRST_BAD = {"truncated": 2, "corrupt": 1, "missing": None, "permission": None}


def damaged(sound: Path, tmp_path: Path, fault: str, shard: int = 1) -> Path:
  ds = tmp_path / f"ds_{fault}"
  shutil.copytree(sound, ds)
  CLI_FAULTS[fault](ds, shard)
  return ds


def named_file(fault: str, shard: int) -> str:
  """What the one-line error must name: the shard, or the metadata file."""
  return "dataset_info.json" if fault == "info" else SHARD.format(shard)


def assert_names_shard(error: DatasetError, ds: Path, shard: int, fault: str) -> None:
  text = str(error)
  assert str(ds) in text and SHARD.format(shard) in text, text
  assert "fetch that shard again" in text and f"rbve dataset verify {ds}" in text, text
  if fault == "truncated":
    assert "the file is truncated" in text, text
  if FIRST_BAD[fault] is not None:
    assert f"episode {4 * shard + FIRST_BAD[fault]} (record {FIRST_BAD[fault]} of the shard)" in text, text
  assert isinstance(error.__cause__, tf_module().errors.OpError), repr(error.__cause__)


def test_sound_dataset_reads_and_verifies(sound):
  assert read_episodes(sound).num_episodes == 12
  report = verify_dataset(sound)
  assert report.ok and report.episodes == 12 and [s.ok for s in report.shards] == [True] * 3


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_fault_in_memory_names_the_shard(sound, tmp_path, fault):
  ds = damaged(sound, tmp_path, fault)
  with pytest.raises(DatasetError) as info:
    read_episodes(ds)
  assert_names_shard(info.value, ds, 1, fault)


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_fault_while_streaming_names_the_shard(sound, tmp_path, fault):
  ds = damaged(sound, tmp_path, fault, shard=2)
  stream = streaming_iterator(ds, 4, shuffle_buffer=8, repeat=False, drop_remainder=False)
  with pytest.raises(DatasetError) as info:
    for _ in range(1000):
      next(stream)
  assert_names_shard(info.value, ds, 2, fault)


def test_read_failing_after_episodes_were_delivered_is_named(sound, tmp_path):
  """A path failing mid-read: episodes of the first shards come out, then the read of shard 2 fails."""
  ds = damaged(sound, tmp_path, "missing", shard=2)
  got = []
  with pytest.raises(DatasetError) as info:
    for index, _ in iter_episodes(open_source(ds)):
      got.append(index)
  assert got == list(range(8))  # shards 0 and 1 were read whole before the failure
  assert_names_shard(info.value, ds, 2, "missing")
  assert "the file is missing" in str(info.value)


def test_errors_naming_a_shard_are_mapped(sound):
  """Errors that name their file (permission denied, a remote read failing) name that shard, even when
  it reads back whole afterwards (then the message says the fault was transient)."""
  tf = tf_module()
  path = str(sound / SHARD.format(2))
  opened = open_source(sound)
  for error in (
    tf.errors.PermissionDeniedError(None, None, f"{path}; Permission denied"),
    tf.errors.UnavailableError(None, None, f"Error reading {path}: connection reset"),
  ):
    mapped = read_failure([opened], error)
    assert isinstance(mapped, DatasetError) and "transient" in str(mapped), str(mapped)
    assert SHARD.format(2) in str(mapped) and type(error).__name__ in str(mapped), str(mapped)


@pytest.mark.parametrize(
  "name, content", [("dataset_info.json", "{not json"), ("features.json", "[1, 2"), ("rbve_metadata.json", "\x00\x01")]
)
def test_unreadable_metadata_is_one_dataset_error(sound, tmp_path, name, content):
  ds = tmp_path / "ds"
  shutil.copytree(sound, ds)
  (ds / name).write_text(content)
  with pytest.raises(DatasetError, match=name.replace(".", r"\.")):
    read_episodes(ds)


# ------------------------------------------------------------------------------------------------ CLI


def _cli(argv, capsys) -> tuple[int, str]:
  code = cli.main(argv)
  err = capsys.readouterr().err
  lines = [line for line in err.splitlines() if line.startswith("rbve")]
  return code, "\n".join(lines) + ("" if "Traceback" not in err else "\nTraceback")


@pytest.mark.parametrize("fault", ["truncated", "corrupt", "missing", "info"])
def test_cli_dataset_stats_prints_one_line(sound, tmp_path, capsys, fault):
  ds = damaged(sound, tmp_path, fault)
  code, err = _cli(["dataset", "stats", str(ds)], capsys)
  assert code == 2 and err.count("\n") == 0 and err.startswith("rbve: error: ") and named_file(fault, 1) in err


@pytest.mark.parametrize(
  "streaming, fault",
  [
    (False, "corrupt"),
    (True, "corrupt"),
    (False, "truncated"),
    (True, "truncated"),
    (False, "missing"),
    (True, "missing"),
    (False, "info"),
    (True, "info"),
  ],
)
def test_cli_train_prints_one_line(sound, tmp_path, capsys, streaming, fault):
  ds = damaged(sound, tmp_path, fault, shard=2)
  argv = [
    "train",
    "--agent",
    "DDQN",
    "--dataset",
    str(ds),
    "--steps",
    "20",
    "--eval-every",
    "10",
    "--eval-episodes",
    "1",
    "--workdir",
    str(tmp_path / "run"),
  ] + (["--streaming"] if streaming else [])
  code, err = _cli(argv, capsys)
  lines = [line for line in err.splitlines() if line.startswith("rbve: error")]
  assert code == 2 and "Traceback" not in err and len(lines) == 1 and named_file(fault, 2) in lines[0], err


# --------------------------------------------------------------------------------------------- verify


@pytest.mark.parametrize("fault", ["truncated", "corrupt", "missing"])
def test_verify_lists_the_bad_shard(sound, tmp_path, capsys, fault):
  ds = damaged(sound, tmp_path, fault)
  report = verify_dataset(ds)
  assert not report.ok
  bad = [s for s in report.shards if not s.ok]
  assert [Path(s.path).name for s in bad] == [SHARD.format(1)], report
  code = cli.main(["dataset", "verify", str(ds)])
  out = capsys.readouterr().out
  assert code == 1 and SHARD.format(1) in out and SHARD.format(0) in out


def test_verify_finds_rlds_rule_breaks_and_count_mismatch(tmp_path, capsys):
  episodes = helpers_rlds.random_episodes(6, seed=2, min_len=3, max_len=6)
  episodes[4]["steps"]["reward"][1] = np.nan  # episode 4, in the second shard
  ds = helpers_rlds.write_episodes(tmp_path / "ds", episodes, max_examples_per_shard=3)
  report = verify_dataset(ds)
  bad = [s for s in report.shards if not s.ok]
  assert [Path(s.path).name for s in bad] == [SHARD.format(1)] and "episode 4" in bad[0].problem, report
  assert cli.main(["dataset", "verify", str(ds)]) == 1
  # a sound copy whose metadata counts one episode more than the files hold
  good = helpers_rlds.write_episodes(tmp_path / "good", episodes[:3], metadata={"episodes": 4})
  report = verify_dataset(good)
  assert not report.ok and any("4" in p and "3" in p for p in report.problems), report
  assert cli.main(["dataset", "verify", str(good)]) == 1
  assert "rbve_metadata.json" in capsys.readouterr().out


# --------------------------------------------------------------------------- a stream meeting a bad shard


def test_stream_stops_at_a_corrupt_shard_and_resumes_exactly_once_replaced(tmp_path, capsys):
  """rbve train --streaming: a shard corrupted after the run started stops it with one error naming the
  shard; the checkpoints already written stay restorable; with the shard fetched again, the same command
  finishes with the learner state of a run that never met the fault, bit for bit."""
  from rbve.experiments import checkpointing

  episodes = helpers_rlds.random_episodes(24, seed=3, min_len=3, max_len=8, obs_shape=(50,))
  good = helpers_rlds.write_episodes(tmp_path / "good", episodes, max_examples_per_shard=4, metadata={"num_actions": 3})
  ds = tmp_path / "ds"
  shutil.copytree(good, ds)

  def train(data, workdir, *extra):
    return _cli(
      [
        "train",
        "--agent",
        "DDQN",
        "--dataset",
        str(data),
        "--streaming",
        "--shuffle-buffer",
        "32",
        "--set",
        "batch_size=16",
        "--steps",
        "48",
        "--eval-every",
        "24",
        "--checkpoint-every",
        "4",
        "--updates-per-call",
        "4",
        "--eval-episodes",
        "1",
        "--no-progress",
        "--no-tensorboard",
        "--workdir",
        str(workdir),
        *extra,
      ],
      capsys,
    )

  assert train(good, tmp_path / "reference")[0] == 0
  assert train(ds, tmp_path / "run", "--stop-after", "8")[0] == 0
  corrupt(ds, 3)
  code, err = train(ds, tmp_path / "run")
  assert code == 2 and "Traceback" not in err and SHARD.format(3) in err and "episode 13 " in err, err
  ckpts = tmp_path / "run" / "checkpoints"
  kept = checkpointing.restore(ckpts)  # the newest checkpoint is complete and restorable
  assert 8 <= kept.step < 48
  shutil.copy(good / SHARD.format(3), ds / SHARD.format(3))  # the shard fetched again
  code, err = train(ds, tmp_path / "run")
  assert code == 0, err
  a = checkpointing.restore(tmp_path / "reference" / "checkpoints").tree["learner"]
  b = checkpointing.restore(ckpts).tree["learner"]
  assert checkpointing.restore(ckpts).step == 48
  for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
      x, y = jax.random.key_data(x), jax.random.key_data(y)
    assert np.asarray(x).tobytes() == np.asarray(y).tobytes()


# ------------------------------------------------------------------------------- bad values in a record


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_observation_names_episode_and_step(tmp_path, bad):
  episodes = helpers_rlds.random_episodes(4, seed=5, min_len=4, max_len=6)
  episodes[2]["steps"]["observation"][3, 1] = bad
  ds = helpers_rlds.write_episodes(tmp_path / "ds", episodes)
  with pytest.raises(
    DatasetError, match=r"episode 2 \(\d+ steps\): observation at step 3 holds " + ("NaN" if np.isnan(bad) else "inf")
  ):
    read_episodes(ds)
  with pytest.raises(DatasetError, match="observation at step 3"):
    next(streaming_iterator(ds, 4, shuffle_buffer=8, repeat=False))
  assert "observation at step 3" in verify_dataset(ds).bad_shards[0].problem


@pytest.mark.parametrize(
  "action, metadata, allowed", [(-1, {}, ">= 0"), (3, {"num_actions": 3}, r"0\.\.2 \(num_actions=3")]
)
def test_action_outside_the_action_set_names_episode_and_step(tmp_path, action, metadata, allowed):
  episodes = helpers_rlds.random_episodes(4, seed=6, min_len=4, max_len=6)
  episodes[1]["steps"]["action"][2] = action
  ds = helpers_rlds.write_episodes(tmp_path / "ds", episodes, metadata=metadata)
  with pytest.raises(
    DatasetError,
    match=rf"episode 1 \(\d+ steps\): action at step 2 is {action}; expected "
    rf"an action in {allowed}",
  ):
    read_episodes(ds)


def test_damaged_stream_position_is_a_checkpoint_error(sound, tmp_path):
  from rbve.errors import CheckpointError

  stream = streaming_iterator(sound, 4, shuffle_buffer=8, seed=0)
  next(stream)
  stream.save_state(tmp_path / "pos")
  for name in ("buffer.npz", "tf_data.index"):
    saved = tmp_path / f"pos_{name}"
    shutil.copytree(tmp_path / "pos", saved)
    (saved / name).write_bytes(b"\x00 not what was written")
    with pytest.raises(CheckpointError, match="the stream's saved position cannot be read"):
      streaming_iterator(sound, 4, shuffle_buffer=8, seed=0).restore_state(saved)


class _ReadRun:
  """A sweep run that reads a dataset (as every run of the experiment commands does first)."""

  def __init__(self, path: str):
    self.path = path

  def __call__(self, spec, run_dir):
    return {"score": float(read_episodes(self.path).num_episodes), "final_return": 0.0}


def test_experiment_sweeps_report_the_shard_per_run_and_go_on(sound, tmp_path):
  """The launcher of the experiment commands (`rbve experiment ...`): a run that meets a bad shard is one
  failure line naming the shard (the command then exits 1); the other runs finish."""
  from rbve.experiments import sweeps
  from rbve.launch import local

  ds = damaged(sound, tmp_path, "corrupt", shard=0)
  preset = sweeps.REDUCED.replace(num_steps=10, epsilons=(0.0,), seeds=(0,))
  specs = sweeps.make_runs(preset, tasks=["catch"], methods=("DDQN", "BR"))

  class Mixed:
    def __call__(self, spec, run_dir):
      return _ReadRun(str(ds if spec.method == "BR" else sound))(spec, run_dir)

  res = local.run_sweep(specs, Mixed(), tmp_path / "out", progress=False)
  assert [r["method"] for r in res.rows] == ["DDQN"]
  ((rid, text),) = res.failures
  assert "BR" in rid and text.startswith("DatasetError: ") and SHARD.format(0) in text and "\n" not in text


def test_a_stream_does_not_save_a_position_past_a_buffered_read_error(sound, tmp_path):
  """tf.data reads ahead: once its buffers hold the corrupt record's error, save_state raises the shard's
  DatasetError instead of writing a position that would replay the error after the shard is replaced."""
  import time

  ds = damaged(sound, tmp_path, "corrupt", shard=2)
  stream = streaming_iterator(ds, 4, shuffle_buffer=4, repeat=False, episodes_per_chunk=1)
  next(stream)  # episodes of shard 0 in the buffer; read-ahead goes on in the background
  with pytest.raises(DatasetError) as info:
    for attempt in range(100):  # until the read-ahead has met the corrupt record (it holds 4+ chunks)
      stream.save_state(tmp_path / f"pos{attempt}")
      time.sleep(0.05)
  assert_names_shard(info.value, ds, 2, "corrupt")
