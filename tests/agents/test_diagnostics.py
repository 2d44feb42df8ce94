"""Training diagnostics: the ranking weights at the guard, each loss part's share of the loss and of the
gradient norm, saturated tanh outputs and the fit of the behaviour value (issue: the paper horizon)."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from rbve.agents import losses
from rbve.agents.builders import EnvironmentSpec, builder_for
from rbve.agents.loss_fns import LossParams
from rbve.types import Transitions

OBS, A, B = 3, 3, 8
SPEC = EnvironmentSpec((OBS,), np.dtype(np.float32), A)


def _batch(rows, returns=None, seed=0):
  rng = np.random.default_rng(seed)
  f32 = np.float32
  g = rng.normal(size=rows).astype(f32) if returns is None else np.asarray(returns, f32)
  return Transitions(
    observation=jnp.asarray(rng.normal(size=(rows, OBS)).astype(f32)),
    action=jnp.asarray(rng.integers(0, A, rows).astype(np.int32)),
    reward=jnp.asarray(rng.normal(size=rows).astype(f32)),
    discount=jnp.full(rows, 0.99, jnp.float32),
    next_observation=jnp.asarray(rng.normal(size=(rows, OBS)).astype(f32)),
    next_action=jnp.asarray(rng.integers(0, A, rows).astype(np.int32)),
    return_to_go=jnp.asarray(g),
    episode_return=jnp.asarray(g),
  )


def _loss_and_params(name, **overrides):
  builder = builder_for(name, batch_size=B, **overrides)
  networks = builder.make_networks(SPEC)
  learner = builder.make_learner(networks)
  state = learner.init(jax.random.PRNGKey(0))
  online = LossParams(state.params, state.log_alpha)
  target = LossParams(state.target_params, state.target_log_alpha)
  return learner, networks, online, target


def test_ranking_at_guard_counts_exponents_at_the_guard():
  learner, networks, online, target = _loss_and_params("BR")
  # Returns 0 x 6 and 100 x 2: mean 25, exponents (G - 25) / 0.5 = -50 (x6) and 150 (x2, at the guard).
  batch = _batch(B, [0.0] * 6 + [100.0] * 2)
  _, metrics = learner.loss(networks, online, target, batch, jax.random.PRNGKey(1))
  assert float(metrics["ranking_at_guard"]) == pytest.approx(0.25)
  assert float(metrics["ranking_weight_mean"]) == pytest.approx(2 * np.exp(20.0) / 8, rel=1e-5)
  learner, networks, online, target = _loss_and_params("BR", ranking_weights="standardised")
  _, metrics = learner.loss(networks, online, target, batch, jax.random.PRNGKey(1))
  assert float(metrics["ranking_at_guard"]) == 0.0  # standardised: (G - mean) / (0.5 std) = 2 / sqrt(3) / 0.5


def test_loss_shares_and_parts_add_up():
  learner, networks, online, target = _loss_and_params("BRr")
  batch = _batch(4 * B)
  key = jax.random.PRNGKey(2)
  total, metrics = learner.loss(networks, online, target, batch, key)
  parts = learner.loss.parts(networks, online, target, batch, key)
  assert sorted(parts) == ["ranking_loss", "td_loss"]  # the scale terms train alpha alone
  assert float(parts["ranking_loss"]) == pytest.approx(0.05 * float(metrics["ranking_loss"]), rel=1e-6)
  alpha_parts = float(metrics["alpha_loss"]) + float(metrics["alpha_reg_loss"])
  assert float(total) == pytest.approx(sum(float(v) for v in parts.values()) + alpha_parts, rel=1e-5)
  magnitude = {k: abs(float(v)) for k, v in parts.items()}
  for k, v in magnitude.items():
    assert float(metrics[f"{k}_share"]) == pytest.approx(v / sum(magnitude.values()), rel=1e-5)


def test_gradient_shares_against_separate_gradients():
  learner, networks, online, target = _loss_and_params("BR", updates_per_call=1)
  store = _Store(_batch(64, seed=3))
  state = learner.init(jax.random.PRNGKey(0))
  diag = jax.jit(learner._gradient_diagnostics)(state, store)
  # The same batch and key the diagnostics draw, each part's gradient taken on its own.
  from rbve.agents.learning import DIAGNOSTICS_STREAM

  k_sample, k_loss = jax.random.split(jax.random.fold_in(state.rng, DIAGNOSTICS_STREAM))
  batch = store.sample(k_sample, learner.sample_batch_size)
  norms = {}
  for part in ("td_loss", "ranking_loss"):
    f = lambda p, part=part: learner.loss.parts(
      networks, LossParams(p, state.log_alpha), LossParams(state.target_params, state.target_log_alpha), batch, k_loss
    )[part]
    norms[part] = float(optax.global_norm(jax.jit(jax.grad(f))(state.params)))  # one program, not ~50 ops
  for part, n in norms.items():
    assert float(diag[f"{part}_grad_norm"]) == pytest.approx(n, rel=1e-4)
    assert float(diag[f"{part}_grad_share"]) == pytest.approx(n / sum(norms.values()), rel=1e-4)


class _Store(NamedTuple):
  """A jit-safe store: uniform sampling with replacement."""

  data: Transitions

  def sample(self, key, batch_size):
    index = jax.random.randint(key, (batch_size,), 0, self.data.action.shape[0])
    return jax.tree.map(lambda x: x[index], self.data)


def test_diagnostics_leave_training_unchanged_and_are_logged_per_call():
  store = _Store(_batch(64, seed=4))
  with_diag, *_ = _loss_and_params("DDQN", updates_per_call=5)
  b = builder_for("DDQN", batch_size=B, updates_per_call=5)
  without = type(with_diag)(b.make_networks(SPEC), b.config, updates_per_call=5, diagnostics=False)
  s1, m1 = with_diag.update(with_diag.init(jax.random.PRNGKey(0)), store)
  s2, m2 = without.update(without.init(jax.random.PRNGKey(0)), store)
  chex_equal = jax.tree.map(lambda x, y: np.array_equal(np.asarray(x), np.asarray(y)), s1, s2)
  assert all(jax.tree.leaves(chex_equal))
  assert "td_loss_grad_share" not in m1  # off unless asked for
  forced = type(with_diag)(b.make_networks(SPEC), b.config, updates_per_call=5, diagnostics=True)
  s3, m3 = forced.update(forced.init(jax.random.PRNGKey(0)), store)
  assert all(jax.tree.leaves(jax.tree.map(lambda x, y: np.array_equal(np.asarray(x), np.asarray(y)), s1, s3)))
  assert m3["td_loss_grad_share"] == pytest.approx(1.0)  # DDQN: the TD term is the only part
  assert {k: v for k, v in m3.items() if "grad" not in k} == m1


def test_qhat_saturation_and_behaviour_value_error_by_hand():
  learner, networks, online, target = _loss_and_params("BRr")
  batch = _batch(4 * B, seed=5)
  _, metrics = learner.loss(networks, online, target, batch, jax.random.PRNGKey(0))
  qhat = networks.apply(online.params, batch.observation[:B]).values
  assert float(metrics["qhat_saturated"]) == pytest.approx(float(jnp.mean(jnp.abs(qhat) > 0.99)))
  q = jnp.exp(online.log_alpha) * qhat
  q_a = losses.select(q, batch.action[:B])
  assert float(metrics["behaviour_value_error"]) == pytest.approx(
    float(jnp.mean(q_a - batch.return_to_go[:B])), abs=1e-6
  )
  qt = jnp.exp(target.log_alpha) * networks.apply(target.params, batch.next_observation[:B]).values
  td = batch.reward[:B] + batch.discount[:B] * losses.select(qt, batch.next_action[:B]) - q_a
  assert float(metrics["behaviour_td_error"]) == pytest.approx(float(jnp.sqrt(jnp.mean(td**2))), rel=1e-5)


def test_ranking_on_qhat_is_the_hinge_on_the_unscaled_values():
  for values in ("q", "qhat"):
    learner, networks, online, target = _loss_and_params("BRr", ranking_values=values)
    online = online._replace(log_alpha=jnp.asarray(np.log(50.0), jnp.float32))
    batch = _batch(4 * B, seed=6)
    _, metrics = learner.loss(networks, online, target, batch, jax.random.PRNGKey(0))
    qhat = networks.apply(online.params, batch.observation[:B]).values
    ranked = qhat if values == "qhat" else 50.0 * qhat
    weights = losses.return_weights(batch.return_to_go[:B])
    want = jnp.mean(losses.ranking_regularizer(ranked, batch.action[:B], weights, 0.05))
    assert float(metrics["ranking_loss"]) == pytest.approx(float(want), rel=1e-4)
