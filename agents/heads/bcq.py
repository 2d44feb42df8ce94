"""Discrete BCQ (Fujimoto et al., 2019): a Q head and a BC head on a shared torso; a' and the policy's
action are the argmax of Q over the actions the BC head allows (pi(a|s) / max pi >= bcq_threshold)."""

from __future__ import annotations

import haiku as hk

from rbve.agents import config_checks as C
from rbve.agents import losses
from rbve.agents.heads.base import Head
from rbve.agents.modules import NetworkOutput, make_torso


class Bcq(Head):
  name = "bcq"
  config_fields = {"bcq_threshold": C.unit_interval}

  def __init__(self, threshold: float = 0.3):
    self.threshold = float(threshold)

  @classmethod
  def from_config(cls, config):
    return cls(config.bcq_threshold)

  def network_fn(self, num_actions, network, hidden_sizes):
    def fn(observation, taus=None, head_weights=None):
      del taus, head_weights
      h = make_torso(network, hidden_sizes)(observation)
      return NetworkOutput(
        values=hk.Linear(num_actions, name="q")(h), logits=hk.Linear(num_actions, name="bc_logits")(h)
      )

    return fn

  def greedy_actions(self, out):
    return losses.bcq_greedy_actions(out.values, out.logits, self.threshold)

  def td_error(self, backup, x):
    """SARSA's error on a' = a_t, or on the filtered argmax of the backup's selector at s'."""
    q_tm1 = self.action_values(x.out, x.alpha, x.inputs)
    if not backup.bootstraps:
      return backup.td_error(q_tm1, x.a_tm1, x.r_t, x.d_t, None, None, x.a_t, x.g)
    q_t = self.action_values(x.out_t, x.alpha_target, x.inputs)
    a_star = x.a_t if backup.on_dataset else self.greedy_actions(backup.selector(x.out_t, x.out_t_online))
    return losses.sarsa_td_error(q_tm1, x.a_tm1, x.r_t, x.d_t, q_t, a_star)

  def __repr__(self):
    return f"Bcq(threshold={self.threshold})"
