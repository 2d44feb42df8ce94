"""Loss objects: a head, a backup and weighted terms composed into one loss for the Learner.

Every loss object has Acme's shape

  loss(networks, online: LossParams, target: LossParams, batch, key) -> (scalar loss, metrics)

with LossParams = (network params, log_alpha), and says which batches it takes (`check_batches`).
TransitionLoss also takes `weights={coef field: value}` (traced scalars replacing the weights of
the terms whose `coef` is that AgentConfig field: a grid of coefficients as one vmapped program).

TransitionLoss (rbve.types.Transitions [B2, ...]; algorithm 1 of appendix E):
  L = mean_{B1} td_loss(td)                 the head's TD loss for the backup, over rows with a target
      + sum_terms weight * term             ranking (eq. 5), CQL, BC, then alpha TD (eq. 6, all B2
                                            rows) and alpha_reg_coef * C(alpha) (eq. 7), then extras
Each part sees the other's parameters through stop_gradient, so one gradient of the sum gives
algorithm 1's two gradients (theta on the first B1 rows, rho = log alpha on all B2).

SequenceLoss (rbve.datasets.sequences.Sequences [B, T, ...]): unrolls the recurrent network over the
batch (online and, where the backup bootstraps, target params) and calls
rbve.agents.sequence_losses.sequence_loss.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from rbve.agents import backups as backups_lib
from rbve.agents import losses, sequence_losses
from rbve.agents import terms as terms_lib
from rbve.agents.recurrent_networks import unroll_sequences
from rbve.agents.terms.alpha import weighted_mean
from rbve.errors import ConfigError


class LossParams(NamedTuple):
  """What a loss differentiates (online) or reads (target): network params and log alpha."""

  params: Any
  log_alpha: jax.Array


class TransitionLoss:
  """The loss of a feed-forward agent on Transitions (see the module docstring)."""

  def __init__(self, config, head, backup=None, terms: Optional[tuple] = None):
    self.config = config
    self.head = head
    self.backup = backup if backup is not None else backups_lib.get(config.backup)
    self.terms = tuple(terms) if terms is not None else terms_lib.from_config(config)

  @property
  def trains_alpha(self) -> bool:
    """Whether log alpha has a gradient (reparametrised agents: a second optimiser steps it)."""
    return bool(self.config.reparametrized)

  @property
  def term_names(self) -> tuple[str, ...]:
    """The metric keys of the loss and its terms (checked for non-finite values)."""
    return ("loss", "td_loss") + tuple(t.name for t in self.terms)

  def check_networks(self, networks) -> None:
    if type(getattr(networks, "head", None)) is not type(self.head):
      raise ConfigError(
        f"agent {self.config.name} needs a {self.head.name!r} head, the networks "
        f"have {getattr(networks.head, 'name', networks.head)!r}; build them with "
        f"AgentBuilder(config).make_networks"
      )

  def check_batches(self, batches, seeds: bool, rows: int) -> None:
    shape = np.shape(batches.action)
    extra = int(self.head.action_dims)  # float action vectors: one more trailing dimension
    rank = (3 if seeds else 2) + extra
    if len(shape) != rank or shape[rank - 1 - extra] != rows:
      lead = "[S, K, B]" if seeds else "[K, B]"
      raise ConfigError(
        f"agent {self.config.name}: batches.action must have shape {lead} with "
        f"B = sample_batch_size = {rows}, found {tuple(shape)}"
        + (
          " (reparametrised agents need alpha_batch_multiplier x batch_size rows; theta uses the first batch_size)"
          if self.config.reparametrized
          else ""
        )
      )

  @property
  def coefficients(self) -> tuple[str, ...]:
    """The AgentConfig fields the terms' weights come from (what `weights=` may replace)."""
    return tuple(t.coef for t in self.terms if t.coef and t.weight is not None)

  def __call__(self, networks, online: LossParams, target: LossParams, batch, key, weights=None):
    cfg, head, backup = self.config, self.head, self.backup
    b1 = cfg.batch_size
    inputs = head.sample_inputs(key, b1)

    a_tm1 = head.dataset_actions(networks, batch.action)
    a_t = head.dataset_actions(networks, batch.next_action)
    has_target = backup.has_target(batch)  # [B2] or None
    r_t = batch.reward.astype(jnp.float32)
    d_t = batch.discount.astype(jnp.float32)
    g = batch.return_to_go.astype(jnp.float32)
    rows = slice(0, b1)
    sg = jax.lax.stop_gradient
    alpha_fixed = jnp.exp(sg(online.log_alpha))
    alpha_target = jnp.exp(target.log_alpha)

    obs1 = jax.tree.map(lambda x: x[rows], batch.observation)
    next_obs = batch.next_observation

    out = networks.apply(online.params, obs1, inputs.taus, inputs.head_weights)
    q1 = head.action_values(out, alpha_fixed, inputs)  # [B1, A]
    metrics = {}

    # TD term on the first B1 rows. Next-state passes (no gradient) cover all rows the update
    # uses: B2 for reparametrised agents, whose alpha terms reuse them.
    out_t_all = out_t_online_all = None
    if backup.bootstraps:
      out_t_all = networks.apply(target.params, next_obs, inputs.taus_t, inputs.head_weights)
      if backup.online_next:
        out_t_online_all = networks.apply(sg(online.params), next_obs, inputs.taus_sel, inputs.head_weights)
    if not backup.has_td:
      td_term = jnp.zeros((), jnp.float32)
    else:
      first = lambda o: None if o is None else jax.tree.map(lambda x: x[rows], o)  # noqa: E731
      td_term = weighted_mean(
        head.td_loss(
          backup,
          out,
          first(out_t_all),
          first(out_t_online_all),
          a_tm1[rows],
          r_t[rows],
          d_t[rows],
          a_t[rows],
          g[rows],
          alpha_fixed,
          alpha_target,
          inputs,
          cfg,
        ),
        None if has_target is None else has_target[rows],
      )
    metrics["td_loss"] = td_term
    total = td_term
    ctx = terms_lib.LossContext(
      config=cfg,
      networks=networks,
      head=head,
      backup=backup,
      online=online,
      target=target,
      batch=batch,
      inputs=inputs,
      out=out,
      q=q1,
      a_tm1=a_tm1[rows],
      r_t=r_t[rows],
      d_t=d_t[rows],
      a_t=a_t[rows],
      g=g[rows],
      out_t=out_t_all,
      out_t_online=out_t_online_all,
      has_target=has_target,
    )
    ctx = head.term_view(ctx)
    for term in self.terms:
      value = term(ctx)
      metrics[term.name] = value
      weight = term.weight if weights is None else weights.get(term.coef, term.weight)
      total = total + (value if weight is None else weight * value)
    metrics["loss"] = total

    if head.has_values:
      q_sg = sg(ctx.q)
      metrics["q_mean"] = jnp.mean(q_sg)
      metrics["q_max"] = jnp.max(q_sg)
      metrics["action_gap"] = jnp.mean(losses.action_gap(q_sg))
      metrics["ranking_violations"] = jnp.mean(losses.ranking_violations(q_sg, ctx.a_tm1, cfg.ranking_margin))
    metrics["alpha"] = jnp.exp(sg(online.log_alpha))
    return total, metrics


