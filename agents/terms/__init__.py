"""Loss terms: the registry (one line per term, in the order they are added to the loss).

A term is a `Term` subclass (terms/base.py) whose from_config(config) returns it or None; see
docs/extending.md. `register(key, cls)` adds one from outside the package (its coefficient then
comes from AgentConfig.extra_terms = ((key, coef), ...)).
"""

from __future__ import annotations

from rbve.agents.terms.alpha import AlphaRegularizer, AlphaTd
from rbve.agents.terms.base import LossContext, Term, extra_coef
from rbve.agents.terms.bc import BehaviourCloning
from rbve.agents.terms.cql import Cql
from rbve.agents.terms.ranking import Ranking

TERMS: dict[str, type[Term]] = {
  "ranking": Ranking,
  "cql": Cql,
  "bc": BehaviourCloning,
  "alpha_td": AlphaTd,
  "alpha_reg": AlphaRegularizer,
}


def register(key: str, cls: type[Term]) -> type[Term]:
  """Adds term class `cls` under `key` (added to the loss after the registered ones)."""
  if key in TERMS and TERMS[key] is not cls:
    raise ValueError(f"a loss term {key!r} is registered already ({TERMS[key].__name__})")
  TERMS[key] = cls
  return cls


def from_config(config) -> tuple[Term, ...]:
  """The terms config uses, in registry order."""
  terms = (cls.from_config(config) for cls in TERMS.values())
  return tuple(t for t in terms if t is not None)


__all__ = ["TERMS", "LossContext", "Term", "extra_coef", "from_config", "register"]
