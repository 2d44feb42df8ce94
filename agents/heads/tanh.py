"""The reparametrised head (section 2.3): Q = alpha Qhat, Qhat = tanh(Linear(A)(torso(s))) in
[-1, 1], or its refine-gated form (appendix E; rbve.agents.modules). alpha = exp(log_alpha) is held
by the learner, not the network."""

from __future__ import annotations

import jax.numpy as jnp

from rbve.agents import config_checks as C
from rbve.agents import losses
from rbve.agents.heads.base import Head
from rbve.agents.modules import NetworkOutput, TanhHead, make_torso

SATURATED = 0.99  # |Qhat| above this counts as tanh's saturated regime (the qhat_saturated metric)


class TanhQ(Head):
  name = "tanh"
  config_selectable = False  # chosen by AgentConfig.reparametrized=True with head 'q'
  config_fields = {"refine_gates": C.boolean}

  def __init__(self, refine_gates: bool = True):
    self.refine_gates = bool(refine_gates)

  @classmethod
  def from_config(cls, config):
    return cls(config.refine_gates)

  def network_fn(self, num_actions, network, hidden_sizes):
    refine_gates = self.refine_gates

    def fn(observation, taus=None, head_weights=None):
      del taus, head_weights
      h = make_torso(network, hidden_sizes)(observation)
      return NetworkOutput(values=TanhHead(num_actions, refine_gates)(h))

    return fn

  def action_values(self, out, alpha=None, inputs=None):
    """Q = alpha Qhat."""
    del inputs
    return alpha * out.values

  def diagnostics(self, out):
    """qhat_saturated: the share of tanh outputs with |Qhat| > 0.99 (section 2.3's saturated regime);
    qhat_abs_mean: mean |Qhat|."""
    qhat = jnp.abs(out.values)
    return {"qhat_saturated": jnp.mean((qhat > SATURATED).astype(jnp.float32)), "qhat_abs_mean": jnp.mean(qhat)}

  def bootstrap_action(self, backup, out_t, out_t_online, a_t):
    """a' of eq. 6: the dataset's a_t (SARSA), None (max over Qhat', 'max'), or the online
    argmax (double-Q; alpha > 0, so the argmax of Qhat is that of Q)."""
    if backup.on_dataset:
      return a_t
    selector = backup.selector(out_t, out_t_online)
    if selector is out_t:
      return None
    return jnp.argmax(selector.values, axis=-1).astype(jnp.int32)

  def td_error(self, backup, x):
    """Eq. 6's td on Qhat (MC: G - alpha Qhat(s, a))."""
    qhat_tm1 = x.out.values
    if not backup.bootstraps:
      return backup.td_error(x.alpha * qhat_tm1, x.a_tm1, x.r_t, x.d_t, None, None, x.a_t, x.g)
    return losses.reparametrized_td_error(
      qhat_tm1,
      x.a_tm1,
      x.r_t,
      x.d_t,
      x.out_t.values,
      x.alpha,
      x.alpha_target,
      self.bootstrap_action(backup, x.out_t, x.out_t_online, x.a_t),
    )

  def __repr__(self):
    return f"TanhQ(refine_gates={self.refine_gates})"
