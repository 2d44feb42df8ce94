"""TensorFlow and tensorflow-datasets, imported when first needed, quietly and off the GPU.

TensorFlow is the optional `data` extra and slow to import, so the data layer imports it here, inside
these two functions, and nowhere at module level (docs/decisions/0036-tensorflow-lazy-and-off-the-gpu.md).
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import tempfile
from typing import Iterator

VERBOSE_ENV = "RBVE_VERBOSE"  # set (the CLI's --verbose) to see TensorFlow's own start-up logging


def verbose() -> bool:
  return os.environ.get(VERBOSE_ENV, "") not in ("", "0")


@contextlib.contextmanager
def quiet_native_stderr() -> Iterator[None]:
  """Hides what native code writes to file descriptor 2 meanwhile (TensorFlow's and absl's C++ start-up
  lines: "Could not find cuda drivers", "failed call to cuInit" on a machine without a GPU), unless
  verbose(); if the block raises, what was written is passed on to stderr with the error."""
  if verbose():
    yield
    return
  sys.stderr.flush()
  saved = os.dup(2)
  with tempfile.TemporaryFile() as captured:
    os.dup2(captured.fileno(), 2)
    try:
      yield
    except BaseException:
      os.dup2(saved, 2)
      captured.seek(0)
      sys.stderr.write(captured.read().decode(errors="replace"))
      raise
    finally:
      os.dup2(saved, 2)
      os.close(saved)


def tf_module():
  """Imports TensorFlow quietly (no GPU: JAX owns accelerators) and returns it."""
  if "tensorflow" in sys.modules:
    return sys.modules["tensorflow"]
  os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "0" if verbose() else "2")
  os.environ.setdefault("TF_ENABLE_ONEDNN_OPTS", "0")
  with quiet_native_stderr(), _without_keras_at_import():
    import tensorflow as tf

    logging.getLogger("tensorflow").setLevel(logging.ERROR)  # deprecation notices from tfds' decoders
    logging.getLogger("absl").addFilter(_quiet_tfds)
    try:
      tf.config.set_visible_devices([], "GPU")
    except (RuntimeError, ValueError):  # already initialised: leave it
      pass
  return tf


def as_written(fn):
  """`fn` for tf.data's map/filter, traced without AutoGraph's rewrite (decision 0128): for functions of
  tensor ops whose Python control flow is on Python values only, where the rewrite gives the same graph
  and costs time on every trace."""
  return tf_module().autograph.experimental.do_not_convert(fn)


@contextlib.contextmanager
def _without_keras_at_import() -> Iterator[None]:
  """TensorFlow's import loads Keras' optimizers eagerly (Keras, SciPy and OpenCV with them: about 3 s
  of every process's start-up) only to register them for Keras SavedModels, which rbve neither writes
  nor reads; it skips that when Keras cannot be imported. Keras is made unimportable for the duration
  of the import only (unless the process already imported it), so `import keras` and `tf.keras` work
  afterwards as usual (docs/decisions/0123)."""
  if "keras" in sys.modules:
    yield
    return
  sys.modules["keras"] = None  # type: ignore[assignment] - the import system's 'not importable' marker
  try:
    yield
  finally:
    if sys.modules.get("keras", 0) is None:
      del sys.modules["keras"]


def _quiet_tfds(record: logging.LogRecord) -> bool:
  return "is deprecated" not in record.getMessage()


def tfds_module():
  tf_module()
  with quiet_native_stderr():
    import tensorflow_datasets as tfds

  return tfds
