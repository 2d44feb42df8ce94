"""Appendix A's MDP and eq. 8's network: offline Q-learning escapes to infinity, B does not.

States s1 = 0, s2 = 1, s3 = beta (features), s4 terminal; actions a0, a1, a2; r(s1, a0) = 1, all
other rewards 0. The network (eq. 8), for a state feature s and a one-hot action a:

  Q(s, a) = w relu(s) + u1 relu(a[0] - 2 s) + u2 relu(a[1] - 2 s) + u3 relu(-2 s - a[2]).

Eq. 9 (Q(s1, a0) = u1, Q(s1, a1) = u2, Q(s1, a2) = 0, Q(s2, .) = w, Q(s3, .) = beta w) holds with
the one-hot encoding a_i = e_i (a0 = [1, 0, 0], a1 = [0, 1, 0], a2 = [0, 0, 1]). The appendix writes
a0 = [0, 0, 1], a2 = [1, 0, 0], which would make Q(s1, a0) = 0 and Q(s1, a2) = u1, contradicting
eq. 9; we take eq. 9 as the specification and index actions as e_i.

The dataset (beta > 1 / gamma): D = {(s1, a0, 1, s4), (s1, a1, 0, s2), (s2, a2, 0, s3)}.
Q-learning (eq. 11, theta' = theta): grad_w = (1 - gamma beta) w < 0 for w > 0, so w grows
geometrically under gradient descent (linearly, at about the learning rate per step, under Adam).
B (eq. 3) bootstraps only on dataset pairs (s', a') in D: the second tuple's a' is a2 (the dataset
action at s2); D holds no action at s3, so the third tuple has no bootstrap term and its target is
its reward, G^B(s3) = 0. Its Transitions copy for B therefore carries discount 0 (`dataset(backup=
'sarsa')`). Then grad_w = w and w -> 0: bounded. (Bootstrapping B on an invented action at s3 would
diverge exactly like Q-learning, since Q(s3, .) = beta w does not depend on the action.)
"""

from __future__ import annotations

from typing import NamedTuple

import haiku as hk
import jax
import jax.numpy as jnp
import numpy as np

from rbve.agents import heads, losses
from rbve.agents.networks import AgentNetworks, NetworkOutput
from rbve.types import Transitions

NUM_ACTIONS = 3
DEFAULT_BETA = 2.0
DEFAULT_GAMMA = 0.99


class Eq8Params(NamedTuple):
  w: jax.Array  # scalar
  u: jax.Array  # [3]: u1, u2, u3


def init_params(w: float = 1.0, u=(0.0, 0.0, 0.0)) -> Eq8Params:
  return Eq8Params(jnp.asarray(w, jnp.float32), jnp.asarray(u, jnp.float32))


def q_value(w: jax.Array, u: jax.Array, s: jax.Array, a: jax.Array) -> jax.Array:
  """Eq. 8 for state features s [B] and one-hot actions a [B, 3] -> [B]."""
  relu = jax.nn.relu
  return w * relu(s) + u[0] * relu(a[:, 0] - 2 * s) + u[1] * relu(a[:, 1] - 2 * s) + u[2] * relu(-2 * s - a[:, 2])


def q_values(w: jax.Array, u: jax.Array, s: jax.Array) -> jax.Array:
  """Q(s, a_i) for the three actions a_i = e_i: s [B] -> [B, 3]."""
  eye = jnp.eye(NUM_ACTIONS, dtype=jnp.float32)
  return jnp.stack(
    [q_value(w, u, s, jnp.broadcast_to(eye[i], s.shape + (NUM_ACTIONS,))) for i in range(NUM_ACTIONS)], axis=-1
  )


def state_features(beta: float = DEFAULT_BETA) -> dict[str, float]:
  return {"s1": 0.0, "s2": 1.0, "s3": float(beta), "s4": 0.0}


