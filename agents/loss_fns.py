"""Loss objects: a head, a backup and weighted terms composed into one loss for the Learner.

Every loss object has Acme's shape

  loss(networks, online: LossParams, target: LossParams, batch, key) -> (scalar loss, metrics)

with LossParams = (network params, log_alpha), and says which batches it takes (`check_batches`).
TransitionLoss also takes `weights={coef field: value}` (traced scalars replacing the weights of
the terms whose `coef` is that AgentConfig field: a grid of coefficients as one vmapped program).

TransitionLoss (rbve.types.Transitions [B2, ...]; algorithm 1 of appendix E):
  L = mean_{B1} td_loss(td)                 the head's TD loss for the backup, over rows with a target
      + sum_terms weight * term             ranking (eq. 5), CQL, BC, then alpha TD (eq. 6, all B2
                                            rows) and alpha_reg_coef * C(alpha) (eq. 7), then extras
Each part sees the other's parameters through stop_gradient, so one gradient of the sum gives
algorithm 1's two gradients (theta on the first B1 rows, rho = log alpha on all B2).

SequenceLoss (rbve.datasets.sequences.Sequences [B, T, ...]): unrolls the recurrent network over the
batch (online and, where the backup bootstraps, target params) and calls
rbve.agents.sequence_losses.sequence_loss.

Actor-critic losses (Td3BcLoss, CrrLoss; float actions, rbve.agents.actor_critic_losses) name
parameter groups (`param_groups`: the critic, then the actor every policy_update_period updates):
the Learner steps each group in order with its own optimiser on the gradient of
`loss(..., group=name)` in that group's parameters, at the parameters as updated so far (the actor's
gradient sees the critic after this update's step, as TD3 and CRR do); group=None gives the sum.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from rbve.agents import actor_critic_losses as ac_losses
from rbve.agents import backups as backups_lib
from rbve.agents import losses, sequence_losses
from rbve.agents import terms as terms_lib
from rbve.agents.modules import TdInput
from rbve.agents.recurrent_networks import unroll_sequences
from rbve.agents.terms.alpha import weighted_mean
from rbve.errors import ConfigError


class LossParams(NamedTuple):
  """What a loss differentiates (online) or reads (target): network params and log alpha."""

  params: Any
  log_alpha: jax.Array


class TransitionLoss:
  """The loss of a feed-forward agent on Transitions (see the module docstring)."""

  def __init__(self, config, head, backup=None, terms: Optional[tuple] = None):
    self.config = config
    self.head = head
    self.backup = backup if backup is not None else backups_lib.get(config.backup)
    self.terms = tuple(terms) if terms is not None else terms_lib.from_config(config)

  @property
  def trains_alpha(self) -> bool:
    """Whether log alpha has a gradient (reparametrised agents: a second optimiser steps it)."""
    return bool(self.config.reparametrized)

  @property
  def term_names(self) -> tuple[str, ...]:
    """The metric keys of the loss and its terms (checked for non-finite values)."""
    return ("loss", "td_loss") + tuple(t.name for t in self.terms)

  def check_networks(self, networks) -> None:
    if type(getattr(networks, "head", None)) is not type(self.head):
      raise ConfigError(
        f"agent {self.config.name} needs a {self.head.name!r} head, the networks "
        f"have {getattr(networks.head, 'name', networks.head)!r}; build them with "
        f"AgentBuilder(config).make_networks"
      )

  def check_batches(self, batches, seeds: bool, rows: int) -> None:
    _check_transition_batches(self.config, self.head, batches, seeds, rows)

  @property
  def coefficients(self) -> tuple[str, ...]:
    """The AgentConfig fields the terms' weights come from (what `weights=` may replace)."""
    return tuple(t.coef for t in self.terms if t.coef and t.weight is not None)

  def __call__(self, networks, online: LossParams, target: LossParams, batch, key, weights=None):
    total, metrics, _ = self.compose(networks, online, target, batch, key, weights)
    return total, metrics

  def parts(self, networks, online: LossParams, target: LossParams, batch, key, weights=None) -> dict:
    """The weighted parts of the theta loss {td_loss: ..., <term name>: weight x term} (the scale
    terms of reparametrised agents, which train alpha alone, left out): what the learner's
    gradient diagnostics differentiate one by one."""
    return self.compose(networks, online, target, batch, key, weights)[2]

  def compose(self, networks, online: LossParams, target: LossParams, batch, key, weights=None):
    """(loss, metrics, theta parts): the loss of __call__, its metrics and `parts`.

    Diagnostics among the metrics, beside the terms: <part>_share = |part| / sum |parts| over the
    theta parts (td_loss and the terms, weighted); behaviour_value_error = mean Q(s, a) - G^B(s)
    and behaviour_td_error = sqrt(mean (r + d Q'(s', a') - Q(s, a))^2) with a' the dataset's next
    action and Q' the target network (rows with a valid next action), the fit of the behaviour
    value whatever the backup; the head's own (rbve.agents.heads.base.Head.diagnostics)."""
    cfg, head, backup = self.config, self.head, self.backup
    b1 = cfg.batch_size
    inputs = head.sample_inputs(key, b1)

    a_tm1 = head.dataset_actions(networks, batch.action)
    a_t = head.dataset_actions(networks, batch.next_action)
    has_target = backup.has_target(batch)  # [B2] or None
    r_t = batch.reward.astype(jnp.float32)
    d_t = batch.discount.astype(jnp.float32)
    g = batch.return_to_go.astype(jnp.float32)
    rows = slice(0, b1)
    sg = jax.lax.stop_gradient
    alpha_fixed = jnp.exp(sg(online.log_alpha))
    alpha_target = jnp.exp(target.log_alpha)

    obs1 = jax.tree.map(lambda x: x[rows], batch.observation)
    next_obs = batch.next_observation

    out = networks.apply(online.params, obs1, inputs.taus, inputs.head_weights)
    q1 = head.action_values(out, alpha_fixed, inputs)  # [B1, A]
    metrics = {}

    # TD term on the first B1 rows. Next-state passes (no gradient) cover all rows the update
    # uses: B2 for reparametrised agents, whose alpha terms reuse them.
    out_t_all = out_t_online_all = None
    if backup.bootstraps:
      out_t_all = networks.apply(target.params, next_obs, inputs.taus_t, inputs.head_weights)
      if backup.online_next:
        out_t_online_all = networks.apply(sg(online.params), next_obs, inputs.taus_sel, inputs.head_weights)
    if not backup.has_td:
      td_term = jnp.zeros((), jnp.float32)
    else:
      first = lambda o: None if o is None else jax.tree.map(lambda x: x[rows], o)  # noqa: E731
      x = TdInput(
        out=out,
        out_t=first(out_t_all),
        out_t_online=first(out_t_online_all),
        a_tm1=a_tm1[rows],
        r_t=r_t[rows],
        d_t=d_t[rows],
        a_t=a_t[rows],
        g=g[rows],
        alpha=alpha_fixed,
        alpha_target=alpha_target,
        inputs=inputs,
      )
      td_term = weighted_mean(head.td_loss(backup, x, cfg), None if has_target is None else has_target[rows])
    metrics["td_loss"] = td_term
    total = td_term
    ctx = terms_lib.LossContext(
      config=cfg,
      networks=networks,
      head=head,
      backup=backup,
      online=online,
      target=target,
      batch=batch,
      inputs=inputs,
      out=out,
      q=q1,
      a_tm1=a_tm1[rows],
      r_t=r_t[rows],
      d_t=d_t[rows],
      a_t=a_t[rows],
      g=g[rows],
      out_t=out_t_all,
      out_t_online=out_t_online_all,
      has_target=has_target,
      alpha=alpha_fixed,
    )
    ctx = head.term_view(ctx)
    parts = {"td_loss": td_term} if backup.has_td else {}
    for term in self.terms:
      value = term(ctx)
      metrics[term.name] = value
      weight = term.weight if weights is None else weights.get(term.coef, term.weight)
      weighted = value if weight is None else weight * value
      total = total + weighted
      if not term.scale_only:
        parts[term.name] = weighted
    metrics["loss"] = total

    if head.has_values:
      q_sg = sg(ctx.q)
      metrics["q_mean"] = jnp.mean(q_sg)
      metrics["q_max"] = jnp.max(q_sg)
      metrics["action_gap"] = jnp.mean(losses.action_gap(q_sg))
      metrics["ranking_violations"] = jnp.mean(losses.ranking_violations(q_sg, ctx.a_tm1, cfg.ranking_margin))
      metrics.update(
        self._behaviour_diagnostics(sg(q1), out_t_all, alpha_target, inputs, a_tm1, a_t, r_t, d_t, g, batch)
      )
    metrics["alpha"] = jnp.exp(sg(online.log_alpha))
    if len(parts) > 1:
      magnitude = {n: jnp.abs(sg(v)) for n, v in parts.items()}
      norm = jnp.maximum(sum(magnitude.values()), jnp.finfo(jnp.float32).tiny)
      metrics.update({f"{n}_share": m / norm for n, m in magnitude.items()})
    metrics.update(ctx.diagnostics)
    metrics.update(head.diagnostics(jax.tree.map(sg, out)))
    return total, metrics, parts

  def _behaviour_diagnostics(self, q, out_t_all, alpha_target, inputs, a_tm1, a_t, r_t, d_t, g, batch) -> dict:
    """behaviour_value_error and behaviour_td_error (compose's docstring) on the first B1 rows."""
    head, b1 = self.head, self.config.batch_size
    q_a = head.q_of_action(q, a_tm1[:b1])
    out = {"behaviour_value_error": jnp.mean(q_a - g[:b1])}
    if out_t_all is not None:
      sg = jax.lax.stop_gradient
      q_t = head.action_values(jax.tree.map(lambda x: sg(x[:b1]), out_t_all), sg(alpha_target), inputs)
      target = r_t[:b1] + d_t[:b1] * head.q_of_action(q_t, a_t[:b1])
      valid = getattr(batch, "next_action_valid", None)
      w = None if valid is None else valid[:b1].astype(jnp.float32)
      out["behaviour_td_error"] = jnp.sqrt(weighted_mean(jnp.square(target - q_a), w))
    return out


