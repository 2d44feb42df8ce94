"""The scale alpha of the reparametrised critic Q = alpha Qhat (eqs. 6, 7; algorithm 1).

On all B2 rows, Qhat from the current theta with its gradient stopped (the first B1 rows reuse the
theta pass, the other B2 - B1 rows get a forward pass of their own):
  alpha_loss     = mean td_loss(td(alpha)) over the rows with a target   (eq. 6, in alpha)
  alpha_reg_loss = mean relu(alpha Qhat(s, a) - G^B)^2                  (eq. 7), weight alpha_reg_coef
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from rbve.agents import config_checks as C
from rbve.agents import losses
from rbve.agents.modules import TdInput
from rbve.agents.terms.base import Term


def weighted_mean(x, weights):
  """mean(x), or sum(w x) / max(sum(w), 1) over the rows that have a target (w in {0, 1})."""
  if weights is None:
    return jnp.mean(x)
  return jnp.sum(weights * x) / jnp.maximum(jnp.sum(weights), 1.0)


def alpha_terms(ctx):
  """(alpha_loss, alpha_reg_loss), computed once per update and shared through ctx.cache."""
  if "alpha_terms" in ctx.cache:
    return ctx.cache["alpha_terms"]
  ctx = ctx.unviewed if ctx.unviewed is not None else ctx  # the rows before the head's view
  cfg, batch, backup, head = ctx.config, ctx.batch, ctx.backup, ctx.head
  sg = jax.lax.stop_gradient
  b1 = cfg.batch_size
  rest = lambda x: x[b1:]  # noqa: E731
  qhat_rest = ctx.networks.apply(sg(ctx.online.params), jax.tree.map(rest, batch.observation)).values
  qhat = jnp.concatenate([sg(ctx.out.values), qhat_rest], axis=0)  # [B2, A]
  alpha = jnp.exp(ctx.online.log_alpha)
  a_tm1 = head.dataset_actions(ctx.networks, batch.action)
  g = batch.return_to_go.astype(jnp.float32)
  out_t = None if ctx.out_t is None else ctx.out_t._replace(values=sg(ctx.out_t.values))
  td = head.td_error(
    backup,
    TdInput(
      out=ctx.out._replace(values=qhat),
      out_t=out_t,
      out_t_online=ctx.out_t_online,
      a_tm1=a_tm1,
      r_t=batch.reward.astype(jnp.float32),
      d_t=batch.discount.astype(jnp.float32),
      a_t=head.dataset_actions(ctx.networks, batch.next_action),
      g=g,
      alpha=alpha,
      alpha_target=jnp.exp(ctx.target.log_alpha),
      inputs=ctx.inputs,
    ),
  )
  alpha_td = weighted_mean(losses.td_loss(td, cfg.td_loss, cfg.huber_delta), ctx.has_target)
  alpha_reg = jnp.mean(losses.alpha_regularizer(alpha * head.q_of_action(qhat, a_tm1), g))
  ctx.cache["alpha_terms"] = (alpha_td, alpha_reg)
  return alpha_td, alpha_reg


# Algorithm 1's step of alpha: where sqrt(B1 / B2) goes (decision 0020).
ALPHA_FACTOR_MODES = ("step_size", "gradient")


class AlphaTd(Term):
  name = "alpha_loss"
  scale_only = True
  # The alpha step: B2 / B1, eta2 / eta1 and where sqrt(B1 / B2) goes.
  config_fields = {
    "alpha_batch_multiplier": C.positive_int,
    "alpha_lr_factor": C.positive,
    "alpha_factor_mode": C.one_of(ALPHA_FACTOR_MODES),
  }

  @classmethod
  def from_config(cls, config):
    return cls(None) if config.reparametrized else None

  def __call__(self, ctx):
    return alpha_terms(ctx)[0]


class AlphaRegularizer(Term):
  name = "alpha_reg_loss"
  scale_only = True
  config_fields = {"alpha_reg_coef": C.non_negative}

  @classmethod
  def from_config(cls, config):
    return cls(config.alpha_reg_coef) if config.reparametrized else None

  def __call__(self, ctx):
    return alpha_terms(ctx)[1]
