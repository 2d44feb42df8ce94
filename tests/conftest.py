"""Shared test set-up. Tests mirror the packages (tests/agents/ tests rbve.agents, ...); small hand-made RLDS
datasets come from `rbve.datasets.testing`.

The session gets its own dataset cache (RBVE_CACHE) unless one is set, so the tests neither read a user's
~/.cache/rbve nor write into it, and subprocesses the tests start inherit it. Every process of one session
(the pytest-xdist workers, the CLI runs, doc examples, worker processes and Ray workers the tests start)
shares one JAX persistent compilation cache, so a program of equal HLO that several tests build (the same
network on the same tiny dataset, a grid run in this process and again in worker processes) compiles once
per session: a loaded program is the compiled one, so no number changes. It is set in JAX's config for
the test processes and in JAX's own environment variables for their children, which the CLI then leaves
as they are (a user's JAX settings win, rbve.jax_runtime); a test of the CLI's own cache set-up gives its
subprocess an environment without them (RBVE_COMPILE_CACHE=off in the environment turns the shared cache
off). TensorFlow's and MuJoCo's start-up noise is turned off for the same processes, and every test
restores os.environ when it ends. Each xdist worker runs XLA with one intra-op thread (docs/decisions/0129).
"""

from __future__ import annotations

import os

import pytest


def _one_xla_thread_per_worker() -> None:
  """Each pytest-xdist worker creates JAX's CPU client while it may run on one CPU only, so XLA sizes its
  intra-op pool to one thread, then gives every thread of the process all of its CPUs back: the workers'
  programs run single-threaded, as a study's worker processes do (docs/decisions/0117: the same bits, less
  CPU than two XLA threads per process on two cores), the OS still moves each thread to an idle core, and
  the processes the tests start get every CPU (docs/decisions/0129)."""
  worker = os.environ.get("PYTEST_XDIST_WORKER", "")
  if not worker.startswith("gw") or not hasattr(os, "sched_setaffinity"):
    return
  cpus = sorted(os.sched_getaffinity(0))
  if len(cpus) < 2:
    return
  from rbve.launch import local  # lazy: only the workers need it (and JAX) here

  os.sched_setaffinity(0, {cpus[int(worker[2:]) % len(cpus)]})
  try:
    local.create_jax_client()
  finally:
    local.pin_threads(set(cpus))


_one_xla_thread_per_worker()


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


@pytest.fixture(scope="session", autouse=True)
def _shared_compilation_cache(tmp_path_factory):
  if os.environ.get("RBVE_COMPILE_CACHE", "").strip().lower() in ("0", "off", "false", "no"):
    yield
    return
  import jax  # lazy: only the test processes need it here

  base = tmp_path_factory.getbasetemp()
  directory = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "xla"
  directory.mkdir(exist_ok=True)
  saved = {
    name: getattr(jax.config, name)
    for name in (
      "jax_compilation_cache_dir",
      "jax_persistent_cache_min_compile_time_secs",
      "jax_persistent_cache_min_entry_size_bytes",
    )
  }
  jax.config.update("jax_compilation_cache_dir", str(directory))
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
  children = {
    "JAX_COMPILATION_CACHE_DIR": str(directory),
    "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
    "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "-1",
  }
  added = {k: v for k, v in children.items() if k not in os.environ}
  os.environ.update(added)
  yield
  for name, value in saved.items():
    jax.config.update(name, value)
  for k in added:
    os.environ.pop(k, None)


def _restored_environment():
  saved = dict(os.environ)
  yield
  if os.environ != saved:
    os.environ.clear()
    os.environ.update(saved)


@pytest.fixture(autouse=True)
def _environment_restored():
  """Each test leaves os.environ as it found it: `rbve.cli.main` called in-process sets JAX's compilation
  cache variables for the process and its children, which would otherwise reach the subprocesses of
  later tests (a test that gives a subprocess its own RBVE_CACHE would find JAX's cache elsewhere)."""
  yield from _restored_environment()


@pytest.fixture(scope="module", autouse=True)
def _module_environment_restored():
  """The same for each module: a module-scoped fixture that calls `rbve.cli.main` (set up before any
  test's own restore) changes the environment of that module's tests only."""
  yield from _restored_environment()