def _check_transition_batches(config, head, batches, seeds: bool, rows: int) -> None:
  """ConfigError unless batches.action is [K, rows] ([S, K, rows] with seeds), [..., D] for float actions."""
  shape = np.shape(batches.action)
  extra = int(head.action_dims)  # float action vectors: one more trailing dimension
  rank = (3 if seeds else 2) + extra
  if len(shape) != rank or shape[rank - 1 - extra] != rows:
    lead = "[S, K, B]" if seeds else "[K, B]"
    raise ConfigError(
      f"agent {config.name}: batches.action must have shape {lead} with "
      f"B = sample_batch_size = {rows}, found {tuple(shape)}"
      + (
        " (reparametrised agents need alpha_batch_multiplier x batch_size rows; theta uses the first batch_size)"
        if config.reparametrized
        else ""
      )
    )


class SequenceLoss:
  """The loss of a recurrent agent on Sequences [B, T] (see the module docstring).

  value_rescaling (R2D2's h) and burn_in (steps unrolled with the state's gradient stopped) come
  from the config.
  """

  trains_alpha = False
  coefficients = ()

  def __init__(self, config, *, has_values: bool = True, recurrent_ready: bool = True):
    """has_values / recurrent_ready: what the config's output head says of itself (RecurrentCore passes
    them: BC's outputs are logits; only the plain Q head and BC unroll over sequences)."""
    self.config = config
    self.loss_config = sequence_losses.from_agent_config(
      config, config.value_rescaling, recurrent_ready=recurrent_ready, has_values=has_values
    )
    self.backup = backups_lib.get(config.backup)
    self.burn_in = int(config.burn_in)

  @property
  def term_names(self) -> tuple[str, ...]:
    return ("loss", "td_loss", "ranking_loss", "cql_loss", "bc_loss")

  def check_networks(self, networks) -> None:
    if not hasattr(networks, "unroll"):
      raise ConfigError(
        f"agent {self.config.name}: a sequence loss needs recurrent networks "
        f"(rbve.agents.recurrent_networks.RecurrentNetworks), found "
        f"{type(networks).__name__}"
      )

  def check_batches(self, batches, seeds: bool, rows: int) -> None:
    shape = np.shape(batches.action)
    rank = 4 if seeds else 3
    if len(shape) != rank or shape[-2] != rows:
      lead = "[S, K, B, T]" if seeds else "[K, B, T]"
      raise ConfigError(
        f"agent {self.config.name}: sequence batches.action must have shape "
        f"{lead} with B = {rows}, found {tuple(shape)}"
      )

  def __call__(self, networks, online: LossParams, target: LossParams, batch, key):
    del key
    b1 = self.config.batch_size
    batch = jax.tree.map(lambda x: x[:b1], batch)
    q_online, _ = unroll_sequences(networks, online.params, batch, burn_in=self.burn_in)
    if not self.backup.bootstraps:  # MC and BC read no target network
      q_target = jax.lax.stop_gradient(q_online)
    else:
      q_target, _ = unroll_sequences(networks, target.params, batch, burn_in=self.burn_in)
    loss, metrics = sequence_losses.sequence_loss(q_online, q_target, batch, self.loss_config)
    metrics["alpha"] = jnp.exp(jax.lax.stop_gradient(online.log_alpha))
    return loss, metrics


