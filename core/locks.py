"""One process at a time per directory: advisory lock files naming their holder.

  with DirectoryLock(workdir, what="run"):     # raises LockedError if another process holds it
    ...

A lock is the file DIR/.rbve.lock, created with O_CREAT | O_EXCL (atomic on local filesystems and NFS
v3+), holding JSON {"pid", "host", "started", "command"}. A second process asking for DIR while the lock
exists gets LockedError at once: one line naming the holder and the fix. A lock whose holder is a pid
that no longer exists on this host (a process killed with SIGKILL, a crashed machine's survivor) is
taken over with a warning: the stale file is renamed aside first, so of two processes that find it
stale at the same moment exactly one takes it. A lock held by another host is never taken over (this
host cannot tell whether that process lives): remove the file by hand once it is gone
(docs/reliability.md#locks).

The same process may hold a directory once; acquiring it again (nested) is an error, as it would be
for two processes. Release removes the file only if it is still ours.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
import uuid
import warnings
from pathlib import Path
from typing import Any

from rbve.errors import LockedError

LOCK_FILE = ".rbve.lock"


def _alive(pid: int) -> bool:
  """Whether process `pid` exists on this host."""
  try:
    os.kill(pid, 0)
  except ProcessLookupError:
    return False
  except PermissionError:  # exists, owned by someone else
    return True
  return True


def read_holder(directory: str | os.PathLike) -> dict[str, Any] | None:
  """The holder a directory's lock file names (None: not locked, or unreadable)."""
  try:
    return json.loads((Path(directory) / LOCK_FILE).read_text())
  except (OSError, ValueError):
    return None


def _describe(holder: dict[str, Any] | None) -> str:
  if not holder:
    return "a process whose lock file is unreadable"
  started = holder.get("started")
  when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(started)) if isinstance(started, (int, float)) else "?"
  command = holder.get("command") or "?"
  return f"pid {holder.get('pid')} on host {holder.get('host')} (since {when}: {command})"


class DirectoryLock:
  """The lock of one directory (module docstring); a context manager, or acquire() / release()."""

  def __init__(self, directory: str | os.PathLike, *, what: str = "directory"):
    self.directory = Path(directory)
    self.path = self.directory / LOCK_FILE
    self.what = what
    self._token: str | None = None

  @property
  def held(self) -> bool:
    return self._token is not None

  def _record(self) -> dict[str, Any]:
    return {
      "pid": os.getpid(),
      "host": socket.gethostname(),
      "started": time.time(),
      "command": " ".join(os.path.basename(a) if i == 0 else a for i, a in enumerate(sys.argv))[:300],
      "token": self._token,
    }

  def _create(self) -> bool:
    try:
      fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
      return False
    try:
      os.write(fd, json.dumps(self._record()).encode())
      os.fsync(fd)
    finally:
      os.close(fd)
    return True

  def acquire(self) -> "DirectoryLock":
    """Takes the lock or raises LockedError (a stale lock of this host is taken over, with a warning)."""
    if self.held:
      raise LockedError(f"{self.path}: this process holds the {self.what} lock already")
    self.directory.mkdir(parents=True, exist_ok=True)
    self._token = uuid.uuid4().hex
    for _ in range(3):
      if self._create():
        return self
      holder = read_holder(self.directory)
      here = socket.gethostname()
      if holder is None:  # being written this instant, or damaged: look again, then report it
        time.sleep(0.05)
        holder = read_holder(self.directory)
      if holder is not None and holder.get("host") == here and not _alive(int(holder.get("pid", -1))):
        aside = self.path.with_name(f"{LOCK_FILE}.stale-{os.getpid()}-{self._token[:8]}")
        try:
          os.rename(self.path, aside)  # only one of several processes finding it stale wins
        except FileNotFoundError:
          continue
        aside.unlink(missing_ok=True)
        warnings.warn(
          f"{self.path}: took over the {self.what} lock of {_describe(holder)}, which no longer runs",
          stacklevel=2,
        )
        continue
      self._token = None
      fix = (
        "wait for it to finish (or stop it)"
        if holder is not None and holder.get("host") == here
        else f"wait for it to finish; if that process is gone (its host cannot be asked from here), remove {self.path}"
      )
      raise LockedError(f"{self.directory}: this {self.what} is in use by {_describe(holder)}; {fix}")
    self._token = None
    raise LockedError(f"{self.path}: could not take the {self.what} lock (it changed hands repeatedly); try again")

  def release(self) -> None:
    """Removes the lock file if it is still this process's."""
    if not self.held:
      return
    holder = read_holder(self.directory)
    if holder is not None and holder.get("token") == self._token:
      self.path.unlink(missing_ok=True)
    self._token = None

  def __enter__(self) -> "DirectoryLock":
    return self.acquire()

  def __exit__(self, *exc: Any) -> None:
    self.release()


class Locks:
  """Several directory locks taken in order and released together (a plan's members' workdirs)."""

  def __init__(self, directories: list[str | os.PathLike], *, what: str = "directory"):
    self.locks = [DirectoryLock(d, what=what) for d in directories]

  def __enter__(self) -> "Locks":
    taken = []
    try:
      for lock in self.locks:
        taken.append(lock.acquire())
    except BaseException:
      for lock in reversed(taken):
        lock.release()
      raise
    return self

  def __exit__(self, *exc: Any) -> None:
    for lock in reversed(self.locks):
      lock.release()
