"""Behaviour cloning: Linear(A) logits on the torso; the policy is greedy w.r.t. the logits and
there are no action values (no TD term, no value metrics)."""

from __future__ import annotations

import haiku as hk

from rbve.agents.heads.base import Head
from rbve.agents.modules import NetworkOutput, make_torso


class BehaviourCloningHead(Head):
  name = "bc"
  has_values = False
  recurrent_ready = True

  def network_fn(self, num_actions, network, hidden_sizes):
    def fn(observation, taus=None, head_weights=None):
      del taus, head_weights
      h = make_torso(network, hidden_sizes)(observation)
      return NetworkOutput(logits=hk.Linear(num_actions, name="logits")(h))

    return fn

  def action_values(self, out, alpha=None, inputs=None):
    """The logits (what the policy ranks actions by)."""
    del alpha, inputs
    return out.logits
