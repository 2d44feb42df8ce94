"""Decoupled discretised Q for float actions (Seyde et al., 2023; docs/decisions/0100).

Each of the D action dimensions takes one of K values v[d, k] (rbve.datasets.action_bins: evenly
spaced over the action spec's bounds); the network gives Q_d(s, k) [B, D, K] and

    Q(s, a) = mean_d Q_d(s, a_d),     max_a Q(s, a) = mean_d max_k Q_d(s, k).

The data's float actions (and next actions) map to their nearest bin per dimension
(`dataset_actions`). An inner per-dimension head (the plain Q head, the tanh head when
reparametrised, the BC head for BC) is applied to the [B * D, K] rows of the per-dimension
"views", so every backup and term runs unchanged on them:

  TD       td(s, a) = mean_d td_d with td_d the inner head's error on dimension d's row (same r, d, G):
           since the backups are affine in the selected values this is r + d Q'(s', a') - Q(s, a) of
           the mean-decoupled Q, with a' the binned dataset next action (SARSA), the per-dimension
           argmax (max, double-Q: a'_d = argmax_k Q_d), or no bootstrap (MC);
  terms    ranking, CQL, BC: the [B, K] term on every dimension's row, averaged over B and D;
  alpha    eq. 6 on the pooled td, eq. 7 on alpha * mean_d Qhat_d(s, a_d).
The policy plays the bin values v[d, argmax_k Q_d(s, k)] (a float32 [D] vector); with probability
epsilon every dimension takes a uniformly random bin (one joint draw).
"""

from __future__ import annotations

import dataclasses

import haiku as hk
import jax
import jax.numpy as jnp
import numpy as np

from rbve.agents import config_checks as C
from rbve.agents.heads.base import Head
from rbve.agents.heads.bc import BehaviourCloningHead
from rbve.agents.heads.q import PlainQ
from rbve.agents.heads.tanh import TanhQ
from rbve.agents.modules import AgentNetworks, NetworkOutput, TanhHead, make_torso
from rbve.datasets import action_bins
from rbve.errors import ConfigError


def _rows(x):
  """[B, D, ...] -> [B * D, ...] (dimension-major within each row of the batch)."""
  return None if x is None else x.reshape((-1,) + tuple(x.shape[2:]))


def _repeat(x, d):
  """[B] -> [B * D]: each row's scalar once per dimension."""
  return None if x is None else jnp.repeat(x, d, axis=0)


def _view_out(out: NetworkOutput) -> NetworkOutput:
  return NetworkOutput(**{k: _rows(v) for k, v in out._asdict().items()})


