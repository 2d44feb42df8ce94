"""IQN (Dabney et al., 2018): quantiles Z_tau(s, .) = Linear(A)(last(trunk(s) * relu(Linear(d)(
cos(pi i tau))))), d = trunk width; Q(s, .) = the mean over sampled quantiles."""

from __future__ import annotations

import haiku as hk
import jax
import jax.numpy as jnp

from rbve.agents import config_checks as C
from rbve.agents import losses
from rbve.agents.heads.base import Head, HeadInputs
from rbve.agents.modules import IQN_NUM_COSINES, NetworkOutput, cosine_embedding, make_torso


class Iqn(Head):
  name = "iqn"
  backups = ("sarsa", "max", "double_q")  # a bootstrapped backup: the quantile loss needs Z'(s', a')
  config_fields = {
    "iqn_num_online": C.positive_int,
    "iqn_num_target": C.positive_int,
    "iqn_num_policy": C.positive_int,
    "iqn_num_cosines": C.positive_int,
    "iqn_kappa": C.non_negative,
  }

  def __init__(
    self,
    num_online: int = 64,
    num_target: int = 64,
    num_policy: int = 32,
    num_cosines: int = IQN_NUM_COSINES,
    kappa: float = 1.0,
  ):
    self.num_online, self.num_target, self.num_policy = num_online, num_target, num_policy
    self.num_cosines, self.kappa = num_cosines, kappa

  @classmethod
  def from_config(cls, config):
    return cls(
      config.iqn_num_online, config.iqn_num_target, config.iqn_num_policy, config.iqn_num_cosines, config.iqn_kappa
    )

  def network_fn(self, num_actions, network, hidden_sizes):
    num_cosines = self.num_cosines

    def fn(observation, taus=None, head_weights=None):
      del head_weights
      if taus is None:
        raise ValueError("the 'iqn' network needs taus [B, N]")
      torso = make_torso(network, hidden_sizes)
      x = torso.trunk(observation)  # [B, d]
      phi = jax.nn.relu(hk.Linear(x.shape[-1], name="tau_embedding")(cosine_embedding(taus, num_cosines)))  # [B, N, d]
      h = torso.last(x[:, None, :] * phi)  # [B, N, hidden]
      return NetworkOutput(values=hk.Linear(num_actions, name="quantiles")(h), taus=taus)

    return fn

  def init_taus(self):
    return jnp.full((1, 1), 0.5, jnp.float32)

  def _inputs(self, keys, rows):
    return HeadInputs(
      taus=jax.random.uniform(keys[1], (rows, self.num_online)),
      taus_t=jax.random.uniform(keys[2], (rows, self.num_target)),
      taus_sel=jax.random.uniform(keys[3], (rows, self.num_policy)),
    )

  def policy_inputs(self, key):
    return HeadInputs(taus=jax.random.uniform(key, (1, self.num_policy)))

  def action_values(self, out, alpha=None, inputs=None):
    """Q(s, .) = mean over the sampled quantiles [B, A]."""
    del alpha, inputs
    return jnp.mean(out.values, axis=1)

  def td_loss(self, backup, x, config):
    """The quantile Huber loss against r + d Z'(s', a'), a' = a_t (SARSA) or the argmax of the
    backup's selector's mean quantiles."""
    del config
    dist_tm1 = jnp.take_along_axis(x.out.values, x.a_tm1[:, None, None], axis=-1)[..., 0]  # [B, N]
    dist_t = x.out_t.values  # [B, N', A]
    if backup.on_dataset:
      z = jnp.take_along_axis(dist_t, x.a_t[:, None, None], axis=-1)[..., 0]
      target = jax.lax.stop_gradient(x.r_t[:, None] + x.d_t[:, None] * z)
    else:
      selector = jnp.mean(backup.selector(x.out_t, x.out_t_online).values, axis=1)
      target = losses.quantile_double_q_target(x.r_t, x.d_t, dist_t, selector)
    return losses.quantile_huber_loss(dist_tm1, x.inputs.taus, target, self.kappa)

  def __repr__(self):
    return (
      f"Iqn(num_online={self.num_online}, num_target={self.num_target}, "
      f"num_policy={self.num_policy}, num_cosines={self.num_cosines}, kappa={self.kappa})"
    )
