"""Shared test set-up. Tests mirror the packages (tests/agents/ tests rbve.agents, ...); small hand-made RLDS
datasets come from `rbve.datasets.testing`.

The session gets its own dataset cache (RBVE_CACHE) unless one is set, so the tests neither read a user's
~/.cache/rbve nor write into it, and subprocesses the tests start inherit it. TensorFlow's and MuJoCo's
start-up noise is turned off for the same processes, and every test restores os.environ when it ends.
"""

from __future__ import annotations

import os

import pytest


@pytest.fixture(scope="session", autouse=True)
def _hermetic_environment(tmp_path_factory):
  defaults = {
    "RBVE_CACHE": str(tmp_path_factory.mktemp("rbve-cache")),
    "TF_CPP_MIN_LOG_LEVEL": "2",
    "MUJOCO_GL": "disable",
  }
  added = {k: v for k, v in defaults.items() if k not in os.environ}
  os.environ.update(added)
  yield
  for k in added:
    os.environ.pop(k, None)


@pytest.fixture(autouse=True)
def _environment_restored():
  """Each test leaves os.environ as it found it: `rbve.cli.main` called in-process sets JAX's compilation
  cache variables for the process and its children, which would otherwise reach the subprocesses of
  later tests (a test that gives a subprocess its own RBVE_CACHE would find JAX's cache elsewhere)."""
  saved = dict(os.environ)
  yield
  if os.environ != saved:
    os.environ.clear()
    os.environ.update(saved)
