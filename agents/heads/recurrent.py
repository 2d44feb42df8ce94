"""The recurrent core as a head: torso ++ previous action and reward -> LSTM -> dueling head
(rbve.agents.recurrent_networks), trained on Sequences by a SequenceLoss.

config.network names the core: 'r2d2' (canonical R2D2, Nature torso), 'r2d2_impala' (the IMPALA
ResNet torso), 'mlp_lstm' (vector observations: config.hidden_sizes torso). config.lstm_size None
keeps the core's default width. The network's outputs are action values in h-space (R2D2's value
rescaling) or BC logits (config.head 'bc'); the policy reports h^{-1}(Q) of its action when the agent
trains with value rescaling.
"""

from __future__ import annotations

from rbve.agents import actors
from rbve.agents import config_checks as C
from rbve.agents import recurrent_networks as rn
from rbve.agents.heads.base import Head
from rbve.agents.loss_fns import SequenceLoss

# network name -> (recurrent_networks.network_factory kind, its keyword arguments from a config)
CORES = ("r2d2", "r2d2_impala", "mlp_lstm")


def _core_kwargs(config) -> tuple[str, dict]:
  lstm = {} if config.lstm_size is None else {"lstm_size": int(config.lstm_size)}
  if config.network == "r2d2":
    return "r2d2", dict(torso="nature", **lstm)
  if config.network == "r2d2_impala":
    return "r2d2", dict(torso="impala", **lstm)
  return "mlp_lstm", dict(hidden_sizes=tuple(config.hidden_sizes), **lstm)


class RecurrentCore(Head):
  name = "recurrent"
  config_fields = {
    "lstm_size": C.optional(C.positive_int, "the core's default"),
    "value_rescaling": C.boolean,
    "burn_in": C.non_negative_int,
  }

  def __init__(self, has_values: bool = True, value_rescaling: bool = True, recurrent_ready: bool = True):
    self.has_values = bool(has_values)
    self.value_rescaling = bool(value_rescaling)
    self.output_recurrent_ready = bool(recurrent_ready)

  @classmethod
  def from_config(cls, config, output_head: type[Head] = Head):
    """output_head: the registered head class of config.head; its has_values says whether the
    core's outputs are action values (False for BC's logits)."""
    return cls(output_head.has_values, config.value_rescaling, output_head.recurrent_ready)

  def make_networks(self, config, spec) -> rn.RecurrentNetworks:
    kind, kwargs = _core_kwargs(config)
    nets = rn.make_recurrent_networks(
      rn.network_factory(kind, int(spec.num_actions), **kwargs),
      int(spec.num_actions),
      spec.observation_shape,
      spec.observation_dtype,
    )
    return nets._replace(head=self)

  def make_loss(self, config):
    return SequenceLoss(config, has_values=self.has_values, recurrent_ready=self.output_recurrent_ready)

  def make_policy(self, networks, config, epsilon: float):
    """policy(params, key, observation, prev_action, prev_reward, is_first, state)
    -> (action, Q of the action in return units, next state); `policy.initial_state(batch)`."""
    return actors.make_recurrent_policy(networks, epsilon, self.value_rescaling and self.has_values)

  def make_actor(self, policy, environment, *, discount: float, seed: int):
    return actors.RecurrentEvaluator.from_policy(policy, environment, discount=discount, seed=seed)

  def __repr__(self):
    return f"RecurrentCore(has_values={self.has_values}, value_rescaling={self.value_rescaling})"