# ------------------------------------------------------------------------------------------------
# Actor-critic losses (float actions).


class ParamGroup(NamedTuple):
  """A part of the parameters (a key of the params dict) with its own optimiser: Adam at
  `learning_rate`, stepped on the updates whose number (counted from 1) is a multiple of `period`."""

  name: str
  learning_rate: float
  period: int = 1


class ActorCriticLoss:
  """The shared part of the actor-critic losses: parameter groups 'critic' (every update) and
  'actor' (every policy_update_period updates); `critic_loss` and `actor_loss` are the subclass's.

  loss(networks, online, target, batch, key, group=None) -> (loss, metrics): group 'critic' or
  'actor' gives that group's loss, None their sum. Rows: the first batch_size of the batch. The key
  is split in two, jax.random.split(key) -> (the critic's key, the actor's key): the critic's draws
  the target policy's noise, the actor's the samples a_j.
  """

  trains_alpha = False
  coefficients = ()
  term_names = ("loss", "critic_loss", "actor_loss")

  def __init__(self, config, head):
    self.config = config
    self.head = head
    self.backup = backups_lib.get(config.backup)

  @property
  def param_groups(self) -> tuple[ParamGroup, ...]:
    lr = self.config.learning_rate
    return (ParamGroup("critic", lr), ParamGroup("actor", lr, int(self.config.policy_update_period)))

  def check_networks(self, networks) -> None:
    if type(getattr(networks, "head", None)) is not type(self.head):
      raise ConfigError(
        f"agent {self.config.name} needs a {self.head.name!r} head, the networks "
        f"have {getattr(getattr(networks, 'head', None), 'name', None)!r}; build them with "
        f"AgentBuilder(config).make_networks"
      )

  def check_batches(self, batches, seeds: bool, rows: int) -> None:
    _check_transition_batches(self.config, self.head, batches, seeds, rows)

  def critic_loss(self, networks, params, target_params, batch, key):
    raise NotImplementedError

  def actor_loss(self, networks, params, target_params, batch, key):
    raise NotImplementedError

  def __call__(self, networks, online: LossParams, target: LossParams, batch, key, group: Optional[str] = None):
    if group not in (None, "critic", "actor"):
      raise ConfigError(f"agent {self.config.name}: no parameter group {group!r} (groups: critic, actor)")
    b1 = self.config.batch_size
    batch = jax.tree.map(lambda x: x[:b1], batch)
    k_critic, k_actor = jax.random.split(key)
    total, metrics = jnp.zeros((), jnp.float32), {}
    if group in (None, "critic"):
      value, m = self.critic_loss(networks, online.params, target.params, batch, k_critic)
      metrics.update(m, critic_loss=value)
      total = total + value
    if group in (None, "actor"):
      value, m = self.actor_loss(networks, online.params, target.params, batch, k_actor)
      metrics.update(m, actor_loss=value)
      total = total + value
    if group is None:
      metrics["loss"] = total
    return total, metrics


