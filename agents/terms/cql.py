"""CQL(H) (Kumar et al., 2020): cql_coef * mean_B (logsumexp_a' Q(s, a') - Q(s, a))."""

from __future__ import annotations

import jax.numpy as jnp

from rbve.agents import config_checks as C
from rbve.agents import losses
from rbve.agents.terms.base import Term


class Cql(Term):
  name = "cql_loss"
  config_fields = {"cql_coef": C.non_negative}
  coef = "cql_coef"

  @classmethod
  def from_config(cls, config):
    return cls(config.cql_coef) if config.cql_coef > 0 else None

  def __call__(self, ctx):
    return jnp.mean(losses.cql_regularizer(ctx.q, ctx.a_tm1))
