"""rbve.agents: the paper's agents and baselines as loss compositions of one generic learner.

from rbve.agents import losses                      # pure loss functions
from rbve.agents import heads, backups, terms       # the parts a loss object composes
from rbve.agents import builder_for, agent_config   # configs, builders, learner
"""

from rbve.agents.builders import AgentBuilder, EnvironmentSpec, builder_for, builder_from_config
from rbve.agents.config import AGENTS, AgentConfig, agent_config, atari_config
from rbve.agents.learning import Learner, LearnerState, PolicyParams
from rbve.agents.loss_fns import LossParams, SequenceLoss, TransitionLoss
from rbve.agents.modules import AgentNetworks, NetworkOutput
from rbve.jax_runtime import unroll_threefry_on_cpu

unroll_threefry_on_cpu()  # same bits as JAX's CPU lowering, without its loop (rbve.jax_runtime)

__all__ = [
  "AGENTS",
  "AgentBuilder",
  "AgentConfig",
  "AgentNetworks",
  "EnvironmentSpec",
  "Learner",
  "LearnerState",
  "LossParams",
  "NetworkOutput",
  "PolicyParams",
  "SequenceLoss",
  "TransitionLoss",
  "agent_config",
  "atari_config",
  "builder_for",
  "builder_from_config",
]
