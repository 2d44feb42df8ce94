"""REM (Agarwal et al., 2020): H linear heads on a shared torso; each update mixes them with random
convex weights w [H] (the same for online and target), Q = sum_k w_k Q_k; the policy uses the mean
over heads (w_k = 1 / H). The network mixes in parameter space (rbve.agents.modules.MultiHeadLinear)."""

from __future__ import annotations

from rbve.agents import config_checks as C
from rbve.agents import losses
from rbve.agents.heads.base import Head, HeadInputs, uniform_head_weights
from rbve.agents.modules import MultiHeadLinear, NetworkOutput, make_torso


class Rem(Head):
  name = "rem"
  config_fields = {"rem_heads": C.positive_int}

  def __init__(self, num_heads: int = 1):
    self._num_heads = int(num_heads)

  @classmethod
  def from_config(cls, config):
    return cls(config.rem_heads)

  @property
  def num_heads(self):
    return self._num_heads

  def network_fn(self, num_actions, network, hidden_sizes):
    num_heads = self._num_heads

    def fn(observation, taus=None, head_weights=None):
      del taus
      h = make_torso(network, hidden_sizes)(observation)
      return NetworkOutput(values=MultiHeadLinear(num_heads, num_actions)(h, head_weights))

    return fn

  def _inputs(self, keys, rows):
    del rows
    return HeadInputs(head_weights=losses.random_convex_weights(keys[0], self._num_heads))

  def policy_inputs(self, key):
    del key
    return HeadInputs(head_weights=uniform_head_weights(self._num_heads))

  def action_values(self, out, alpha=None, inputs=None):
    """The mixture sum_k w_k Q_k [B, A] (the network mixed already when given the weights)."""
    del alpha
    if out.values.ndim == 2:
      return out.values
    return losses.rem_mixture(out.values, inputs.head_weights)

  def __repr__(self):
    return f"Rem(num_heads={self._num_heads})"
