"""TensorBoard event files written without TensorFlow: scalar summaries in TFRecord framing.

A file is a sequence of records, each [uint64 length][uint32 masked CRC-32C of the length][data][uint32
masked CRC-32C of the data] (little-endian), masked(c) = ((c >> 15) | (c << 17)) + 0xa282ead8 mod 2^32.
The first record's data is an `Event` proto with `file_version = "brain.Event:2"`; each later one an
`Event{wall_time, step, summary}` whose `Summary.Value`s carry a tag, the 'scalars' plugin metadata and a
0-d DT_FLOAT `TensorProto`: what `tf.summary.scalar` writes, so TensorBoard and
`tf.compat.v1.train.summary_iterator` read the files as TensorFlow's own (tests/experiments/test_logging.py).
The protos are encoded by hand (their field numbers below): a run that reads its dataset from the episode
cache then needs no TensorFlow at all.
"""

from __future__ import annotations

import struct
from typing import Iterable

import numpy as np

_POLY = 0x82F63B78  # CRC-32C (Castagnoli), reflected


def _table() -> list[int]:
  table = []
  for n in range(256):
    c = n
    for _ in range(8):
      c = (c >> 1) ^ _POLY if c & 1 else c >> 1
    table.append(c)
  return table


_TABLE = _table()


def crc32c(data: bytes) -> int:
  """CRC-32C of `data` (crc32c(b"123456789") == 0xE3069283)."""
  c = 0xFFFFFFFF
  for b in data:
    c = _TABLE[(c ^ b) & 0xFF] ^ (c >> 8)
  return c ^ 0xFFFFFFFF


def masked_crc32c(data: bytes) -> int:
  c = crc32c(data)
  return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def record(data: bytes) -> bytes:
  """One TFRecord framing `data`."""
  length = struct.pack("<Q", len(data))
  return length + struct.pack("<I", masked_crc32c(length)) + data + struct.pack("<I", masked_crc32c(data))


# -- protobuf wire format: (field number << 3) | wire type; 0 varint, 1 64-bit, 2 length-delimited, 5 32-bit


def _varint(n: int) -> bytes:
  n &= (1 << 64) - 1  # negative int64s as two's complement, as protobuf does
  out = bytearray()
  while True:
    byte = n & 0x7F
    n >>= 7
    if n:
      out.append(byte | 0x80)
    else:
      out.append(byte)
      return bytes(out)


def _field(number: int, payload: bytes) -> bytes:
  return _varint(number << 3 | 2) + _varint(len(payload)) + payload


_SCALARS_METADATA = _field(1, _field(1, b"scalars"))  # SummaryMetadata.plugin_data{plugin_name}
_FLOAT_SCALAR = _varint(1 << 3 | 0) + _varint(1) + _field(2, b"")  # TensorProto.dtype DT_FLOAT, shape []


def _value(tag: str, value: float) -> bytes:
  """Summary.Value{tag (1), tensor (8): TensorProto{dtype, tensor_shape, float_val (5, packed)}, metadata (9)}."""
  with np.errstate(over="ignore"):  # beyond float32's range: +-inf, as tf.constant(value, tf.float32) gives
    single = np.asarray(value, "<f4").tobytes()
  tensor = _FLOAT_SCALAR + _field(5, single)
  return _field(1, tag.encode()) + _field(8, tensor) + _field(9, _SCALARS_METADATA)


def file_version_event(wall_time: float) -> bytes:
  """Event{wall_time (1, double), file_version (3)}."""
  return _varint(1 << 3 | 1) + struct.pack("<d", wall_time) + _field(3, b"brain.Event:2")


def scalars_event(wall_time: float, step: int, scalars: Iterable[tuple[str, float]]) -> bytes:
  """Event{wall_time (1), step (2, int64), summary (5): Summary{value (1, repeated)}}."""
  summary = b"".join(_field(1, _value(tag, value)) for tag, value in scalars)
  return _varint(1 << 3 | 1) + struct.pack("<d", wall_time) + _varint(2 << 3 | 0) + _varint(step) + _field(5, summary)