def _float_fields(batch):
  """(observation, action [B, D], reward, discount, next observation) of a float-action batch."""
  f32 = jnp.float32
  return (
    batch.observation,
    batch.action.astype(f32),
    batch.reward.astype(f32),
    batch.discount.astype(f32),
    batch.next_observation,
  )


def _repeat_rows(x, m: int):
  """[B, ...] -> [B * m, ...]: each row m times in a row (matching a [B, m, ...] reshape)."""
  return jnp.repeat(x, m, axis=0)


class Td3BcLoss(ActorCriticLoss):
  """TD3+BC (Fujimoto & Gu, 2021) on twin critics Q_1, Q_2 and a deterministic actor mu:

  critic  sum_k mean_B td_loss(td_k),  td_k = sg(r + d min_j Q'_j(s', a')) - Q_k(s, a),
          a' = clip(mu'(s') + clip(sigma h n, -c h, c h), lo, hi)     (target policy smoothing)
  actor   -lambda mean_B Q_1(s, mu(s)) + mean_{B,D} (mu(s) - a)^2,  lambda = alpha / sg(mean_B |Q_1|)
  """

  def critic_loss(self, networks, params, target_params, batch, key):
    cfg = self.config
    obs, a, r, d, next_obs = _float_fields(batch)
    mu_t = networks.act(target_params, next_obs).mean
    noise = jax.random.normal(key, mu_t.shape, jnp.float32)
    a_t = ac_losses.smoothed_target_actions(
      mu_t, noise, networks.action_minimum, networks.action_maximum, cfg.td3_policy_noise, cfg.td3_noise_clip
    )
    q_t = networks.q(target_params, next_obs, a_t)  # [B, 2]
    q = networks.q(params, obs, a)  # [B, 2]
    td = ac_losses.clipped_double_q_td_error(q, r, d, q_t)
    loss = sum(jnp.mean(losses.td_loss(td[:, k], cfg.td_loss, cfg.huber_delta)) for k in range(td.shape[-1]))
    q1 = jax.lax.stop_gradient(q[:, 0])
    return loss, {"q_mean": jnp.mean(q1), "q_max": jnp.max(q1)}

  def actor_loss(self, networks, params, target_params, batch, key):
    del target_params, key
    obs, a, _, _, _ = _float_fields(batch)
    pi = networks.act(params, obs).mean
    q_pi = networks.q(params, obs, pi)[:, 0]
    loss, lmbda = ac_losses.td3_bc_actor_loss(q_pi, pi, a, self.config.td3_alpha)
    return loss, {"bc_mse": jnp.mean(jnp.square(jax.lax.stop_gradient(pi) - a)), "lambda": lmbda}


