"""TensorBoard event files written without TensorFlow read back with TensorFlow's own reader: every tag,
step and value, the scalars plugin, and the records' checksums."""

from __future__ import annotations

import numpy as np
import pytest

from rbve.experiments import tensorboard_events
from rbve.experiments.logging import TensorBoardLogger


def test_crc32c_and_record_framing_by_hand():
  assert tensorboard_events.crc32c(b"123456789") == 0xE3069283  # the standard check value of CRC-32C
  assert tensorboard_events.crc32c(b"") == 0
  c = 0xE3069283
  assert tensorboard_events.masked_crc32c(b"123456789") == (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF
  framed = tensorboard_events.record(b"abc")
  assert len(framed) == 8 + 4 + 3 + 4 and framed[:8] == (3).to_bytes(8, "little") and framed[12:15] == b"abc"


def test_events_read_back_with_tensorflow(tmp_path):
  from rbve.datasets.tensorflow_import import tf_module

  tf = tf_module()
  logger = TensorBoardLogger(tmp_path / "tb")
  rows = [{"step": 100 * i, "loss": 1.5 / (i + 1), "q_mean": -3.25 * i, "note": "x", "flag": True} for i in range(13)]
  for row in rows:
    logger.write("train", row)
  logger.write("eval", {"step": 1200, "eval_return": 0.5, "huge": 1e300})
  logger.close()
  files = sorted((tmp_path / "tb").glob("events.out.tfevents.*"))
  assert files == [logger.path]
  events = list(tf.compat.v1.train.summary_iterator(str(logger.path)))  # checks every record's CRCs
  assert events[0].file_version == "brain.Event:2"
  got = {}
  for event in events[1:]:
    for value in event.summary.value:
      assert value.metadata.plugin_data.plugin_name == "scalars"
      got[(value.tag, event.step)] = float(tf.make_ndarray(value.tensor))
  want = {(f"train/{k}", r["step"]): float(np.float32(r[k])) for r in rows for k in ("loss", "q_mean", "flag")}
  want[("eval/eval_return", 1200)] = 0.5
  want[("eval/huge", 1200)] = float("inf")  # beyond float32: inf, as TensorFlow's writer gave
  assert got == want  # the text column is left out, the bool written as 1.0


def test_a_damaged_event_file_is_refused_by_tensorflows_reader(tmp_path):
  """The checksums are real: one changed byte makes TensorFlow's reader fail (so the test above can)."""
  from rbve.datasets.tensorflow_import import tf_module

  tf = tf_module()
  logger = TensorBoardLogger(tmp_path)
  logger.write("train", {"step": 1, "loss": 2.0})
  logger.close()
  data = bytearray(logger.path.read_bytes())
  data[-6] ^= 0xFF
  logger.path.write_bytes(bytes(data))
  with pytest.raises(tf.errors.DataLossError):
    list(tf.compat.v1.train.summary_iterator(str(logger.path)))