class DecoupledQ(Head):
  """Q(s, a) = mean_d Q_d(s, a_d) over K bins per dimension (see the module docstring)."""

  name = "decoupled"
  action_dims = 1  # a dataset action is a float vector [D]
  reparametrizable = True
  config_fields = {"action_bins": C.at_least(2, "bins per action dimension")}

  def __init__(self, bins: int = 3, inner: Head | None = None):
    if int(bins) != bins or bins < 2:
      raise ConfigError(f"AgentConfig.action_bins: expected an integer >= 2, found {bins!r}")
    self.bins = int(bins)
    self.inner = inner if inner is not None else PlainQ()

  @classmethod
  def from_config(cls, config):
    inner = TanhQ(config.refine_gates) if config.reparametrized else PlainQ()
    return cls(config.action_bins, inner)

  # -- network -------------------------------------------------------------------------------------

  def network_fn(self, num_actions, network, hidden_sizes):
    """num_actions here is D: the network outputs [B, D, K]."""
    dims, bins, inner = int(num_actions), self.bins, self.inner

    def fn(observation, taus=None, head_weights=None):
      del taus, head_weights
      h = make_torso(network, hidden_sizes)(observation)
      if isinstance(inner, TanhQ):
        flat = TanhHead(dims * bins, inner.refine_gates)(h)
      else:
        flat = hk.Linear(dims * bins, name="logits" if not inner.has_values else "q")(h)
      flat = flat.reshape(flat.shape[:-1] + (dims, bins))
      return NetworkOutput(values=flat) if inner.has_values else NetworkOutput(logits=flat)

    return fn

  def make_networks(self, config, spec) -> AgentNetworks:
    minimum = tuple(getattr(spec, "action_minimum", ()) or ())
    maximum = tuple(getattr(spec, "action_maximum", ()) or ())
    if not minimum or len(minimum) != len(maximum):
      raise ConfigError(
        f"agent {config.name}: head {self.name!r} needs float actions with bounds "
        f"(EnvironmentSpec.action_minimum / action_maximum), found "
        f"{minimum!r} / {maximum!r}; build the spec from a control task or an "
        f"rlu_control dataset"
      )
    grid = np.asarray(action_bins.bin_values(minimum, maximum, self.bins), np.float32)  # [D, K]
    fn = self.network_fn(len(minimum), config.network, config.hidden_sizes)
    return AgentNetworks(
      transformed=hk.without_apply_rng(hk.transform(fn)),
      head=self,
      num_actions=int(spec.num_actions),
      observation_shape=tuple(int(d) for d in spec.observation_shape),
      observation_dtype=np.dtype(spec.observation_dtype),
      num_heads=1,
      action_grid=grid,
    )

  # -- data and views ------------------------------------------------------------------------------

  def dataset_actions(self, networks, action):
    """The nearest bin per dimension, int32 [B, D], of float actions [B, D]."""
    return action_bins.nearest_bins(action, jnp.asarray(networks.action_grid), jnp)

  def term_view(self, ctx):
    """The terms' context on per-dimension rows: q [B * D, K], a_tm1 / a_t [B * D], r_t, d_t, g
    repeated per dimension, out viewed; the context before the view is ctx.unviewed."""
    d = ctx.a_tm1.shape[-1]
    return dataclasses.replace(
      ctx,
      q=_rows(ctx.q),
      a_tm1=_rows(ctx.a_tm1),
      a_t=_rows(ctx.a_t),
      r_t=_repeat(ctx.r_t, d),
      d_t=_repeat(ctx.d_t, d),
      g=_repeat(ctx.g, d),
      out=_view_out(ctx.out),
      unviewed=ctx,
    )

  # -- values --------------------------------------------------------------------------------------

  def action_values(self, out, alpha=None, inputs=None):
    """Q_d(s, .) [B, D, K] (the inner head's map on every dimension)."""
    return self.inner.action_values(out, alpha, inputs)

  def diagnostics(self, out):
    """The inner head's diagnostics on every dimension's values."""
    return self.inner.diagnostics(out)

  def q_of_action(self, values, a):
    """mean_d values[b, d, a[b, d]]: [B, D, K], [B, D] -> [B]."""
    picked = jnp.take_along_axis(values, a[..., None], axis=-1)[..., 0]
    return jnp.mean(picked, axis=-1)

  def bootstrap_action(self, backup, out_t, out_t_online, a_t):
    """The inner tanh head's a' on the per-dimension rows (or None: the max over bins)."""
    return self.inner.bootstrap_action(
      backup,
      _view_out(out_t),
      None if out_t_online is None else _view_out(out_t_online),
      None if a_t is None else _rows(a_t),
    )

  def td_error(self, backup, x):
    """td = mean_d td_d: the inner head's error on each dimension's row, [B]."""
    d = x.a_tm1.shape[-1]
    view = lambda o: None if o is None else _view_out(o)  # noqa: E731
    rows = x._replace(
      out=view(x.out),
      out_t=view(x.out_t),
      out_t_online=view(x.out_t_online),
      a_tm1=_rows(x.a_tm1),
      r_t=_repeat(x.r_t, d),
      d_t=_repeat(x.d_t, d),
      a_t=_rows(x.a_t),
      g=_repeat(x.g, d),
    )
    return jnp.mean(self.inner.td_error(backup, rows).reshape((-1, d)), axis=-1)

  # -- acting --------------------------------------------------------------------------------------

  def make_policy(self, networks, config, epsilon: float):
    """policy(params, key, observation) -> (action float32 [D] of bin values, q = mean_d
    Q_d(s, a_d)): greedy per dimension with probability 1 - epsilon, else a uniform bin in every
    dimension."""
    del config
    grid = jnp.asarray(networks.action_grid)
    dims, bins = grid.shape

    def policy(policy_params, key, observation):
      k_explore, k_action = jax.random.split(key)
      obs = jnp.asarray(observation)[None]
      out = networks.apply(policy_params.params, obs)
      q = self.action_values(out, jnp.exp(policy_params.log_alpha))[0]  # [D, K]
      greedy = jnp.argmax(q, axis=-1).astype(jnp.int32)
      explore = jax.random.uniform(k_explore) < epsilon
      random_bins = jax.random.randint(k_action, (dims,), 0, bins, dtype=jnp.int32)
      index = jnp.where(explore, random_bins, greedy)
      action = action_bins.bin_actions(index, grid, jnp)
      return action, self.q_of_action(q[None], index[None])[0]

    return policy

  def __repr__(self):
    return f"{type(self).__name__}(bins={self.bins}, inner={self.inner!r})"


class DecoupledBC(DecoupledQ):
  """Behaviour cloning per dimension: logits [B, D, K], the mean over dimensions of each
  dimension's cross-entropy on the binned dataset action; the policy plays the argmax bins."""

  name = "decoupled_bc"
  has_values = False
  reparametrizable = False

  @classmethod
  def from_config(cls, config):
    return cls(config.action_bins, BehaviourCloningHead())
