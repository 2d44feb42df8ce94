"""rbve.jax_runtime: the unrolled CPU threefry gives JAX's bits; the CLI's compilation-cache settings."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rbve.agents  # noqa: F401  # registers the unrolled lowering, as any use of the agents does
from rbve import jax_runtime

# Threefry-2x32 (20 rounds) known answers, Random123's kat_vectors: (key, counter) -> output.
KNOWN_ANSWERS = [
  ((0x00000000, 0x00000000), (0x00000000, 0x00000000), (0x6B200159, 0x99BA4EFE)),
  ((0xFFFFFFFF, 0xFFFFFFFF), (0xFFFFFFFF, 0xFFFFFFFF), (0x1CB996FC, 0xBB002BE7)),
  ((0x13198A2E, 0x03707344), (0x243F6A88, 0x85A308D3), (0xC4923A9C, 0x483DF7A0)),
]


def u32(*xs):
  return [np.asarray([x], np.uint32) for x in xs]


@pytest.mark.parametrize("key, counter, expected", KNOWN_ANSWERS)
def test_threefry2x32_gives_the_published_answers_in_numpy_and_in_a_compiled_program(key, counter, expected):
  out = jax_runtime.threefry2x32(*u32(*key), *u32(*counter))
  assert [int(o[0]) for o in out] == list(expected)
  compiled = jax.jit(jax.extend.random.threefry2x32_p.bind)(*[jnp.asarray(a) for a in u32(*key, *counter)])
  assert [int(o[0]) for o in compiled] == list(expected)


def test_the_cpu_lowering_is_the_unrolled_one_and_jax_random_draws_equal_the_numpy_transcription():
  assert jax_runtime.unroll_threefry_on_cpu()
  key = jnp.asarray([0x12345678, 0x9ABCDEF0], jnp.uint32)
  count = jnp.arange(2 * 257, dtype=jnp.uint32)
  hashed = jax.jit(jax.extend.random.threefry_2x32)
  text = hashed.lower(key, count).as_text()
  assert "stablehlo.xor" in text and "stablehlo.while" not in text  # the hash, without JAX's CPU loop
  # jax.extend.random.threefry_2x32 hashes the two halves of the counter as (x1, x2) pairs.
  k = np.asarray(key)
  halves = np.split(np.arange(2 * 257, dtype=np.uint32), 2)
  expected = np.concatenate(jax_runtime.threefry2x32(k[0], k[1], *halves))
  np.testing.assert_array_equal(np.asarray(hashed(key, count)), expected)
  # The draws an update makes (a key split and batch indices) are built on it.
  a, b = jax.random.split(jax.random.PRNGKey(7))
  idx = jax.jit(lambda kk: jax.random.randint(kk, (128,), 0, 1000))(b)
  assert idx.shape == (128,) and int(idx.min()) >= 0 and int(idx.max()) < 1000
  assert not np.array_equal(np.asarray(a), np.asarray(b))


ROLLED_PROBE = """
import jax, jax.numpy as jnp
import rbve.agents
hashed = jax.jit(jax.extend.random.threefry_2x32)
text = hashed.lower(jnp.zeros(2, jnp.uint32), jnp.arange(8, dtype=jnp.uint32)).as_text()
print("while" if "stablehlo.while" in text else "none")
"""


def test_rolled_threefry_env_keeps_jax_lowering(monkeypatch):
  monkeypatch.setattr(jax_runtime, "_UNROLLED", False)
  monkeypatch.setenv(jax_runtime.ROLLED_THREEFRY_ENV, "1")
  assert not jax_runtime.unroll_threefry_on_cpu()
  # In a process of its own, JAX's rolled loop is what the program then holds.
  env = dict(os.environ, **{jax_runtime.ROLLED_THREEFRY_ENV: "1"})
  proc = subprocess.run([sys.executable, "-c", ROLLED_PROBE], capture_output=True, text=True, env=env, timeout=300)
  assert proc.returncode == 0, proc.stderr[-2000:]
  assert proc.stdout.split()[-1] == "while"


def test_compilation_cache_environment_defaults_moves_and_turns_off(tmp_path):
  env = jax_runtime.compilation_cache_environment({"RBVE_CACHE": str(tmp_path)})
  assert env["JAX_COMPILATION_CACHE_DIR"] == str(tmp_path / "xla")
  assert env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] == "0"
  assert env["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] == "-1"
  assert int(env["JAX_COMPILATION_CACHE_MAX_SIZE"]) == jax_runtime.COMPILE_CACHE_MAX_BYTES
  home = jax_runtime.compilation_cache_environment({})
  assert home["JAX_COMPILATION_CACHE_DIR"] == str(Path.home() / ".cache" / "rbve" / "xla")
  moved = jax_runtime.compilation_cache_environment({"RBVE_COMPILE_CACHE": str(tmp_path / "mine")})
  assert moved["JAX_COMPILATION_CACHE_DIR"] == str(tmp_path / "mine")
  for off in ("off", "0", "OFF", "false"):
    assert jax_runtime.compilation_cache_environment({"RBVE_COMPILE_CACHE": off}) == {}
  # A user's own JAX settings win: their directory turns ours off, their single values are kept.
  assert jax_runtime.compilation_cache_environment({"JAX_COMPILATION_CACHE_DIR": "/elsewhere"}) == {}
  kept = jax_runtime.compilation_cache_environment({"JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "2"})
  assert "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in kept and "JAX_COMPILATION_CACHE_DIR" in kept
