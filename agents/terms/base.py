"""The Term interface: one weighted part of a transition loss, computed from a `LossContext`."""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

import jax


@dataclasses.dataclass
class LossContext:
  """What a term may read in one update (rows: the first batch_size = B1 rows of the batch).

  q: Q(s, .) [B1, A] with alpha held fixed (head.action_values of the online output `out`);
  a_tm1, r_t, d_t, a_t, g: the batch's action, reward, discount, next action and G^B, rows B1;
  batch: the whole batch (B2 rows for reparametrised agents); out_t, out_t_online: next-state
  outputs over all rows (None where the backup needs none); has_target [B2] or None;
  online, target: LossParams (params, log_alpha); alpha: the scale exp(log_alpha) held fixed (1 for
  heads without one); cache: a dict terms may share results through; diagnostics: a dict of scalar
  metrics a term may add (logged with the loss's metrics, not differentiated).
  A head's term_view may map q, the actions, r_t, d_t, g and out to rows of its own (the decoupled
  head: one row per action dimension); `unviewed` is then the context before that view.
  """

  config: Any
  networks: Any
  head: Any
  backup: Any
  online: Any
  target: Any
  batch: Any
  inputs: Any
  out: Any
  q: jax.Array
  a_tm1: jax.Array
  r_t: jax.Array
  d_t: jax.Array
  a_t: jax.Array
  g: jax.Array
  out_t: Any = None
  out_t_online: Any = None
  has_target: Optional[jax.Array] = None
  alpha: Any = 1.0
  cache: dict = dataclasses.field(default_factory=dict)
  diagnostics: dict = dataclasses.field(default_factory=dict)
  unviewed: Optional["LossContext"] = None


class Term:
  """loss += weight * term(ctx) (weight None: added as it is). `name` is its metric key, which the
  learner checks for non-finite values.

  from_config(config) -> the term, or None where the config leaves it out (e.g. a zero coefficient).
  A term that is not an AgentConfig field reads its coefficient from config.extra_terms
  (`extra_coef`). `coef` names the AgentConfig field its weight comes from ('' for none): the
  Learner's `traced` hyperparameters replace that weight by a traced value (a grid of coefficients
  in one vmapped program; docs/decisions/0110).
  """

  name = ""
  coef = ""
  scale_only = False  # True: the term trains the scale alpha alone (no gradient reaches theta)
  config_fields: dict = {}  # the AgentConfig fields this term owns, with their checks (rbve.agents.config_checks)

  def __init__(self, weight: Optional[float] = None):
    self.weight = weight

  @classmethod
  def from_config(cls, config) -> Optional["Term"]:
    raise NotImplementedError

  def __call__(self, ctx: LossContext) -> jax.Array:
    raise NotImplementedError

  def __repr__(self) -> str:
    return f"{type(self).__name__}(weight={self.weight})"


def extra_coef(config, key: str) -> float:
  """The coefficient config.extra_terms gives `key` (0.0 where it is absent)."""
  return float(dict(getattr(config, "extra_terms", ()) or ()).get(key, 0.0))
