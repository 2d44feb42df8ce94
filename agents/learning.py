"""The one generic offline learner: agents differ only in the loss the config composes.

One update (algorithm 1 of appendix E, which reduces to plain SGD for non-reparametrised agents):

  sample a minibatch of B2 = 4 B1 transitions (B1 for non-reparametrised agents);
  theta   <- Adam_eta1(grad_theta L_theta) on the first B1 rows, alpha = exp(rho) held constant:
    L_theta = mean td_loss(td) + ranking_coef mean C_rank (eq. 5) + cql_coef mean C_cql
              + bc_coef mean CE_bc
  rho     <- Adam_eta2(grad_rho L_alpha) on all B2 rows, Qhat held constant (reparametrised only):
    L_alpha = mean td_loss(td(alpha)) (eq. 6)
              + alpha_reg_coef mean relu(alpha Qhat(s, a) - G^B)^2 (eq. 7)
    eta2 = eta1 * alpha_lr_factor * sqrt(B1 / B2)            (alpha_factor_mode='step_size')
  step += 1; every target_update_period steps: theta' <- theta, rho' <- rho.

Both gradients are taken at the same (theta, rho), as algorithm 1 computes one loss and then takes
the two steps. K = updates_per_call such updates run in one jit-compiled call (lax.scan, sampling
from the device store inside the scan); metrics are averaged over the K updates, and the host checks
them after every call (a non-finite loss term raises NonFiniteLossError naming agent, step and
term).
Several seeds run as one compiled program: `init_seeds` / `update_seeds` vmap over the state.

The batch's `discount` already holds gamma^n times the dataset discount (rbve.datasets.Transitions),
so the learner never multiplies by config.discount.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from rbve.agents import losses
from rbve.agents.config import AgentConfig
from rbve.agents.networks import AgentNetworks, NetworkOutput
from rbve.types import Transitions
from rbve.errors import ConfigError, NonFiniteLossError

# Loss terms checked for finiteness (those the agent uses appear in its metrics).
LOSS_TERMS = ('loss', 'td_loss', 'ranking_loss', 'cql_loss', 'bc_loss', 'alpha_loss',
              'alpha_reg_loss')


class LearnerState(NamedTuple):
  """Everything an update reads and writes (a pytree: checkpoint it whole)."""

  params: Any
  target_params: Any
  opt_state: Any
  log_alpha: jax.Array  # rho, alpha = exp(rho); stays 0 (alpha = 1) when not reparametrised
  target_log_alpha: jax.Array
  alpha_opt_state: Any
  step: jax.Array  # int32 number of updates done
  rng: jax.Array


class PolicyParams(NamedTuple):
  """What the policy consumes: network params and log alpha (Q = exp(log_alpha) Qhat for 'tanh')."""

  params: Any
  log_alpha: jax.Array


def default_updates_per_call(network: str, backend: Optional[str] = None) -> int:
  """K when config.updates_per_call is None.

  MLP: 1000 (benchmarks/learner_benchmark.py; dispatch amortised, see BUILD_NOTES.md section 4). Nature-DQN
  torso: 1 on CPU (a conv backward pass inside lax.scan ran 6-10x slower on XLA:CPU), 100 elsewhere.
  """
  backend = backend or jax.default_backend()
  if network == 'nature_dqn':
    return 1 if backend == 'cpu' else 100
  return 1000


def _weighted_mean(x: jax.Array, weights: Optional[jax.Array]) -> jax.Array:
  """mean(x), or sum(w x) / max(sum(w), 1) over the rows that have a target (w in {0, 1})."""
  if weights is None:
    return jnp.mean(x)
  return jnp.sum(weights * x) / jnp.maximum(jnp.sum(weights), 1.0)


def _select(x: jax.Array, a: jax.Array) -> jax.Array:
  return losses.select(x, a)


class Learner:
  """The generic learner for every agent of rbve.agents.config.

  Public API:
    init(key) -> LearnerState
    update(state, store) -> (state, metrics: dict[str, float])        K updates, store.sample inside
    update_batches(state, batches) -> (state, metrics)           batches: Transitions [K, B, ...]
    init_seeds(keys [S]) -> LearnerState with a leading seed axis
    update_seeds(states, store, *, stacked_store=False)
        -> (states, metrics: dict[str, np.ndarray [S]])
    stack_stores(stores) -> one store with a leading seed axis (for stacked_store=True)
    update_seeds_batches(states, batches [S, K, B, ...]) -> (states, metrics [S])
    policy_params(state) -> PolicyParams
    updates_per_call (K), batch_size (B1), sample_batch_size (rows per update: B2 if reparametrised)
  `store` is anything with a jit-safe `.sample(key, batch_size) -> Transitions` that is a pytree
  (rbve.datasets.DeviceStore). Batches given to update_batches need `sample_batch_size` rows.
  """

  def __init__(self, networks: AgentNetworks, config: AgentConfig, *,
               updates_per_call: Optional[int] = None):
    self._networks = networks
    self._config = config
    if config.network_head != networks.head:
      raise ConfigError(f'agent {config.name} needs a {config.network_head!r} head, the networks '
                        f'have {networks.head!r}; build them with '
                        f'AgentBuilder(config).make_networks')
    k = updates_per_call or config.updates_per_call or default_updates_per_call(config.network)
    if k < 1:
      raise ConfigError(f'updates_per_call must be >= 1, found {k}')
    self._k = int(k)
    self._optimizer = self._make_optimizer(config.learning_rate)
    b1, b2 = config.batch_size, config.alpha_batch_size
    alpha_lr = config.learning_rate * config.alpha_lr_factor
    self._alpha_grad_scale = 1.0
    if config.alpha_factor_mode == 'step_size':
      alpha_lr *= math.sqrt(b1 / b2)
    else:
      self._alpha_grad_scale = math.sqrt(b1 / b2)
    self._alpha_optimizer = optax.adam(alpha_lr, eps=config.adam_eps)

    self._update_jit = jax.jit(self._update_many)
    self._update_batches_jit = jax.jit(self._update_batches_many)
    self._update_seeds_jit = jax.jit(jax.vmap(self._update_many, in_axes=(0, None)))
    self._update_seeds_stacked_jit = jax.jit(jax.vmap(self._update_many, in_axes=(0, 0)))
    self._update_seeds_batches_jit = jax.jit(jax.vmap(self._update_batches_many))
    self._init_jit = jax.jit(self.init_pure)
    self._init_seeds_jit = jax.jit(jax.vmap(self.init_pure))

  def _make_optimizer(self, learning_rate: float) -> optax.GradientTransformation:
    adam = optax.adam(learning_rate, eps=self._config.adam_eps)
    if self._config.max_grad_norm is None:
      return adam
    return optax.chain(optax.clip_by_global_norm(self._config.max_grad_norm), adam)

  # -- properties ---------------------------------------------------------------------------------

  @property
  def config(self) -> AgentConfig:
    return self._config

  @property
  def networks(self) -> AgentNetworks:
    return self._networks

  @property
  def updates_per_call(self) -> int:
    return self._k

  @property
  def batch_size(self) -> int:
    return self._config.batch_size

  @property
  def sample_batch_size(self) -> int:
    return self._config.sample_batch_size

  # -- state --------------------------------------------------------------------------------------

  def init_pure(self, key: jax.Array) -> LearnerState:
    """Pure init: params from `key`, target = params, alpha = 1 (rho = 0), step 0."""
    k_params, k_rng = jax.random.split(key)
    params = self._networks.init(k_params)
    log_alpha = jnp.zeros((), jnp.float32)
    return LearnerState(
        params=params, target_params=params, opt_state=self._optimizer.init(params),
        log_alpha=log_alpha, target_log_alpha=log_alpha,
        alpha_opt_state=self._alpha_optimizer.init(log_alpha),
        step=jnp.zeros((), jnp.int32), rng=k_rng)

  def init(self, key: jax.Array) -> LearnerState:
    return self._init_jit(key)

  def init_seeds(self, keys: jax.Array) -> LearnerState:
    """States for S seeds at once (a leading seed axis on every leaf); keys [S] (or [S, 2] raw)."""
    return self._init_seeds_jit(keys)

  def policy_params(self, state: LearnerState) -> PolicyParams:
    return PolicyParams(params=state.params, log_alpha=state.log_alpha)

  # -- the loss -----------------------------------------------------------------------------------

  def _action_values(self, out: NetworkOutput, alpha: jax.Array,
                     rem_weights: Optional[jax.Array]) -> jax.Array:
    """Q(s, .) [B, A] the regularisers and metrics see (alpha Qhat, REM mixture, IQN mean)."""
    head = self._networks.head
    if head == 'tanh':
      return alpha * out.values
    if head == 'rem':  # the network mixed its heads with rem_weights (values [B, A])
      return out.values if out.values.ndim == 2 else losses.rem_mixture(out.values, rem_weights)
    if head == 'iqn':
      return jnp.mean(out.values, axis=1)
    if head == 'bc':
      return out.logits
    return out.values

  def _loss(self, params, log_alpha, target_params, target_log_alpha, batch: Transitions,
            key: jax.Array):
    """L_theta(theta; rho fixed) + L_alpha(rho; theta fixed) and the metrics of this update.

    Each part sees the other's parameters through stop_gradient, so one gradient of the sum gives
    algorithm 1's two gradients exactly.
    """
    cfg = self._config
    net = self._networks
    head = net.head
    b1 = cfg.batch_size
    k_rem, k_tau, k_tau_t, k_tau_sel = jax.random.split(key, 4)

    a_tm1 = batch.action.astype(jnp.int32)
    a_t = batch.next_action.astype(jnp.int32)
    has_target = self._has_target(batch)  # [B2] or None
    r_t = batch.reward.astype(jnp.float32)
    d_t = batch.discount.astype(jnp.float32)
    g = batch.return_to_go.astype(jnp.float32)
    rows = slice(0, b1)
    sg = jax.lax.stop_gradient
    alpha_fixed = jnp.exp(sg(log_alpha))
    alpha_target = jnp.exp(target_log_alpha)
    rem_w = (losses.random_convex_weights(k_rem, net.num_heads) if head == 'rem' else None)

    obs1 = jax.tree.map(lambda x: x[rows], batch.observation)
    next_obs = batch.next_observation
    needs_bootstrap = cfg.backup in ('sarsa', 'max', 'double_q')
    needs_online_next = cfg.backup == 'double_q'

    taus = taus_t = taus_sel = None
    if head == 'iqn':
      taus = jax.random.uniform(k_tau, (b1, cfg.iqn_num_online))
      taus_t = jax.random.uniform(k_tau_t, (b1, cfg.iqn_num_target))
      taus_sel = jax.random.uniform(k_tau_sel, (b1, cfg.iqn_num_policy))

    out = net.apply(params, obs1, taus, rem_w)
    q1 = self._action_values(out, alpha_fixed, rem_w)  # [B1, A]
    terms = {}
    metrics = {}

    # ---- TD term on the first B1 rows. Next-state passes (no gradient) cover all rows the update
    # uses: B2 for reparametrised agents, whose alpha stage reuses them.
    out_t_all = out_t_online_all = None
    if needs_bootstrap:
      out_t_all = net.apply(target_params, next_obs, taus_t, rem_w)
      if needs_online_next:
        out_t_online_all = net.apply(sg(params), next_obs, taus_sel if head == 'iqn' else None,
                                     rem_w)
    if cfg.backup == 'none':
      td_term = jnp.zeros((), jnp.float32)
    else:
      first = lambda o: None if o is None else jax.tree.map(lambda x: x[rows], o)
      td_term = self._td_term(out, first(out_t_all), first(out_t_online_all), a_tm1[rows],
                              r_t[rows], d_t[rows], a_t[rows], g[rows], alpha_fixed, alpha_target,
                              rem_w, taus, None if has_target is None else has_target[rows])
    terms['td_loss'] = td_term
    total = td_term
    if cfg.ranking_coef > 0:
      weights = losses.return_weights(g[rows], cfg.ranking_beta)
      terms['ranking_loss'] = jnp.mean(
          losses.ranking_regularizer(q1, a_tm1[rows], weights, cfg.ranking_margin))
      total = total + cfg.ranking_coef * terms['ranking_loss']
    if cfg.cql_coef > 0:
      terms['cql_loss'] = jnp.mean(losses.cql_regularizer(q1, a_tm1[rows]))
      total = total + cfg.cql_coef * terms['cql_loss']
    if cfg.bc_coef > 0:
      terms['bc_loss'] = jnp.mean(losses.bc_cross_entropy(out.logits, a_tm1[rows]))
      total = total + cfg.bc_coef * terms['bc_loss']

    # ---- Scale alpha on all B2 rows (reparametrised agents).
    if cfg.reparametrized:
      alpha_td, alpha_reg = self._alpha_terms(
          params, out, out_t_all, out_t_online_all, log_alpha, target_log_alpha, batch, has_target)
      terms['alpha_loss'] = alpha_td
      terms['alpha_reg_loss'] = alpha_reg
      total = total + alpha_td + cfg.alpha_reg_coef * alpha_reg
    terms['loss'] = total

    metrics.update(terms)
    if head != 'bc':
      q_sg = sg(q1)
      metrics['q_mean'] = jnp.mean(q_sg)
      metrics['q_max'] = jnp.max(q_sg)
      metrics['action_gap'] = jnp.mean(losses.action_gap(q_sg))
      metrics['ranking_violations'] = jnp.mean(
          losses.ranking_violations(q_sg, a_tm1[rows], cfg.ranking_margin))
    metrics['alpha'] = jnp.exp(sg(log_alpha))
    return total, metrics

  def _has_target(self, batch: Transitions) -> Optional[jax.Array]:
    """1.0 where the backup has a target, 0.0 where a SARSA backup would bootstrap on the padding
    action of a truncated end (`Transitions.next_action_valid`); None when every row has one."""
    if self._config.backup != 'sarsa' or batch.next_action_valid is None:
      return None
    return batch.next_action_valid.astype(jnp.float32)

  def _td_term(self, out, out_t, out_t_online, a_tm1, r_t, d_t, a_t, g, alpha, alpha_target,
               rem_w, taus, has_target=None) -> jax.Array:
    """mean td_loss(td) over the rows with a target, for the configured backup and head (or IQN's
    quantile Huber loss)."""
    cfg = self._config
    head = self._networks.head
    if head == 'iqn':
      dist_tm1 = jnp.take_along_axis(out.values, a_tm1[:, None, None], axis=-1)[..., 0]  # [B, N]
      dist_t = out_t.values  # [B, N', A]
      if cfg.backup == 'sarsa':
        z = jnp.take_along_axis(dist_t, a_t[:, None, None], axis=-1)[..., 0]
        target = jax.lax.stop_gradient(r_t[:, None] + d_t[:, None] * z)
      else:
        selector = jnp.mean((out_t_online if cfg.backup == 'double_q' else out_t).values, axis=1)
        target = losses.quantile_double_q_target(r_t, d_t, dist_t, selector)
      return _weighted_mean(losses.quantile_huber_loss(dist_tm1, taus, target, cfg.iqn_kappa),
                            has_target)

    if head == 'tanh':
      qhat_tm1 = out.values
      if cfg.backup == 'mc':
        td = losses.monte_carlo_error(alpha * qhat_tm1, a_tm1, g)
      else:
        td = losses.reparametrized_td_error(
            qhat_tm1, a_tm1, r_t, d_t, out_t.values, alpha, alpha_target,
            self._bootstrap_action(out_t, out_t_online, a_t))
      return _weighted_mean(losses.td_loss(td, cfg.td_loss, cfg.huber_delta), has_target)

    q_tm1 = self._action_values(out, alpha, rem_w)
    if cfg.backup == 'mc':
      td = losses.monte_carlo_error(q_tm1, a_tm1, g)
    else:
      q_t = self._action_values(out_t, alpha_target, rem_w)
      if head == 'bcq':
        a_star = self._bootstrap_action(out_t, out_t_online, a_t)
        td = losses.sarsa_td_error(q_tm1, a_tm1, r_t, d_t, q_t, a_star)
      elif cfg.backup == 'sarsa':
        td = losses.sarsa_td_error(q_tm1, a_tm1, r_t, d_t, q_t, a_t)
      elif cfg.backup == 'max':
        td = losses.q_learning_td_error(q_tm1, a_tm1, r_t, d_t, q_t)
      else:
        q_t_online = self._action_values(out_t_online, alpha, rem_w)
        td = losses.double_q_learning_td_error(q_tm1, a_tm1, r_t, d_t, q_t, q_t_online)
    return _weighted_mean(losses.td_loss(td, cfg.td_loss, cfg.huber_delta), has_target)

  def _bootstrap_action(self, out_t, out_t_online, a_t) -> Optional[jax.Array]:
    """a' of the backup: dataset a_t (sarsa), None = max (q/tanh heads), online argmax (double_q);
    for BCQ the argmax runs over the actions the BC head allows."""
    cfg = self._config
    head = self._networks.head
    if cfg.backup == 'sarsa':
      return a_t
    if head == 'bcq':
      sel = out_t if cfg.backup == 'max' else out_t_online
      return losses.bcq_greedy_actions(sel.values, sel.logits, cfg.bcq_threshold)
    if cfg.backup == 'max':
      return None
    return jnp.argmax(out_t_online.values, axis=-1).astype(jnp.int32)  # double_q (alpha > 0)

  def _alpha_terms(self, params, out1: NetworkOutput, out_t: Optional[NetworkOutput],
                   out_t_online: Optional[NetworkOutput], log_alpha, target_log_alpha,
                   batch: Transitions, has_target: Optional[jax.Array] = None):
    """L_alpha's two means over all B2 rows: td_loss of eq. 6 in alpha, and eq. 7's C(alpha).

    Qhat comes from the current theta with its gradient stopped: the first B1 rows reuse the theta
    pass, the other B2 - B1 rows get a forward pass of their own; out_t / out_t_online are the
    next-state passes over all B2 rows (target, and online for double-Q).
    """
    cfg = self._config
    net = self._networks
    sg = jax.lax.stop_gradient
    b1 = cfg.batch_size
    rest = lambda x: x[b1:]
    qhat_rest = net.apply(sg(params), jax.tree.map(rest, batch.observation)).values
    qhat = jnp.concatenate([sg(out1.values), qhat_rest], axis=0)  # [B2, A]
    alpha = jnp.exp(log_alpha)
    a_tm1 = batch.action.astype(jnp.int32)
    g = batch.return_to_go.astype(jnp.float32)
    if cfg.backup == 'mc':
      td = losses.monte_carlo_error(alpha * qhat, a_tm1, g)
    else:
      qhat_t = sg(out_t.values)
      a_star = self._bootstrap_action(out_t, out_t_online, batch.next_action.astype(jnp.int32))
      td = losses.reparametrized_td_error(
          qhat, a_tm1, batch.reward.astype(jnp.float32), batch.discount.astype(jnp.float32), qhat_t,
          alpha, jnp.exp(target_log_alpha), a_star)
    alpha_td = _weighted_mean(losses.td_loss(td, cfg.td_loss, cfg.huber_delta), has_target)
    alpha_reg = jnp.mean(losses.alpha_regularizer(alpha * _select(qhat, a_tm1), g))
    return alpha_td, alpha_reg

  # -- one update and K of them -------------------------------------------------------------------

  def _step(self, state: LearnerState, batch: Transitions, key: jax.Array):
    """One update of algorithm 1 on `batch` (sample_batch_size rows) -> (state, metrics)."""
    cfg = self._config
    grad_fn = jax.grad(self._loss, argnums=(0, 1), has_aux=True)
    (g_params, g_rho), metrics = grad_fn(state.params, state.log_alpha, state.target_params,
                                         state.target_log_alpha, batch, key)
    updates, opt_state = self._optimizer.update(g_params, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    log_alpha, alpha_opt_state = state.log_alpha, state.alpha_opt_state
    if cfg.reparametrized:
      a_updates, alpha_opt_state = self._alpha_optimizer.update(
          g_rho * self._alpha_grad_scale, state.alpha_opt_state, state.log_alpha)
      log_alpha = optax.apply_updates(state.log_alpha, a_updates)
    step = state.step + 1
    refresh = (step % cfg.target_update_period) == 0
    target_params = jax.tree.map(lambda new, old: jnp.where(refresh, new, old), params,
                                 state.target_params)
    target_log_alpha = jnp.where(refresh, log_alpha, state.target_log_alpha)
    new_state = LearnerState(params, target_params, opt_state, log_alpha, target_log_alpha,
                             alpha_opt_state, step, state.rng)
    return new_state, metrics

  def _sampled_step(self, state: LearnerState, store) -> tuple[LearnerState, dict]:
    rng, k_sample, k_loss = jax.random.split(state.rng, 3)
    batch = store.sample(k_sample, self.sample_batch_size)
    state, metrics = self._step(state._replace(rng=rng), batch, k_loss)
    return state, metrics

  def _given_step(self, state: LearnerState, batch: Transitions):
    rng, _, k_loss = jax.random.split(state.rng, 3)
    return self._step(state._replace(rng=rng), batch, k_loss)

  @staticmethod
  def _summarise(per_step: Mapping[str, jax.Array]):
    """Means over the K updates, and per loss term the index of its first non-finite value (-1)."""
    means = {k: jnp.mean(v) for k, v in per_step.items()}
    first_bad = {}
    for k in LOSS_TERMS:
      if k in per_step:
        bad = ~jnp.isfinite(per_step[k])
        first_bad[k] = jnp.where(jnp.any(bad), jnp.argmax(bad), -1).astype(jnp.int32)
    return means, first_bad

  def _scan(self, body: Callable, state: LearnerState, xs, length: int):
    if length == 1:  # no loop: XLA:CPU runs conv backward passes inside loops much slower
      x0 = None if xs is None else jax.tree.map(lambda x: x[0], xs)
      state, metrics = body(state, x0)
      return state, jax.tree.map(lambda m: m[None], metrics)
    return jax.lax.scan(body, state, xs, length=length)

  def _update_many(self, state: LearnerState, store):
    state, per_step = self._scan(lambda s, _: self._sampled_step(s, store), state, None, self._k)
    return (state,) + self._summarise(per_step)

  def _update_batches_many(self, state: LearnerState, batches: Transitions):
    length = int(np.shape(batches.action)[0])
    state, per_step = self._scan(self._given_step, state, batches, length)
    return (state,) + self._summarise(per_step)

  # -- host API -----------------------------------------------------------------------------------

  def update(self, state: LearnerState, store) -> tuple[LearnerState, dict[str, float]]:
    """K updates sampling from `store` in one compiled call; metrics averaged over them."""
    new_state, means, first_bad = self._update_jit(state, store)
    return new_state, self._host_metrics(state, means, first_bad)

  def update_batches(self, state: LearnerState,
                     batches: Transitions) -> tuple[LearnerState, dict[str, float]]:
    """One update per leading index of `batches` (Transitions [K, sample_batch_size, ...])."""
    self._check_batches(batches, seeds=False)
    new_state, means, first_bad = self._update_batches_jit(state, batches)
    return new_state, self._host_metrics(state, means, first_bad)

  def update_seeds(self, states: LearnerState, store, *,
                   stacked_store: bool = False) -> tuple[LearnerState, dict[str, np.ndarray]]:
    """K updates for each of S seeds (states from init_seeds) as one vmapped program.

    All seeds sample from `store`; with stacked_store=True every leaf of `store` has a leading seed
    axis S instead (one dataset per seed, as the paper's protocol trains each seed on the dataset of
    its own behaviour seed; the stores must have equal shapes, e.g. `stack_stores([...])`).
    """
    fn = self._update_seeds_stacked_jit if stacked_store else self._update_seeds_jit
    new_states, means, first_bad = fn(states, store)
    return new_states, self._host_metrics(states, means, first_bad, seeds=True)

  def update_seeds_batches(self, states: LearnerState,
                           batches: Transitions) -> tuple[LearnerState, dict[str, np.ndarray]]:
    """update_batches for S seeds: batches Transitions [S, K, sample_batch_size, ...]."""
    self._check_batches(batches, seeds=True)
    new_states, means, first_bad = self._update_seeds_batches_jit(states, batches)
    return new_states, self._host_metrics(states, means, first_bad, seeds=True)

  @staticmethod
  def stack_stores(stores):
    """Stacks equally shaped stores (pytrees) on a new leading seed axis, for stacked_store=True."""
    shapes = {tuple(np.shape(x) for x in jax.tree.leaves(st)) for st in stores}
    if len(shapes) != 1:
      raise ConfigError('stack_stores: the stores differ in shape (dataset sizes); stack only '
                        'equally sized stores, or train those seeds in separate update_seeds calls')
    return jax.tree.map(lambda *xs: jnp.stack(xs), *stores)

  def _check_batches(self, batches: Transitions, seeds: bool) -> None:
    shape = np.shape(batches.action)
    rank = 3 if seeds else 2
    want = self.sample_batch_size
    if len(shape) != rank or shape[-1] != want:
      lead = '[S, K, B]' if seeds else '[K, B]'
      raise ConfigError(f'agent {self._config.name}: batches.action must have shape {lead} with '
                        f'B = sample_batch_size = {want}, found {tuple(shape)}'
                        + (' (reparametrised agents need alpha_batch_multiplier x batch_size '
                           'rows; theta uses the first batch_size)'
                           if self._config.reparametrized else ''))

  def _host_metrics(self, old_state: LearnerState, means, first_bad, seeds: bool = False):
    means, first_bad, step0 = jax.device_get((means, first_bad, old_state.step))
    self._raise_if_non_finite(means, first_bad, np.asarray(step0), seeds)
    if seeds:
      return {k: np.asarray(v) for k, v in means.items()}
    return {k: float(v) for k, v in means.items()}

  def _raise_if_non_finite(self, means, first_bad, step0, seeds: bool) -> None:
    bad_terms = [k for k in LOSS_TERMS if k in first_bad and np.any(np.asarray(first_bad[k]) >= 0)]
    if not bad_terms:
      return
    num_seeds = int(np.size(step0)) if seeds else 1
    reports = []
    for s in range(num_seeds):
      pick = (lambda v: np.asarray(v).reshape(-1)[s])
      found = {k: int(pick(first_bad[k])) for k in bad_terms if int(pick(first_bad[k])) >= 0}
      if not found:
        continue
      index = min(found.values())
      terms = [k for k, i in found.items() if i == index]
      # Name the innermost term first ('loss' is their sum).
      terms.sort(key=lambda k: (k == 'loss', k))
      step = int(pick(step0)) + index + 1
      where = f'seed index {s}, ' if seeds else ''
      reports.append(f'{where}update step {step}: {", ".join(terms)} = '
                     f'{", ".join(str(float(np.asarray(means[k]).reshape(-1)[s])) for k in terms)}'
                     ' (mean over the call)')
    raise NonFiniteLossError(
        f'agent {self._config.name}: non-finite loss at ' + '; '.join(reports) + '. The run stops '
        'before writing the new state; check the dataset for inf/NaN rewards or returns, lower '
        'learning_rate, or use td_loss="huber".')
