"""Losses over sequence batches [B, T]: n-step targets with value rescaling, and the recurrent agents.

Targets (R2D2, Kapturowski et al., 2019), per step t of a row with the n-step components of
`rbve.datasets.sequences` (R_t, Gamma_t, bootstrap step j = t + m):
  y_t = h(R_t + Gamma_t * h^{-1}(Q'(s_j, a*_j)))   with value rescaling,  R_t + Gamma_t * Q'(s_j, a*_j) without,
  h(x) = sign(x) (sqrt(|x| + 1) - 1) + eps x   (rlax.signed_hyperbolic, eps = 1e-3; h^{-1} = signed_parabolic),
  a*_j = the dataset action a_j ('sarsa': behaviour value estimation, B/BR), argmax_a Q_online(s_j, a)
  ('double_q': R2D2, CQL) or argmax_a Q'(s_j, a) ('max'). The network's outputs live in h-space: they
  are h(Q). 'mc' regresses on h(G^B(s_t)). Targets have their gradient stopped.
Every per-step term reuses `rbve.agents.losses` on the flattened [B*T] steps, and the loss is the mean
over trained steps (`mask`):
  L = sum_t mask_t [td_loss(y_t - Q(s_t, a_t)) + ranking_coef C_rank + cql_coef C_cql + bc_coef CE] / sum mask.
A SARSA target whose bootstrap step is the padding of a truncated end (`bootstrap_action_valid` False)
has no dataset action: its TD term is left out (the other terms stay).
For BC the network's outputs are the logits (the same architecture, only the loss differs, as the paper
compares the DeepMind Lab agents).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import chex
import jax
import jax.numpy as jnp

from rbve.agents import losses
from rbve.agents.backups import BACKUP_NAMES
from rbve.datasets.sequences import n_step_components
from rbve.errors import ConfigError

Array = chex.Array
RESCALING_EPS = 1e-3  # R2D2's epsilon of h
SEQUENCE_BACKUPS = BACKUP_NAMES  # every backup (rbve.agents.backups)


def value_rescale(x: Array, eps: float = RESCALING_EPS) -> Array:
  """h(x) = sign(x) (sqrt(|x| + 1) - 1) + eps x."""
  return losses.signed_hyperbolic(x, eps)


def inverse_value_rescale(x: Array, eps: float = RESCALING_EPS) -> Array:
  """h^{-1}(x), so that inverse_value_rescale(value_rescale(x)) = x."""
  return losses.signed_parabolic(x, eps)


def sequence_n_step_components(
  reward: Array, discount: Array, valid: Array, n: int, gamma: float
) -> tuple[Array, Array, Array]:
  """(R_t, Gamma_t, bootstrap step t + m) inside jit from [B, T] rows whose valid steps come first.

  Same numbers as the data pipeline's fields (rbve.datasets.sequences.n_step_components); `last` is
  sum(valid) - 1 per row. reward, discount [B, T] float; valid [B, T] bool; n static int.
  """
  chex.assert_rank([reward, discount, valid], 2)
  chex.assert_equal_shape([reward, discount, valid])
  last = jnp.sum(valid.astype(jnp.int32), axis=1) - 1
  r = jnp.where(valid, reward, 0.0).astype(jnp.float32)
  d = jnp.where(valid, discount, 0.0).astype(jnp.float32)
  return n_step_components(r, d, last, n, gamma, xp=jnp)


def at_steps(x: Array, index: Array) -> Array:
  """x[b, index[b, t], ...] for every b, t.  x [B, T, ...], index [B, T] int -> [B, T, ...]."""
  chex.assert_rank(index, 2)
  expand = index.reshape(index.shape + (1,) * (x.ndim - 2))
  return jnp.take_along_axis(x, expand, axis=1)


def sequence_td_targets(
  q_target: Array,
  q_selector: Array,
  action: Array,
  n_step_return: Array,
  n_step_discount: Array,
  bootstrap_index: Array,
  backup: str = "double_q",
  value_rescaling: bool = True,
  eps: float = RESCALING_EPS,
) -> Array:
  """n-step targets y_t [B, T] (gradient stopped); see the module docstring.

  q_target: target network's outputs [B, T, A]; q_selector: online outputs [B, T, A] (used by
  'double_q' only); action [B, T] int (used by 'sarsa'); n-step components [B, T] from the batch.
  """
  chex.assert_rank([q_target, q_selector, action, n_step_return, n_step_discount, bootstrap_index], [3, 3, 2, 2, 2, 2])
  chex.assert_equal_shape([q_target, q_selector])
  chex.assert_equal_shape([action, n_step_return, n_step_discount, bootstrap_index])
  q_boot = at_steps(q_target, bootstrap_index)  # Q'(s_j, .) [B, T, A]
  if backup == "double_q":
    a_star = jnp.argmax(at_steps(q_selector, bootstrap_index), axis=-1)
  elif backup == "sarsa":
    a_star = at_steps(action, bootstrap_index)
  elif backup == "max":
    a_star = jnp.argmax(q_boot, axis=-1)
  else:
    raise ConfigError(f"sequence_td_targets: backup must be 'double_q', 'sarsa' or 'max', found {backup!r}")
  v = jnp.take_along_axis(q_boot, a_star[..., None].astype(jnp.int32), axis=-1)[..., 0]
  if value_rescaling:
    y = value_rescale(n_step_return + n_step_discount * inverse_value_rescale(v, eps), eps)
  else:
    y = n_step_return + n_step_discount * v
  return jax.lax.stop_gradient(y)


def masked_mean(x: Array, mask: Array) -> Array:
  """sum(mask x) / max(sum(mask), 1)."""
  mask = mask.astype(x.dtype)
  return jnp.sum(mask * x) / jnp.maximum(jnp.sum(mask), 1.0)


@dataclasses.dataclass(frozen=True)
class SequenceLossConfig:
  """The loss fields of one recurrent agent (a subset of rbve.agents.config.AgentConfig's, plus R2D2's
  value rescaling). Build it with `from_agent_config`."""

  backup: str = "double_q"
  bc: bool = False  # the outputs are BC logits and the only term is the cross-entropy
  ranking_coef: float = 0.0
  ranking_margin: float = 0.05
  ranking_beta: float = 0.5
  cql_coef: float = 0.0
  bc_coef: float = 0.0
  td_loss: str = "squared"
  huber_delta: float = 1.0
  value_rescaling: bool = True
  rescaling_eps: float = RESCALING_EPS

  def __post_init__(self):
    if self.backup not in SEQUENCE_BACKUPS:
      raise ConfigError(f"SequenceLossConfig: backup must be one of {SEQUENCE_BACKUPS}, found {self.backup!r}")
    if self.bc != (self.backup == "none"):
      raise ConfigError(
        "SequenceLossConfig: BC (bc=True) has no TD term: use backup='none' with it, "
        f"and only with it (found backup={self.backup!r}, bc={self.bc})"
      )


def from_agent_config(
  config: Any, value_rescaling: bool = True, *, recurrent_ready: bool = True, has_values: bool = True
) -> SequenceLossConfig:
  """The sequence-loss fields of an AgentConfig; recurrent_ready and has_values: what the config's head
  says of itself (rbve.agents.heads: the plain Q head and BC's logits unroll over sequences)."""
  if getattr(config, "reparametrized", False) or not recurrent_ready:
    raise ConfigError(
      f"recurrent agents support the plain 'q' head and 'bc' (found {config.name}: "
      f"head={config.head!r}, reparametrized={config.reparametrized}); the sequence "
      "path has no tanh x alpha, REM, IQN or BCQ head"
    )
  return SequenceLossConfig(
    backup=config.backup,
    bc=not has_values,
    ranking_coef=float(config.ranking_coef),
    ranking_margin=float(config.ranking_margin),
    ranking_beta=float(config.ranking_beta),
    cql_coef=float(config.cql_coef),
    bc_coef=float(config.bc_coef),
    td_loss=config.td_loss,
    huber_delta=float(config.huber_delta),
    value_rescaling=value_rescaling,
  )


def sequence_loss(
  q_online: Array, q_target: Array, batch: Any, config: SequenceLossConfig
) -> tuple[Array, dict[str, Array]]:
  """Scalar loss and metrics of one sequence batch.

  q_online [B, T, A]: the online network unrolled over the batch (gradient flows); q_target [B, T, A]:
  the target network unrolled over it (ignored by 'mc' and BC); batch: `Sequences` [B, T].
  """
  chex.assert_rank([q_online, q_target], 3)
  b, t, num_actions = q_online.shape
  flat = lambda x: jnp.reshape(x, (b * t,) + tuple(x.shape[2:]))  # noqa: E731
  mask = flat(batch.mask).astype(jnp.float32)
  a_tm1 = flat(batch.action).astype(jnp.int32)
  q_tm1 = flat(q_online)
  metrics: dict[str, Array] = {}
  total = jnp.zeros((b * t,), jnp.float32)
  if config.bc:
    ce = losses.bc_cross_entropy(q_tm1, a_tm1)
    total = total + config.bc_coef * ce
    metrics["bc_loss"] = masked_mean(ce, mask)
    metrics["bc_accuracy"] = masked_mean((jnp.argmax(q_tm1, -1) == a_tm1).astype(jnp.float32), mask)
  else:
    if config.backup == "mc":
      g = batch.return_to_go
      y = flat(jax.lax.stop_gradient(value_rescale(g, config.rescaling_eps) if config.value_rescaling else g))
    else:
      y = flat(
        sequence_td_targets(
          q_target,
          jax.lax.stop_gradient(q_online),
          batch.action,
          batch.n_step_return,
          batch.n_step_discount,
          batch.bootstrap_index,
          config.backup,
          config.value_rescaling,
          config.rescaling_eps,
        )
      )
    q_a = losses.select(q_tm1, a_tm1)
    td = y - q_a
    td_term = losses.td_loss(td, config.td_loss, config.huber_delta)
    td_mask = mask
    if config.backup == "sarsa" and batch.bootstrap_action_valid is not None:  # no padding a_j
      has_target = flat(batch.bootstrap_action_valid).astype(jnp.float32)
      td_term = td_term * has_target
      td_mask = mask * has_target
    total = total + td_term
    metrics["td_loss"] = masked_mean(td_term, mask)  # the TD part of `loss` (same normaliser)
    metrics["td_error_abs"] = masked_mean(jnp.abs(td), td_mask)
    metrics["q_mean"] = masked_mean(q_a, mask)
    if config.ranking_coef > 0:
      weights = losses.return_weights(flat(batch.return_to_go), config.ranking_beta, mask=mask > 0)
      rank = losses.ranking_regularizer(q_tm1, a_tm1, weights, config.ranking_margin)
      total = total + config.ranking_coef * rank
      metrics["ranking_loss"] = masked_mean(rank, mask)
    if config.cql_coef > 0:
      cql = losses.cql_regularizer(q_tm1, a_tm1)
      total = total + config.cql_coef * cql
      metrics["cql_loss"] = masked_mean(cql, mask)
    if config.bc_coef > 0:
      ce = losses.bc_cross_entropy(q_tm1, a_tm1)
      total = total + config.bc_coef * ce
      metrics["bc_loss"] = masked_mean(ce, mask)
  loss = masked_mean(total, mask)
  metrics["loss"] = loss
  metrics["trained_steps"] = jnp.sum(mask)
  del num_actions
  return loss, metrics
