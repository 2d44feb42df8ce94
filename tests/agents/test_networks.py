"""Networks: output shapes, parameter shapes (tables 4-5), bounds of the tanh x alpha head."""

import haiku as hk
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rbve.agents import networks as nets
from rbve.errors import ConfigError

KEY = jax.random.PRNGKey(0)


def _param_shapes(params):
  return {f"{m}/{n}": tuple(v.shape) for m, d in params.items() for n, v in d.items()}


def test_bsuite_mlp_is_56_56_num_actions():
  net = nets.make_networks("q", 3, (10, 5), np.float32)  # 2-D observation: flattened inside
  params = net.init(KEY)
  shapes = _param_shapes(params)
  assert shapes == {
    "bsuite_mlp/~/linear_0/w": (50, 56),
    "bsuite_mlp/~/linear_0/b": (56,),
    "bsuite_mlp/~/linear_1/w": (56, 56),
    "bsuite_mlp/~/linear_1/b": (56,),
    "q/w": (56, 3),
    "q/b": (3,),
  }, shapes
  out = net.apply(params, jnp.ones((7, 10, 5)))
  assert out.values.shape == (7, 3) and out.logits is None and out.taus is None


def test_mlp_computes_relu_layers_by_hand():
  net = nets.make_networks("q", 2, (3,), np.float32)
  params = net.init(KEY)
  x = np.array([[0.5, -1.0, 2.0]], np.float32)
  flat = {m.split("/")[-1]: d for m, d in params.items()}
  h = np.maximum(x @ flat["linear_0"]["w"] + flat["linear_0"]["b"], 0)
  h = np.maximum(h @ flat["linear_1"]["w"] + flat["linear_1"]["b"], 0)
  q = h @ flat["q"]["w"] + flat["q"]["b"]
  np.testing.assert_allclose(net.apply(params, x).values, q, rtol=1e-5, atol=1e-6)


def test_nature_dqn_torso_shapes_and_uint8_scaling():
  def fn(x):
    return nets.NatureDQNTorso()(x)

  torso = hk.without_apply_rng(hk.transform(fn))
  frames = np.full((2, 84, 84, 4), 255, np.uint8)
  params = torso.init(KEY, frames)
  shapes = _param_shapes(params)
  conv = {k: v for k, v in shapes.items() if k.endswith("/w")}
  assert sorted(conv.values()) == sorted([(8, 8, 4, 32), (4, 4, 32, 64), (3, 3, 64, 64), (7 * 7 * 64, 512)])
  out = torso.apply(params, frames)
  assert out.shape == (2, 512)
  # uint8 255 inside the torso is float 1.0 outside it.
  np.testing.assert_allclose(out, torso.apply(params, np.ones((2, 84, 84, 4), np.float32)), rtol=1e-5, atol=1e-5)
  with pytest.raises(ConfigError):
    torso.apply(params, np.ones((2, 84 * 84 * 4), np.float32))


def test_preprocess():
  x = nets.preprocess(jnp.array([0, 51, 255], jnp.uint8))
  assert x.dtype == jnp.float32
  np.testing.assert_allclose(x, [0.0, 0.2, 1.0], rtol=1e-6)
  assert nets.preprocess(jnp.array([3], jnp.int32)).dtype == jnp.float32


def test_refined_tanh_is_tanh_at_neutral_gate_and_bounded():
  z = jnp.linspace(-30.0, 30.0, 121)
  np.testing.assert_allclose(nets.refined_tanh(z, jnp.zeros_like(z)), jnp.tanh(z), atol=1e-6)
  # Hand value: z = 0.5, z_r = 2: f = sigmoid(1), r = sigmoid(2), g = r(1-(1-f)^2) + (1-r) f^2.
  f, r = 1 / (1 + np.exp(-1.0)), 1 / (1 + np.exp(-2.0))
  g = r * (1 - (1 - f) ** 2) + (1 - r) * f**2
  np.testing.assert_allclose(nets.refined_tanh(jnp.array(0.5), jnp.array(2.0)), 2 * g - 1, rtol=1e-6)
  # The refine gate pushes the output further out than tanh for the same z (g > f when r > 1/2).
  assert float(nets.refined_tanh(jnp.array(0.5), jnp.array(2.0))) > float(jnp.tanh(0.5))
  zz, rr = jnp.meshgrid(jnp.linspace(-50, 50, 41), jnp.linspace(-50, 50, 41))
  out = nets.refined_tanh(zz, rr)
  assert float(out.min()) >= -1.0 and float(out.max()) <= 1.0


