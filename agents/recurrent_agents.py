"""Recurrent offline agents (R2D2, B, BR, CQL, BC) on sequence batches, through the shared learner.

A recurrent agent is an AgentConfig whose `network` is a recurrent core ('r2d2', 'r2d2_impala',
'mlp_lstm'; rbve.agents.heads.RecurrentCore): `builder_for(name, recurrent=True)` or
`builder_from_config(config)` builds its RecurrentNetworks, the generic `Learner` with a
`SequenceLoss` (rbve.agents.loss_fns: unrolls the network over `Sequences` [B, T] and calls
rbve.agents.sequence_losses.sequence_loss), the recurrent policy and its evaluator. `SequenceLearner`
is the same Learner built from networks made directly (rbve.agents.recurrent_networks).

Agents (the paper's DeepMind Lab comparison, section 3.3; one architecture, only the loss differs):
  R2D2  double-Q, n-step (5), value rescaling       (= DDQN's config line with table 6's settings)
  B     SARSA on the dataset action at t + n           BR  B + ranking regulariser (eq. 5)
  CQL   double-Q + CQL(H)                              BC  cross-entropy of the network's outputs
Table 6 (offline column): discount 0.997, target update period 400, minibatch 8 whole episodes,
n = 5 (appendix D), evaluation epsilon 0.4**8; the canonical R2D2 network.
"""

from __future__ import annotations

from typing import Any, Optional

from rbve.agents import heads as heads_lib
from rbve.agents.actors import RecurrentEvaluator, make_recurrent_policy  # noqa: F401 (re-exported)
from rbve.agents.config import AgentConfig, agent_config
from rbve.agents.learning import Learner
from rbve.agents.recurrent_networks import RecurrentNetworks
from rbve.errors import ConfigError

RECURRENT_AGENTS = ("R2D2", "B", "BR", "CQL", "BC")
# Table 6, offline column, and the canonical R2D2 network.
DMLAB_FIELDS: dict[str, Any] = dict(discount=0.997, target_update_period=400, batch_size=8, n_step=5, network="r2d2")


def recurrent_config(name: str, **overrides: Any) -> AgentConfig:
  """The AgentConfig of recurrent agent `name` with table 6's settings, then `overrides`."""
  if name not in RECURRENT_AGENTS:
    raise ConfigError(f"unknown recurrent agent {name!r}: expected one of {', '.join(RECURRENT_AGENTS)}")
  base = agent_config("DDQN" if name == "R2D2" else name)
  return base.replace(**{**DMLAB_FIELDS, "name": name, **overrides})


def SequenceLearner(
  networks: RecurrentNetworks,
  config: AgentConfig,
  *,  # noqa: N802
  updates_per_call: Optional[int] = None,
  value_rescaling: bool = True,
  burn_in: int = 0,
) -> Learner:
  """The generic Learner with a SequenceLoss on `networks` (RecurrentNetworks): store a
  DeviceSequenceStore, update_batches' batches Sequences [K, B, T, ...]. value_rescaling and
  burn_in are written into the config, whose other fields define the loss and optimiser."""
  config = config.replace(value_rescaling=bool(value_rescaling), burn_in=int(burn_in))
  return Learner(
    networks, config, loss=heads_lib.from_config(config).make_loss(config), updates_per_call=updates_per_call
  )