class CrrLoss(ActorCriticLoss):
  """CRR (Wang et al., 2020) on a critic Q and a Gaussian policy pi = N(mean(s), std(s)^2):

  critic  mean_w td_loss(td),  td = sg(r + d mean_j Q'(s', a'_j)) - Q(s, a),  a'_j ~ pi'(.|s')
          clipped to the bounds, j = 1..m (backup 'policy'), or a'_1 = the dataset's next action
          (backup 'sarsa', rows without a valid next action left out)
  actor   mean_B -f(A(s, a)) log pi(a|s),  A(s, a) = Q(s, a) - mean_j Q(s, a_j),  a_j ~ pi(.|s)
          clipped, f = min(exp(A / beta), max_weight) ('exp') or 1[A > 0] ('binary')
  """

  def _samples(self, networks, out, key, m: int):
    """a_j = clip(mean + std n_j, lo, hi), [B * m, D] (row b's m samples in a row), no gradient."""
    sg = jax.lax.stop_gradient
    mean, std = sg(out.mean), sg(out.std)
    b, d = mean.shape
    noise = jax.random.normal(key, (b, m, d), jnp.float32)
    a = jnp.clip(
      mean[:, None] + std[:, None] * noise,
      jnp.asarray(networks.action_minimum, jnp.float32),
      jnp.asarray(networks.action_maximum, jnp.float32),
    )
    return a.reshape(b * m, d)

  def _q_samples(self, networks, params, obs, a_samples, m: int):
    """Q(s, a_j) [B, m] for the samples of _samples."""
    rep = jax.tree.map(lambda x: _repeat_rows(x, m), obs)
    return networks.q(params, rep, a_samples)[:, 0].reshape(-1, m)

  def critic_loss(self, networks, params, target_params, batch, key):
    cfg = self.config
    obs, a, r, d, next_obs = _float_fields(batch)
    if self.backup.on_dataset:
      q_t = networks.q(target_params, next_obs, batch.next_action.astype(jnp.float32))  # [B, 1]
    else:
      m = int(cfg.crr_samples)
      a_t = self._samples(networks, networks.act(target_params, next_obs), key, m)
      q_t = self._q_samples(networks, target_params, next_obs, a_t, m)
    q = networks.q(params, obs, a)[:, 0]
    td = ac_losses.expected_td_error(q, r, d, q_t)
    loss = weighted_mean(losses.td_loss(td, cfg.td_loss, cfg.huber_delta), self.backup.has_target(batch))
    q_sg = jax.lax.stop_gradient(q)
    return loss, {"q_mean": jnp.mean(q_sg), "q_max": jnp.max(q_sg)}

  def actor_loss(self, networks, params, target_params, batch, key):
    del target_params
    cfg = self.config
    obs, a, _, _, _ = _float_fields(batch)
    m = int(cfg.crr_samples)
    out = networks.act(params, obs)
    q = networks.q(params, obs, a)[:, 0]
    q_samples = self._q_samples(networks, params, obs, self._samples(networks, out, key, m), m)
    advantage = ac_losses.crr_advantage(q, q_samples)
    weights = ac_losses.crr_weights(advantage, cfg.crr_weight, cfg.crr_beta, cfg.crr_max_weight)
    log_prob = ac_losses.gaussian_log_prob(a, out.mean, out.std)
    loss = jnp.mean(ac_losses.crr_policy_loss(log_prob, weights))
    sg = jax.lax.stop_gradient
    return loss, {
      "advantage_mean": jnp.mean(sg(advantage)),
      "weight_mean": jnp.mean(weights),
      "log_prob_mean": jnp.mean(sg(log_prob)),
    }
