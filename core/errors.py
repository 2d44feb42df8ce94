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