@pytest.mark.parametrize("refine_gates", [False, True])
def test_tanh_head_within_plus_minus_alpha(refine_gates):
  net = nets.make_networks("tanh", 4, (6,), np.float32, refine_gates=refine_gates)
  params = net.init(KEY)
  # Blow up every weight so that the head saturates.
  params = jax.tree.map(lambda p: p * 100.0, params)
  obs = jax.random.normal(KEY, (64, 6)) * 10.0
  qhat = net.apply(params, obs).values
  assert qhat.shape == (64, 4)
  assert float(jnp.max(jnp.abs(qhat))) <= 1.0
  assert float(jnp.max(jnp.abs(qhat))) > 0.99  # saturated, not trivially small
  alpha = 7.5
  q = alpha * qhat
  assert float(jnp.max(jnp.abs(q))) <= alpha
  has_refine = any("refine" in m for m in params)
  assert has_refine == refine_gates


def test_rem_iqn_bcq_bc_heads():
  obs = jnp.ones((5, 6))
  rem = nets.make_networks("rem", 3, (6,), np.float32, num_heads=4)
  p_rem = rem.init(KEY)
  heads = rem.apply(p_rem, obs).values
  assert heads.shape == (5, 4, 3) and _param_shapes(p_rem)["heads/w"] == (56, 12)
  # Mixing in parameter space equals mixing the heads' outputs: sum_k w_k Q_k.
  w = jnp.array([0.1, 0.2, 0.3, 0.4])
  mixed = rem.apply(p_rem, obs, head_weights=w).values
  np.testing.assert_allclose(mixed, jnp.einsum("bha,h->ba", heads, w), rtol=1e-5, atol=1e-6)

  iqn = nets.make_networks("iqn", 3, (6,), np.float32)
  p = iqn.init(KEY)
  taus = jax.random.uniform(KEY, (5, 8))
  out = iqn.apply(p, obs, taus)
  assert out.values.shape == (5, 8, 3)
  np.testing.assert_array_equal(out.taus, taus)
  assert _param_shapes(p)["tau_embedding/w"] == (64, 56)
  # Different taus give different quantiles of the same state.
  assert not np.allclose(out.values[:, 0], iqn.apply(p, obs, taus[:, ::-1]).values[:, 0])
  with pytest.raises(ValueError):
    iqn.apply(p, obs)

  bcq = nets.make_networks("bcq", 3, (6,), np.float32)
  pb = bcq.init(KEY)
  out = bcq.apply(pb, obs)
  assert out.values.shape == (5, 3) and out.logits.shape == (5, 3)
  torsos = [m for m in pb if "bsuite_mlp" in m]
  assert len(torsos) == 2  # one shared torso (two layers), two heads
  bc = nets.make_networks("bc", 3, (6,), np.float32)
  out = bc.apply(bc.init(KEY), obs)
  assert out.values is None and out.logits.shape == (5, 3)


def test_cosine_embedding_by_hand():
  emb = nets.cosine_embedding(jnp.array([[0.25]]), num_cosines=4)
  np.testing.assert_allclose(emb[0, 0], np.cos(np.pi * 0.25 * np.arange(4)), atol=1e-6)


def test_bad_head_or_torso():
  with pytest.raises(ConfigError, match="head must be one of"):
    nets.make_networks("dueling", 3, (6,))
  with pytest.raises(ConfigError, match="network must be one of"):
    nets.make_networks("q", 3, (6,), network="resnet").init(KEY)
