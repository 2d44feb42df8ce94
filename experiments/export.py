"""A run's greedy policy exported for programs outside rbve: StableHLO (jax.export) or a TF SavedModel.

  rbve export --run RUN [--step N] --format stablehlo|savedmodel --out DIR

DIR/spec.json describes the inputs and outputs (names, shapes with 'b' the batch size, dtypes), the
action kind and bounds, the run, step and agent. The function is the policy of rbve.experiments.policy
at epsilon 0 with PRNGKey(0) for every row (Policy.act(observations) with key=None), its parameters
baked in as constants:

  feed-forward   (observation [b, *obs]) -> {"action": [b] int32 | [b, D] float32, "values": ...}
  recurrent      (observation [b, *obs], prev_action [b], prev_reward [b], is_first [b], *state)
                   -> {"action": [b], "values": [b, A], "state": [...]}  (state: the LSTM's arrays)

"values" is there where the agent has action values (Policy.values: [b, A], [b, D, K] for the decoupled
heads, [b] for TD3BC / CRR's Q_1(s, pi(s))).

- stablehlo: DIR/policy.stablehlo, the serialised jax.export.Exported (the batch dimension symbolic).
  It needs jax alone:
    exported = jax.export.deserialize(open("DIR/policy.stablehlo", "rb").read())
    outputs = exported.call(observations)          # a dict as above
- savedmodel: a TensorFlow SavedModel made with jax2tf (the same function, serialised as StableHLO
  inside the graph); it needs TensorFlow alone:
    policy = tf.saved_model.load("DIR"); outputs = policy.greedy(observations)
Both are checked against the restored agent's actions on the run's own dataset
(tests/experiments/test_export.py) in a fresh process without rbve importable.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

import rbve
from rbve import io as rbve_io
from rbve.datasets.tensorflow_import import tf_module
from rbve.errors import ConfigError
from rbve.experiments.policy import Policy, load_policy, recurrent_step_fn

FORMATS = ("stablehlo", "savedmodel")
SPEC_FILE = "spec.json"
STABLEHLO_FILE = "policy.stablehlo"


def _spec(shape: tuple, dtype: Any, name: str) -> dict[str, Any]:
  return {"name": name, "shape": ["b", *[int(d) for d in shape]], "dtype": np.dtype(dtype).name}


def greedy_function(policy: Policy) -> tuple[Callable, list[dict[str, Any]], list[Any]]:
  """(fn, input specs, example inputs of batch 1): the exported function of the module docstring."""
  restored = policy.restored
  params, networks, head = policy.params, restored.networks, policy.head
  key = jax.random.PRNGKey(0)
  obs_spec = _spec(policy.observation_shape, policy.observation_dtype, "observation")
  if policy.recurrent:
    step = recurrent_step_fn(networks, head)
    state = policy.initial_state(1)
    leaves, treedef = jax.tree.flatten(state)

    def fn(observation, prev_action, prev_reward, is_first, *state_leaves):
      b = observation.shape[0]
      keys = jnp.broadcast_to(key, (b, 2))
      action, values, new_state = step(
        params, observation, prev_action, prev_reward, is_first, treedef.unflatten(state_leaves), keys, 0.0
      )
      return {"action": action, "values": values, "state": jax.tree.leaves(new_state)}

    specs = [
      obs_spec,
      _spec((), np.int32, "prev_action"),
      _spec((), np.float32, "prev_reward"),
      _spec((), np.bool_, "is_first"),
    ] + [_spec(np.shape(x)[1:], np.asarray(x).dtype, f"state_{i}") for i, x in enumerate(leaves)]
    return fn, specs, [np.asarray(x) for x in leaves]
  one = restored.builder.make_policy(networks, evaluation=False, epsilon=0.0)
  has_values = policy.has_values

  def fn(observation):
    out = {"action": jax.vmap(lambda o: one(params, key, o)[0])(observation)}
    if has_values:
      out["values"] = jax.vmap(lambda o: head.policy_values(networks, params, key, o))(observation)
    return out

  return fn, [obs_spec], []


def _abstract_inputs(specs: list[dict[str, Any]]) -> list[jax.ShapeDtypeStruct]:
  (b,) = jax.export.symbolic_shape("b")
  return [jax.ShapeDtypeStruct((b, *s["shape"][1:]), np.dtype(s["dtype"])) for s in specs]


def _outputs(fn: Callable, specs: list[dict[str, Any]]) -> list[dict[str, Any]]:
  """The output specs (shapes with 'b') of fn on a batch of 2."""
  example = [np.zeros((2, *s["shape"][1:]), np.dtype(s["dtype"])) for s in specs]
  shapes = jax.eval_shape(fn, *example)
  flat, _ = jax.tree_util.tree_flatten_with_path(shapes)
  return [
    {"name": jax.tree_util.keystr(path).strip("[]'\""), "shape": ["b", *x.shape[1:]], "dtype": np.dtype(x.dtype).name}
    for path, x in flat
  ]


def _record(policy: Policy, fmt: str, inputs: list, outputs: list, platforms: tuple[str, ...]) -> dict[str, Any]:
  spec = policy.spec
  action = (
    {"kind": "float", "minimum": list(spec.action_minimum), "maximum": list(spec.action_maximum)}
    if policy.continuous
    else {"kind": "discrete", "num_actions": int(spec.num_actions)}
  )
  load = {
    "stablehlo": f"jax.export.deserialize(open('{STABLEHLO_FILE}', 'rb').read()).call(*inputs)",
    "savedmodel": "tf.saved_model.load(DIR).greedy(*inputs)",
  }[fmt]
  return {
    "format": "rbve.policy",
    "version": 1,
    "serialisation": fmt,
    "rbve_version": rbve.__version__,
    "agent": policy.config.name,
    "run": str(policy.run_dir),
    "step": int(policy.step),
    "recurrent": policy.recurrent,
    "action": action,
    "greedy": "epsilon 0, PRNGKey(0) for every row (rbve Policy.act with key=None)",
    "inputs": inputs,
    "outputs": outputs,
    "platforms": list(platforms),
    "load": load,
  }


def export_policy(
  run: str | Path,
  out: str | Path,
  *,
  step: int | None = None,
  fmt: str = "stablehlo",
  platforms: tuple[str, ...] = ("cpu",),
) -> Path:
  """Writes the greedy policy of run `run` (its newest checkpoint, or `step`) to directory `out` in
  format `fmt`; returns the spec.json path."""
  if fmt not in FORMATS:
    raise ConfigError(f"export format {fmt!r}: expected one of {', '.join(FORMATS)}")
  policy = load_policy(run, step)
  fn, inputs, _ = greedy_function(policy)
  outputs = _outputs(fn, inputs)
  out = Path(out)
  out.mkdir(parents=True, exist_ok=True)
  if fmt == "stablehlo":
    exported = jax.export.export(jax.jit(fn), platforms=tuple(platforms))(*_abstract_inputs(inputs))
    rbve_io.atomic_write(out / STABLEHLO_FILE, bytes(exported.serialize()))
  else:
    _save_tf(fn, inputs, out, platforms)
  return rbve_io.atomic_write_json(out / SPEC_FILE, _record(policy, fmt, inputs, outputs, tuple(platforms)), indent=1)


def _save_tf(fn: Callable, inputs: list[dict[str, Any]], out: Path, platforms: tuple[str, ...]) -> None:
  tf = tf_module()  # quiet TensorFlow first (its logging off), then jax2tf, which imports it
  from jax.experimental import jax2tf  # lazy: imports TensorFlow (the `data` extra)

  polymorphic = [
    "(b, " + ", ".join(str(d) for d in s["shape"][1:]) + ")" if len(s["shape"]) > 1 else "(b,)" for s in inputs
  ]
  converted = jax2tf.convert(fn, polymorphic_shapes=polymorphic, native_serialization_platforms=tuple(platforms))
  signature = [tf.TensorSpec([None, *s["shape"][1:]], tf.as_dtype(s["dtype"]), name=s["name"]) for s in inputs]
  module = tf.Module()
  module.greedy = tf.function(converted, input_signature=signature, autograph=False)
  tmp = out / ".savedmodel-tmp"
  tf.saved_model.save(module, str(tmp))
  for item in tmp.iterdir():  # into place (the directory may hold an earlier export)
    target = out / item.name
    if target.is_dir():
      shutil.rmtree(target)
    item.replace(target)
  tmp.rmdir()


__all__ = ["FORMATS", "export_policy", "greedy_function"]
