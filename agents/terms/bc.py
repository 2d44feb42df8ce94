"""Behaviour cloning: bc_coef * mean_B -log softmax(logits)[a] on the head's logits (BCQ, BC)."""

from __future__ import annotations

import jax.numpy as jnp

from rbve.agents import config_checks as C
from rbve.agents import losses
from rbve.agents.terms.base import Term


class BehaviourCloning(Term):
  name = "bc_loss"
  config_fields = {"bc_coef": C.non_negative}
  coef = "bc_coef"

  @classmethod
  def from_config(cls, config):
    return cls(config.bc_coef) if config.bc_coef > 0 else None

  def __call__(self, ctx):
    return jnp.mean(losses.bc_cross_entropy(ctx.out.logits, ctx.a_tm1))
