"""Process-wide JAX settings that make rbve's programs cheaper on CPU without changing a number.

  unroll_threefry_on_cpu()       # applied when rbve.agents is imported (RBVE_ROLLED_THREEFRY=1: not)
  compilation_cache_environment(os.environ)   # the CLI's persistent XLA cache (RBVE_COMPILE_CACHE)

1. JAX lowers the Threefry-2x32 hash (every jax.random call) on CPU as a rolled five-step loop, to keep
   programs small. Inside rbve's update loop (a batch index draw and a key split per update) that is a
   fixed cost per draw: unrolled, a study's grids train 7-8% faster on 2 cores. `threefry2x32` below
   is the same hash written out (Salmon et al. 2011, 20 rounds, key injection every 4): it gives the
   same bits, so registering it as the CPU lowering changes speed only (tests/core/test_jax_runtime.py
   checks the bits against the published test vectors and a numpy transcription).
   docs/decisions/0116-cpu-threefry-and-xla-cache.md.
2. Programs of equal HLO compile once per machine with JAX's persistent compilation cache: the methods
   of a study that share a network share their evaluation and initialisation programs, and a study run
   again compiles nothing. The CLI sets it up through JAX's own environment variables (a user's JAX_*
   settings win) in $RBVE_CACHE/xla (default ~/.cache/rbve/xla), at most 2 GiB, least recently used
   entries evicted; RBVE_COMPILE_CACHE=off turns it off, RBVE_COMPILE_CACHE=DIR moves it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping

import numpy as np

from rbve import caching

COMPILE_CACHE_ENV = "RBVE_COMPILE_CACHE"
ROLLED_THREEFRY_ENV = "RBVE_ROLLED_THREEFRY"
COMPILE_CACHE_MAX_BYTES = 2 << 30
# The JAX_* variables compilation_cache_environment sets (a process without them gets the CLI's set-up).
CACHE_VARIABLES = (
  "JAX_COMPILATION_CACHE_DIR",
  "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
  "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES",
  "JAX_COMPILATION_CACHE_MAX_SIZE",
)
_OFF = ("0", "off", "false", "no")

# Threefry-2x32's rotation constants (two alternating sets of four rounds) and key-schedule parity.
ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
KEY_PARITY = 0x1BD11BDA


def _rotl(x, d: int):
  return (x << np.uint32(d)) | (x >> np.uint32(32 - d))


def threefry2x32(k1, k2, x1, x2):
  """Threefry-2x32 with 20 rounds on uint32 arrays (jnp or np): ks = (k1, k2, k1 ^ k2 ^ C);
  x += (ks0, ks1); then 5 times: 4 rounds (x0 += x1; x1 = rotl(x1, r) ^ x0) and the key injection
  x += (ks[i+1 mod 3], ks[i+2 mod 3] + i + 1) for i = 0..4."""
  ks = (k1, k2, k1 ^ k2 ^ np.uint32(KEY_PARITY))
  x = [x1 + ks[0], x2 + ks[1]]
  for i in range(5):
    for r in ROTATIONS[i % 2]:
      x[0] = x[0] + x[1]
      x[1] = _rotl(x[1], r) ^ x[0]
    x[0] = x[0] + ks[(i + 1) % 3]
    x[1] = x[1] + ks[(i + 2) % 3] + np.uint32(i + 1)
  return x[0], x[1]


_UNROLLED = False


def unroll_threefry_on_cpu() -> bool:
  """Registers `threefry2x32` as the CPU lowering of JAX's threefry2x32 primitive (same bits, no
  loop); programs compiled afterwards use it. Idempotent; False (JAX's lowering kept) when
  $RBVE_ROLLED_THREEFRY is set or this JAX lacks the public hooks it needs."""
  global _UNROLLED
  if _UNROLLED:
    return True
  if os.environ.get(ROLLED_THREEFRY_ENV, "").strip().lower() not in ("", *_OFF):
    return False
  try:
    from jax.extend.random import threefry2x32_p  # lazy: the base layer imports no JAX at import time
    from jax.interpreters import mlir  # lazy: as above
  except ImportError:
    return False
  mlir.register_lowering(threefry2x32_p, mlir.lower_fun(threefry2x32, multiple_results=True), platform="cpu")
  _UNROLLED = True
  return True


def compilation_cache_environment(environ: Mapping[str, str]) -> dict[str, str]:
  """The JAX_* variables that turn on the persistent compilation cache for this process and the
  processes it starts (Ray and process workers inherit them); {} when $RBVE_COMPILE_CACHE is off or
  the user configured JAX's cache directory. Entries of any size and compile time are kept, so programs
  that equal one compiled earlier in the same study are loaded, not compiled."""
  choice = environ.get(COMPILE_CACHE_ENV, "").strip()
  if choice.lower() in _OFF or "JAX_COMPILATION_CACHE_DIR" in environ:
    return {}
  if choice:
    directory = Path(choice).expanduser()
  else:
    directory = caching.cache_home(environ) / "xla"
  wanted = dict(zip(CACHE_VARIABLES, (str(directory), "0", "-1", str(COMPILE_CACHE_MAX_BYTES))))
  return {k: v for k, v in wanted.items() if k not in environ}
