"""Speed of the RLDS data layer against the per-step `window(2, shift=1)` + `flat_map` path, same run.

Builds a ~100k-transition RLDS dataset (6-float observations) in a temporary directory and prints
  - transitions/s of `load_transitions` vs reading the same transitions step by step with window/flat_map,
  - batches/s (batch 128) of the DeviceStore (sampling inside jit: one call per batch, and 1000 batches per
    call in a lax.scan), of the streaming iterator (shuffle buffer 10k), and of the window path with a
    tf.data shuffle of the same size and batch,
with each ratio to the window path. Each rate is the best of 2-3 repetitions (the CPU is shared).
Usage: python benchmarks/datasets_benchmark.py [--episodes 1000 ...]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")


def make_episodes(num_episodes: int, length: int, seed: int = 0):
  rng = np.random.default_rng(seed)
  for e in range(num_episodes):
    n = length + 1
    terminal = e % 3 != 0
    yield {
      "steps": {
        "observation": rng.normal(size=(n, 6)).astype(np.float32),
        "action": rng.integers(0, 3, size=n).astype(np.int64),
        "reward": rng.normal(size=n).astype(np.float32),
        "discount": np.where(np.arange(n) == n - 2, 0.0 if terminal else 1.0, 1.0).astype(np.float32),
        "is_first": np.arange(n) == 0,
        "is_last": np.arange(n) == n - 1,
        "is_terminal": (np.arange(n) == n - 1) & terminal,
      }
    }


def window_transitions(builder):
  """The per-step baseline: each episode's nested steps dataset, window(2, shift=1), flat_map."""
  import tensorflow as tf

  def pairs(ep):
    windows = ep["steps"].window(2, shift=1, drop_remainder=True)

    def to_transition(w):
      zipped = tf.data.Dataset.zip(
        {k: w[k].batch(2) for k in ("observation", "action", "reward", "discount", "is_terminal")}
      )
      return zipped.map(
        lambda s: {
          "observation": s["observation"][0],
          "action": s["action"][0],
          "reward": s["reward"][0],
          "discount": 0.99 * s["discount"][0],
          "next_observation": s["observation"][1],
          "next_action": s["action"][1],
        }
      )

    return windows.flat_map(to_transition)

  return builder.as_dataset(split="train").flat_map(pairs)


def timed(fn, *args, **kwargs):
  t0 = time.perf_counter()
  out = fn(*args, **kwargs)
  return out, time.perf_counter() - t0


def best_time(fn, repeats: int) -> float:
  """Fastest of `repeats` runs (the machine is shared: the minimum is the least disturbed)."""
  return min(timed(fn)[1] for _ in range(repeats))


def batches_per_second(next_batch, n: int, warmup: int = 3, repeats: int = 3) -> float:
  for _ in range(warmup):
    next_batch()

  def run():
    for _ in range(n):
      next_batch()

  return n / best_time(run, repeats)


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--episodes", type=int, default=1000)
  parser.add_argument("--length", type=int, default=100, help="transitions per episode")
  parser.add_argument("--batch", type=int, default=128)
  parser.add_argument(
    "--baseline-episodes", type=int, default=200, help="episodes the slow window path reads when timing its load rate"
  )
  parser.add_argument("--baseline-batches", type=int, default=60)
  args = parser.parse_args(argv)

  import jax
  import jax.numpy as jnp

  from rbve.datasets import device_store, load_store, load_transitions, streaming_iterator, write_rlds
  from rbve.datasets.rlds_reader import tfds_module

  tfds = tfds_module()
  rows = []
  with tempfile.TemporaryDirectory() as tmp:
    path = Path(tmp) / "bench"
    episodes = make_episodes(args.episodes, args.length)
    _, t_write = timed(write_rlds, path, episodes, observation=((6,), np.float32))
    n_transitions = args.episodes * args.length
    print(
      f"dataset: {args.episodes} episodes x {args.length} transitions = {n_transitions} transitions, "
      f"6-float observations (written in {t_write:.1f} s)"
    )
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPUs")

    # Baseline: per-step window path.
    builder = tfds.builder_from_directory(str(path))
    base_ds = window_transitions(builder)
    sub = base_ds.take(args.baseline_episodes * args.length).batch(1024)  # batched into numpy: its best case
    t_base_load = best_time(lambda: [x for x in tfds.as_numpy(sub)], 2)
    base_load = args.baseline_episodes * args.length / t_base_load
    base_it = iter(tfds.as_numpy(base_ds.shuffle(10_000, seed=0).repeat().batch(args.batch).prefetch(4)))
    base_batches = batches_per_second(lambda: next(base_it), args.baseline_batches, repeats=2)

    # load_transitions (the first call includes tf.data tracing).
    transitions, t_first = timed(load_transitions, path)
    assert len(transitions) == n_transitions
    t_load = best_time(lambda: load_transitions(path), 3)
    rows.append(("load_transitions (transitions/s)", n_transitions / t_load, base_load))
    rows.append(("load_transitions, first call (transitions/s)", n_transitions / t_first, base_load))
    rows.append(
      (
        "load_store + device_store (transitions/s)",
        n_transitions / best_time(lambda: device_store(load_store(path)), 3),
        base_load,
      )
    )

    store = device_store(load_store(path))
    sample = jax.jit(lambda s, key: s.sample(key, args.batch))
    keys = iter(jax.random.split(jax.random.PRNGKey(0), 100_000))
    rate_it = batches_per_second(lambda: jax.block_until_ready(sample(store, next(keys))), 1000)
    rows.append(("DeviceStore: one jitted sample per batch (batches/s)", rate_it, base_batches))

    k = 1000

    @jax.jit
    def scan_samples(s, key):
      def body(carry, key):
        b = s.sample(key, args.batch)
        return carry + b.reward.sum() + b.observation.sum() + b.next_observation.sum(), None

      return jax.lax.scan(body, jnp.zeros(()), jax.random.split(key, k))[0]

    jax.block_until_ready(scan_samples(store, jax.random.PRNGKey(0)))
    t_scan = best_time(lambda: jax.block_until_ready(scan_samples(store, jax.random.PRNGKey(1))), 3)
    rows.append((f"DeviceStore: {k} samples in one jitted lax.scan (batches/s)", k / t_scan, base_batches))

    stream = streaming_iterator(path, args.batch, shuffle_buffer=10_000, seed=0)
    rows.append(
      (
        "streaming_iterator, shuffle 10k (batches/s)",
        batches_per_second(lambda: next(stream), 500, warmup=100),
        base_batches,
      )
    )

  print(
    f"\nbaseline, window(2, shift=1) + flat_map per step: {base_load:,.0f} transitions/s loading "
    f"({args.baseline_episodes} episodes), {base_batches:,.1f} batches/s "
    f"(shuffle 10k, batch {args.batch})\n"
  )
  width = max(len(r[0]) for r in rows)
  print(f"{'path':<{width}}  {'rate':>12}  {'x window':>9}")
  for name, rate, base in rows:
    print(f"{name:<{width}}  {rate:>12,.0f}  {rate / base:>8.1f}x")
  return 0


if __name__ == "__main__":
  sys.exit(main())
