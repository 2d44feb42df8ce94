"""Heads: one object per head kind, owning its network and the one map from network output to
action values (the loss and the policy both call it). The registry has one line per head.

  'q'     PlainQ                 Q(s, .) = Linear(A)(torso(s))
  'tanh'  TanhQ                  Q = alpha Qhat, Qhat = tanh (refine-gated) in [-1, 1] (sec. 2.3)
  'rem'   Rem                    random convex mixtures of H heads (Agarwal et al., 2020)
  'iqn'   Iqn                    implicit quantiles (Dabney et al., 2018)
  'bcq'   Bcq                    Q + BC logits, filtered argmax (Fujimoto et al., 2019)
  'bc'    BehaviourCloningHead   logits only
  'decoupled'     DecoupledQ     float actions: Q(s, a) = mean_d Q_d(s, a_d), K bins per dimension
  'decoupled_bc'  DecoupledBC    float actions: per-dimension BC logits
  'td3bc'         Td3BcHead      float actions: twin critics + deterministic actor (TD3+BC)
  'crr'           CrrHead        float actions: critic + Gaussian policy (CRR)
  recurrent cores (config.network in CORES): RecurrentCore (rbve.agents.heads.recurrent)

`from_config(config)` picks the head of an AgentConfig; `register(name, cls)` adds one (see
docs/extending.md).
"""

from __future__ import annotations

from rbve.agents import modules
from rbve.agents.heads.actor_critic import ActorCriticHead, CrrHead, Td3BcHead
from rbve.agents.heads.base import Head, HeadInputs
from rbve.agents.heads.bc import BehaviourCloningHead
from rbve.agents.heads.bcq import Bcq
from rbve.agents.heads.decoupled import DecoupledBC, DecoupledQ
from rbve.agents.heads.iqn import Iqn
from rbve.agents.heads.q import PlainQ
from rbve.agents.heads.recurrent import CORES, RecurrentCore
from rbve.agents.heads.rem import Rem
from rbve.agents.heads.tanh import TanhQ

HEADS: dict[str, type[Head]] = {
  "q": PlainQ,
  "tanh": TanhQ,
  "rem": Rem,
  "iqn": Iqn,
  "bcq": Bcq,
  "bc": BehaviourCloningHead,
  "decoupled": DecoupledQ,
  "decoupled_bc": DecoupledBC,
  "td3bc": Td3BcHead,
  "crr": CrrHead,
}

# The head a float-action (continuous) dataset uses in place of a discrete one (rbve.agents.config
# .for_float_actions); heads not listed have no float-action form.
FLOAT_ACTION_HEADS: dict[str, str] = {"q": "decoupled", "bc": "decoupled_bc"}

# Feed-forward torsos and recurrent cores: the values of AgentConfig.network.
NETWORKS: tuple[str, ...] = modules.TORSOS + CORES


def names() -> tuple[str, ...]:
  """The registered head names."""
  return tuple(HEADS)


def register(name: str, cls: type[Head]) -> type[Head]:
  """Adds head class `cls` under `name` (AgentConfig.head = name then selects it)."""
  if name in HEADS and HEADS[name] is not cls:
    raise ValueError(f"a head {name!r} is registered already ({HEADS[name].__name__})")
  HEADS[name] = cls
  return cls


def make(name: str) -> Head:
  """The head `name` with its default options."""
  return HEADS[name]()


def is_recurrent(config) -> bool:
  """Whether config.network names a recurrent core."""
  return config.network in CORES


def from_config(config) -> Head:
  """The head object of an AgentConfig (its options from the config's fields)."""
  if is_recurrent(config):
    return RecurrentCore.from_config(config, HEADS[config.network_head])
  return HEADS[config.network_head].from_config(config)


__all__ = [
  "ActorCriticHead",
  "CrrHead",
  "Td3BcHead",
  "CORES",
  "FLOAT_ACTION_HEADS",
  "HEADS",
  "DecoupledBC",
  "DecoupledQ",
  "NETWORKS",
  "Head",
  "HeadInputs",
  "RecurrentCore",
  "from_config",
  "is_recurrent",
  "make",
  "names",
  "register",
  "BehaviourCloningHead",
  "Bcq",
  "Iqn",
  "PlainQ",
  "Rem",
  "TanhQ",
]
