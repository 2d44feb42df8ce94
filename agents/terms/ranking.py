"""Ranking regulariser (eq. 5): ranking_coef * mean_B w(G) C_rank(Q, a), w = return_weights(G)."""

from __future__ import annotations

import jax.numpy as jnp

from rbve.agents import losses
from rbve.agents.terms.base import Term


class Ranking(Term):
  name = "ranking_loss"
  coef = "ranking_coef"

  def __init__(self, weight, margin, beta):
    super().__init__(weight)
    self.margin, self.beta = margin, beta

  @classmethod
  def from_config(cls, config):
    if not config.ranking_coef > 0:
      return None
    return cls(config.ranking_coef, config.ranking_margin, config.ranking_beta)

  def __call__(self, ctx):
    weights = losses.return_weights(ctx.g, self.beta)
    return jnp.mean(losses.ranking_regularizer(ctx.q, ctx.a_tm1, weights, self.margin))
