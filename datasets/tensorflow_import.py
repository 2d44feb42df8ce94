"""TensorFlow and tensorflow-datasets, imported when first needed, quietly and off the GPU.

TensorFlow is the optional `data` extra and slow to import, so the data layer imports it here, inside
these two functions, and nowhere at module level (docs/decisions/0036-tensorflow-lazy-and-off-the-gpu.md).
"""

from __future__ import annotations

import logging
import os


def tf_module():
  """Imports TensorFlow quietly (no GPU: JAX owns accelerators) and returns it."""
  os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
  os.environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "0")
  import tensorflow as tf

  logging.getLogger("tensorflow").setLevel(logging.ERROR)  # deprecation notices from tfds' decoders
  logging.getLogger("absl").addFilter(_quiet_tfds)
  try:
    tf.config.set_visible_devices([], "GPU")
  except (RuntimeError, ValueError):  # already initialised: leave it
    pass
  return tf


def _quiet_tfds(record: logging.LogRecord) -> bool:
  return "is deprecated" not in record.getMessage()


def tfds_module():
  tf_module()
  import tensorflow_datasets as tfds

  return tfds