class SequenceLoss:
  """The loss of a recurrent agent on Sequences [B, T] (see the module docstring).

  value_rescaling (R2D2's h) and burn_in (steps unrolled with the state's gradient stopped) come
  from the config.
  """

  trains_alpha = False
  coefficients = ()

  def __init__(self, config):
    self.config = config
    self.loss_config = sequence_losses.from_agent_config(config, config.value_rescaling)
    self.backup = backups_lib.get(config.backup)
    self.burn_in = int(config.burn_in)

  @property
  def term_names(self) -> tuple[str, ...]:
    return ("loss", "td_loss", "ranking_loss", "cql_loss", "bc_loss")

  def check_networks(self, networks) -> None:
    if not hasattr(networks, "unroll"):
      raise ConfigError(
        f"agent {self.config.name}: a sequence loss needs recurrent networks "
        f"(rbve.agents.recurrent_networks.RecurrentNetworks), found "
        f"{type(networks).__name__}"
      )

  def check_batches(self, batches, seeds: bool, rows: int) -> None:
    shape = np.shape(batches.action)
    rank = 4 if seeds else 3
    if len(shape) != rank or shape[-2] != rows:
      lead = "[S, K, B, T]" if seeds else "[K, B, T]"
      raise ConfigError(
        f"agent {self.config.name}: sequence batches.action must have shape "
        f"{lead} with B = {rows}, found {tuple(shape)}"
      )

  def __call__(self, networks, online: LossParams, target: LossParams, batch, key):
    del key
    b1 = self.config.batch_size
    batch = jax.tree.map(lambda x: x[:b1], batch)
    q_online, _ = unroll_sequences(networks, online.params, batch, burn_in=self.burn_in)
    if not self.backup.bootstraps:  # MC and BC read no target network
      q_target = jax.lax.stop_gradient(q_online)
    else:
      q_target, _ = unroll_sequences(networks, target.params, batch, burn_in=self.burn_in)
    loss, metrics = sequence_losses.sequence_loss(q_online, q_target, batch, self.loss_config)
    metrics["alpha"] = jnp.exp(jax.lax.stop_gradient(online.log_alpha))
    return loss, metrics