def dataset(beta: float = DEFAULT_BETA, gamma: float = DEFAULT_GAMMA, backup: str = "max") -> Transitions:
  """D as Transitions (observation [3, 1]); backup='sarsa' gives B's SARSA tuples (module doc).

  discount = gamma for a non-terminal next state, 0 into s4 (terminal) and, for 'sarsa', into s3.
  return_to_go = G^B: 1, 0, 0.
  """
  if beta <= 1.0 / gamma:
    raise ValueError(f"appendix A needs beta > 1/gamma = {1 / gamma:.4f}, found beta={beta}")
  f = state_features(beta)
  third_discount = 0.0 if backup == "sarsa" else gamma
  return Transitions(
    observation=np.array([[f["s1"]], [f["s1"]], [f["s2"]]], np.float32),
    action=np.array([0, 1, 2], np.int32),
    reward=np.array([1.0, 0.0, 0.0], np.float32),
    discount=np.array([0.0, gamma, third_discount], np.float32),
    next_observation=np.array([[f["s4"]], [f["s2"]], [f["s3"]]], np.float32),
    # a' at s4: unused (discount 0); at s2: a2 (the dataset action there); at s3: none in D.
    next_action=np.array([0, 2, 0], np.int32),
    return_to_go=np.array([1.0, 0.0, 0.0], np.float32),
    episode_return=np.array([1.0, 0.0, 0.0], np.float32),
  )


def td_errors(params: Eq8Params, target_params: Eq8Params, batch: Transitions, backup: str) -> jax.Array:
  """Per-transition TD errors with the repo's losses ('max': eq. 2/11, 'sarsa': eq. 3)."""
  s = jnp.asarray(batch.observation)[:, 0]
  s_next = jnp.asarray(batch.next_observation)[:, 0]
  q_tm1 = q_values(params.w, params.u, s)
  q_t = q_values(target_params.w, target_params.u, s_next)
  a = jnp.asarray(batch.action)
  r = jnp.asarray(batch.reward)
  d = jnp.asarray(batch.discount)
  if backup == "max":
    return losses.q_learning_td_error(q_tm1, a, r, d, q_t)
  if backup == "sarsa":
    return losses.sarsa_td_error(q_tm1, a, r, d, q_t, jnp.asarray(batch.next_action))
  raise ValueError(f"backup must be 'max' or 'sarsa', found {backup!r}")


def loss(params: Eq8Params, batch: Transitions, backup: str) -> jax.Array:
  """Eq. 11: sum over D of 0.5 td^2 with theta' = theta (numerically; no gradient through it)."""
  target = jax.lax.stop_gradient(params)
  return jnp.sum(losses.td_loss(td_errors(params, target, batch, backup)))


def gradient_descent(
  backup: str,
  steps: int,
  learning_rate: float = 0.1,
  beta: float = DEFAULT_BETA,
  gamma: float = DEFAULT_GAMMA,
  w0: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
  """Batch gradient descent on eq. 11 (or B's loss): (w [steps + 1], u [steps + 1, 3])."""
  batch = jax.tree.map(jnp.asarray, dataset(beta, gamma, backup))
  grad = jax.grad(loss)

  def body(p, _):
    g = grad(p, batch, backup)
    p = jax.tree.map(lambda x, gx: x - learning_rate * gx, p, g)
    return p, p

  p0 = init_params(w0)
  _, trajectory = jax.jit(lambda p: jax.lax.scan(body, p, None, length=steps))(p0)
  w = np.concatenate([[w0], np.asarray(trajectory.w)])
  u = np.concatenate([np.asarray(p0.u)[None], np.asarray(trajectory.u)])
  return w, u


def networks(w0: float = 1.0) -> AgentNetworks:
  """Eq. 8 as AgentNetworks (head 'q', observation [1], 3 actions) for the generic Learner."""

  def fn(observation, taus=None):
    del taus
    w = hk.get_parameter("w", [], init=hk.initializers.Constant(w0))
    u = hk.get_parameter("u", [NUM_ACTIONS], init=jnp.zeros)
    return NetworkOutput(values=q_values(w, u, observation[:, 0].astype(jnp.float32)))

  return AgentNetworks(
    transformed=hk.without_apply_rng(hk.transform(fn)),
    head=heads.make("q"),
    num_actions=NUM_ACTIONS,
    observation_shape=(1,),
    observation_dtype=np.dtype(np.float32),
  )


class FullBatchStore(NamedTuple):
  """A store whose `sample` returns all of D every time (batch gradient descent, as appendix A)."""

  data: Transitions

  def sample(self, key, batch_size: int) -> Transitions:
    del key
    if batch_size != self.data.action.shape[0]:
      raise ValueError(
        f"FullBatchStore holds {self.data.action.shape[0]} transitions; use "
        f"batch_size={self.data.action.shape[0]}, found {batch_size}"
      )
    return self.data
