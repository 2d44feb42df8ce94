"""Checkpoints hold no pickle, refuse old pickled ones without running them, and survive a failed write."""

import errno
import json
import pickle
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from rbve.errors import CheckpointError, CheckpointWriteError, RbveError
from rbve.experiments import checkpointing


class _State(NamedTuple):
  params: dict
  opt_state: Any
  step: jax.Array
  extra: tuple


def _tree(scale: float = 1.0) -> _State:
  params = {"linear": {"w": jnp.arange(6, dtype=jnp.float32).reshape(2, 3) * scale, "b": jnp.zeros(3)}, "none": None}
  return _State(
    params=params,
    opt_state=optax.adam(1e-3).init({"w": jnp.ones(2)}),
    step=jnp.int32(4),
    extra=([np.int64(3), 2.5], (jax.random.key(1), {7: jnp.ones(1, jnp.bfloat16)})),
  )


def _same(a, b) -> None:
  la, ta = jax.tree_util.tree_flatten(a)
  lb, tb = jax.tree_util.tree_flatten(b)
  assert ta == tb
  for x, y in zip(la, lb):
    if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
      x, y = jax.random.key_data(x), jax.random.key_data(y)
    assert np.asarray(x).tobytes() == np.asarray(y).tobytes() and np.asarray(x).dtype == np.asarray(y).dtype


def test_structure_is_json_and_round_trips_without_template(tmp_path):
  tree = _tree()
  path = checkpointing.save(tmp_path, 4, tree, {"step": 4})
  assert sorted(p.name for p in path.iterdir()) == ["COMPLETE", "arrays.npz", "state.json", "tree.json"]
  meta = json.loads((path / "tree.json").read_text())
  assert meta["format"] == 2 and meta["structure"]["namedtuple"].endswith(":_State")
  restored = checkpointing.restore(path)
  _same(restored.tree, tree)
  assert type(restored.tree) is _State and type(restored.tree.opt_state[0]) is type(tree.opt_state[0])
  assert list(restored.tree.extra[1][1]) == [7]  # an int dict key stays an int


class _Payload:
  """Unpickling this writes a marker file: proof that code ran."""

  marker = ""

  def __reduce__(self):
    return (Path.write_text, (Path(self.marker), "code ran"))


def _old_format(tmp_path) -> tuple[Path, Path]:
  """A checkpoint as format 1 wrote it (tree.json without a structure, the structure in treedef.pkl),
  whose pickle would run code."""
  path = checkpointing.save(tmp_path / "ckpts", 4, _tree(), {"step": 4})
  meta = json.loads((path / "tree.json").read_text())
  meta["format"] = 1
  del meta["structure"]
  (path / "tree.json").write_text(json.dumps(meta))
  marker = tmp_path / "marker"
  payload = _Payload()
  payload.marker = str(marker)
  (path / "treedef.pkl").write_bytes(pickle.dumps(payload))
  return path, marker


def test_old_pickled_checkpoint_is_refused_without_running_it(tmp_path):
  path, marker = _old_format(tmp_path)
  with pytest.raises(CheckpointError, match="older version of rbve"):
    checkpointing.restore(path)
  _same(checkpointing.restore(path, like=_tree()).tree, _tree())  # arrays and JSON only
  assert not marker.exists()


def test_pickle_in_a_new_checkpoint_is_never_read(tmp_path):
  path = checkpointing.save(tmp_path / "ckpts", 4, _tree(), {"step": 4})
  marker = tmp_path / "marker"
  payload = _Payload()
  payload.marker = str(marker)
  (path / "treedef.pkl").write_bytes(pickle.dumps(payload))
  checkpointing.restore(path)
  checkpointing.restore(path, like=_tree())
  assert not marker.exists()


def test_mismatched_structure_says_what_differs(tmp_path):
  path = checkpointing.save(tmp_path, 4, {"learner": _tree()}, {"step": 4})
  with pytest.raises(CheckpointError, match=r"does not match the template \(missing \[\"\['other'\]\"\]"):
    checkpointing.restore(path, like={"learner": _tree(), "other": jnp.zeros(1)})
  wrong = _tree()._replace(step=jnp.zeros((2,), jnp.int32))
  with pytest.raises(CheckpointError, match=r"leaf \['learner'\]\.step has shape \[\], the template \[2\]"):
    checkpointing.restore(path, like={"learner": wrong})
  (path / "arrays.npz").write_bytes(b"not a zip")
  with pytest.raises(CheckpointError, match="arrays.npz: cannot be read") as info:
    checkpointing.restore(path)
  assert isinstance(info.value, RbveError)  # the CLI prints it without a traceback


def test_full_disk_during_a_write_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
  first = checkpointing.save(tmp_path, 10, _tree(1.0), {"step": 10})
  real = checkpointing._write_bytes

  def full_disk(path, data):
    if path.name == "arrays.npz":
      raise OSError(errno.ENOSPC, "No space left on device", str(path))
    real(path, data)

  monkeypatch.setattr(checkpointing, "_write_bytes", full_disk)
  with pytest.raises(CheckpointWriteError) as info:
    checkpointing.save(tmp_path, 20, _tree(2.0), {"step": 20})
  text = str(info.value)
  assert "writing checkpoint 20 failed" in text and "No space left on device" in text, text
  assert f"{first}, is intact" in text, text
  assert isinstance(info.value.__cause__, OSError)
  monkeypatch.undo()
  assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temp left behind
  assert checkpointing.latest_checkpoint(tmp_path) == first
  restored = checkpointing.restore(tmp_path)
  assert restored.step == 10
  _same(restored.tree, _tree(1.0))


def test_failed_pointer_update_still_leaves_the_new_checkpoint_found(tmp_path, monkeypatch):
  checkpointing.save(tmp_path, 10, _tree(1.0), {"step": 10})

  def fail(root, name):
    raise OSError(errno.EIO, "Input/output error")

  monkeypatch.setattr(checkpointing, "_write_pointer", fail)
  with pytest.raises(CheckpointWriteError, match="is complete but the 'latest' pointer"):
    checkpointing.save(tmp_path, 20, _tree(2.0), {"step": 20})
  monkeypatch.undo()
  assert checkpointing.restore(tmp_path).step == 20
