"""Ranking regulariser (eq. 5): ranking_coef * mean_B w(G) C_rank(V, a), w = return_weights(G).

V is what the hinge ranks (`ranking_values`): 'q', the head's action values Q (alpha Qhat for a
reparametrised head, alpha held fixed), or 'qhat', the values before the scale, Qhat in [-1, 1]
(appendix F, eqs. 13-14; equal to Q for heads without a scale). The weights read G^B as eq. 5
writes it ('batch_mean': exp((G - mean_B G) / beta)) or standardised ('standardised':
exp((G - mean_B G) / (beta std_B G))), both with the e^20 guard (docs/decisions/0009; the readings measured: 0122).

Diagnostics (means over the batch): ranking_at_guard, the share of weights whose exponent reached
the guard; ranking_weight_mean, the mean weight.
"""

from __future__ import annotations

import jax.numpy as jnp

from rbve.agents import config_checks as C
from rbve.agents import losses
from rbve.agents.terms.base import Term

RANKING_VALUES = ("q", "qhat")
RANKING_WEIGHTS = ("batch_mean", "standardised")


class Ranking(Term):
  name = "ranking_loss"
  config_fields = {
    "ranking_coef": C.non_negative,
    "ranking_margin": C.non_negative,
    "ranking_beta": C.positive,
    "ranking_values": C.one_of(RANKING_VALUES),
    "ranking_weights": C.one_of(RANKING_WEIGHTS),
  }
  coef = "ranking_coef"

  def __init__(self, weight, margin, beta, values="q", weighting="batch_mean"):
    super().__init__(weight)
    self.margin, self.beta = margin, beta
    self.values, self.weighting = values, weighting

  @classmethod
  def from_config(cls, config):
    if not config.ranking_coef > 0:
      return None
    return cls(
      config.ranking_coef, config.ranking_margin, config.ranking_beta, config.ranking_values, config.ranking_weights
    )

  def __call__(self, ctx):
    exponent = losses.return_weight_exponents(ctx.g, self.beta, standardise=self.weighting == "standardised")
    guard = losses.DEFAULT_MAX_EXPONENT
    weights = jnp.exp(jnp.minimum(exponent, guard))
    values = ctx.q if self.values == "q" else ctx.q / ctx.alpha
    ctx.diagnostics["ranking_at_guard"] = jnp.mean((exponent >= guard).astype(jnp.float32))
    ctx.diagnostics["ranking_weight_mean"] = jnp.mean(weights)
    return jnp.mean(losses.ranking_regularizer(values, ctx.a_tm1, weights, self.margin))

  def __repr__(self):
    return f"Ranking(weight={self.weight}, values={self.values!r}, weighting={self.weighting!r})"
