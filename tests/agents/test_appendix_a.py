"""Appendix A: on eq. 8's network and the 3-transition dataset, Q-learning's w escapes to infinity
while behaviour value estimation (B) stays bounded; with gradient descent and with the Learner."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rbve.agents import appendix_a as aa
from rbve.agents.config import agent_config
from rbve.agents.learning import Learner

BETA, GAMMA = 2.0, 0.99  # beta > 1 / gamma


def test_eq8_gives_eq9():
  w, u = jnp.float32(1.7), jnp.array([0.3, -0.4, 5.0])
  s = jnp.array([0.0, 1.0, BETA])
  q = np.asarray(aa.q_values(w, u, s))
  np.testing.assert_allclose(q[0], [0.3, -0.4, 0.0], rtol=1e-6)  # u1, u2, 0 (never u3)
  np.testing.assert_allclose(q[1], [1.7] * 3, rtol=1e-6)  # w for every action
  np.testing.assert_allclose(q[2], [BETA * 1.7] * 3, rtol=1e-6)  # beta w


def test_eq12_gradients_by_hand():
  p = aa.init_params(w=1.5, u=(0.2, 0.7, 0.0))
  g = jax.grad(aa.loss)(p, jax.tree.map(jnp.asarray, aa.dataset(BETA, GAMMA, "max")), "max")
  np.testing.assert_allclose(g.u, [0.2 - 1.0, 0.7 - GAMMA * 1.5, 0.0], rtol=1e-5)
  np.testing.assert_allclose(g.w, (1 - GAMMA * BETA) * 1.5, rtol=1e-5)
  g = jax.grad(aa.loss)(p, jax.tree.map(jnp.asarray, aa.dataset(BETA, GAMMA, "sarsa")), "sarsa")
  np.testing.assert_allclose(g.w, 1.5, rtol=1e-5)  # no bootstrap at s3: Q(s2, a2) -> 0
  np.testing.assert_allclose(g.u[1], 0.7 - GAMMA * 1.5, rtol=1e-5)  # a' = a2 at s2: Q(s2, a2) = w


def test_dataset_needs_beta_above_one_over_gamma():
  with pytest.raises(ValueError, match="beta > 1/gamma"):
    aa.dataset(beta=1.0, gamma=GAMMA)


def test_gradient_descent_q_learning_diverges_b_does_not():
  w_q, u_q = aa.gradient_descent("max", steps=150, learning_rate=0.1, beta=BETA, gamma=GAMMA)
  assert w_q[-1] > 1e3
  assert np.all(np.diff(w_q[-20:]) > 0)  # still increasing
  # Geometric growth at the rate eq. 12 predicts: w_{t+1} = (1 + lr (gamma beta - 1)) w_t.
  np.testing.assert_allclose(w_q[-1] / w_q[-2], 1 + 0.1 * (GAMMA * BETA - 1), rtol=1e-4)
  assert u_q[-1, 1] > 1e3  # Q(s1, a1) tracks gamma w: the suboptimal path's value blows up too
  w_b, u_b = aa.gradient_descent("sarsa", steps=150, learning_rate=0.1, beta=BETA, gamma=GAMMA)
  assert np.max(np.abs(w_b)) <= 1.0 and abs(w_b[-1]) < 1e-3
  assert np.max(np.abs(u_b)) <= 1.0
  # Q(s1, a0) -> 1 for both: the optimal action's value is learnt either way.
  assert abs(u_b[-1, 0] - 1.0) < 1e-3 and abs(u_q[-1, 0] - 1.0) < 1e-3


def test_generic_learner_with_adam_q_diverges_b_bounded():
  ws = {}
  for name, backup in (("Q", "max"), ("B", "sarsa")):
    cfg = agent_config(name, batch_size=3, learning_rate=1.0, target_update_period=1, updates_per_call=500)
    learner = Learner(aa.networks(w0=1.0), cfg)
    store = aa.FullBatchStore(jax.tree.map(jnp.asarray, aa.dataset(BETA, GAMMA, backup)))
    state = learner.init(jax.random.PRNGKey(0))
    history = []
    for _ in range(4):
      state, metrics = learner.update(state, store)
      history.append(float(state.params["~"]["w"]))
    ws[name] = history
  # Adam steps by about the learning rate per update whatever the gradient's size: w grows linearly.
  assert ws["Q"][-1] > 1e3 and np.all(np.diff(ws["Q"]) > 300)
  assert max(abs(w) for w in ws["B"]) < 1.0
