"""Error types the library raises for bad input; the CLI prints them without a traceback."""


class RbveError(Exception):
  """Base class: a problem with the user's input or configuration, stated with its fix."""


class DatasetError(RbveError, ValueError):
  """A dataset is missing, malformed or inconsistent, or its files cannot be read.

  The message names the dataset, the episode or field (and for a storage fault the shard file), what
  was expected and what was found, and what to do.
  """


class ConfigError(RbveError, ValueError):
  """An experiment or agent configuration is invalid."""


class NonFiniteLossError(RbveError, FloatingPointError):
  """Training produced a non-finite loss; the run stops rather than writing NaN checkpoints."""


class CheckpointError(RbveError, ValueError):
  """A checkpoint cannot be restored: unreadable, of another format, or of another tree structure."""


class CheckpointNotFoundError(RbveError, FileNotFoundError):
  """No complete checkpoint where one was asked for."""


class CheckpointWriteError(RbveError, OSError):
  """Writing a checkpoint failed (full disk, permissions); the previous checkpoint is kept."""


class RunRecordError(ConfigError):
  """A run directory has no run record (run.json), or one of another format version."""


class LockedError(RbveError, RuntimeError):
  """A directory (a run's workdir, a study's output, a dataset root) is in use by another process.

  The message names the holder (pid, host, since when, its command) and the fix (rbve.locks)."""


class StopRequested(RbveError):
  """SIGTERM or SIGINT asked the process to stop; the work in flight was finished and checkpointed.

  `step` is the update step the checkpoint holds (None where there is no step, e.g. an evaluator);
  the CLI prints one line and exits with STOPPED_EXIT_CODE (rbve.signals)."""

  def __init__(self, message: str, step: int | None = None):
    super().__init__(message)
    self.step = step


class DiskFullError(RbveError, OSError):
  """A write failed for lack of space (ENOSPC); the message names the path, says what was kept, and the fix."""
