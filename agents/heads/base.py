"""The Head interface: a head owns its Haiku network and the one map from network output to action
values, which the loss and the policy both call (see docs/extending.md)."""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional, Sequence

import haiku as hk
import jax
import jax.numpy as jnp
import numpy as np

from rbve.agents import actors, losses
from rbve.agents import terms as terms_lib
from rbve.agents.loss_fns import TransitionLoss
from rbve.agents.modules import AgentNetworks, NetworkOutput, TdInput, make_torso  # noqa: F401 (TdInput re-exported)
from rbve.errors import ConfigError


class HeadInputs(NamedTuple):
  """Per-update random inputs of a head's network (None where the head takes none).

  taus [B, N] (online at s), taus_t [B, N'] (target at s'), taus_sel [B, K] (online at s', the
  double-Q selection) for IQN; head_weights [H] (REM's convex mixture, one draw per update)."""

  taus: Optional[jax.Array] = None
  taus_t: Optional[jax.Array] = None
  taus_sel: Optional[jax.Array] = None
  head_weights: Optional[jax.Array] = None


class Head:
  """One head kind. Subclasses set `name` and override what differs from a plain Q head.

  network_fn(num_actions, network, hidden_sizes) -> fn(observation, taus=None, head_weights=None)
      -> NetworkOutput, to hk.transform
  action_values(out, alpha, inputs) -> Q(s, .) [B, A]: the one map from network output to action
      values (the regularisers, the metrics and the policy use it)
  greedy_actions(out) -> a [B] or None (None: argmax of action_values)
  td_error(backup, x: TdInput) -> td [B]; td_loss(backup, x, config) -> per-row TD loss [B] for `backup`
      (rbve.agents.backups)
  sample_inputs(key, rows) / policy_inputs(key) -> HeadInputs
  make_loss(config) -> the loss object the Learner is given
  """

  name = ""
  has_values = True  # False: the outputs are not action values (BC's logits)
  config_selectable = True  # AgentConfig.head may name it
  reparametrizable = False  # AgentConfig.reparametrized=True may use it
  action_dims = 0  # trailing dimensions of a dataset action (1: float action vectors [D])
  backups: tuple[str, ...] = ("sarsa", "max", "double_q", "mc", "none")  # AgentConfig.backup values it takes
  actor_critic = False  # True: an actor and a critic (rbve.agents.heads.actor_critic), mlp torso, no terms
  reparametrized_head: Optional[str] = None  # the registered head a reparametrised config uses instead
  recurrent_ready = False  # True: a recurrent core can end in this head (its outputs unrolled over sequences)
  config_fields: dict = {}  # the AgentConfig fields this head owns, with their checks (rbve.agents.config_checks)

  @classmethod
  def check_config(cls, config) -> None:
    """Raises ConfigError where `config`'s fields do not fit together with this head (the head it names)."""
    agent = f"AgentConfig {config.name}"
    if config.reparametrized and not cls.reparametrizable:
      raise ConfigError(
        f"{agent}: reparametrized=True needs head='q' (the tanh x alpha head) or 'decoupled', "
        f"found head={config.head!r}"
      )
    if not cls.has_values and (config.backup != "none" or config.ranking_coef or config.cql_coef):
      raise ConfigError(
        f"{agent}: head='bc' has no action values: use backup='none' and ranking_coef=cql_coef=0 "
        f"(found backup={config.backup!r})"
      )
    if not cls.has_values and config.bc_coef <= 0:
      raise ConfigError(f"{agent}: head='bc' trains only the BC loss; bc_coef must be > 0, found {config.bc_coef}")
    if config.backup == "none" and cls.has_values:
      raise ConfigError(f"{agent}: backup='none' (no TD term) is only for head='bc'")
    if config.backup not in cls.backups:
      raise ConfigError(f"{agent}: head {config.head!r} takes the backups {cls.backups}, found {config.backup!r}")
    if cls.actor_critic:
      if config.network != "mlp":
        raise ConfigError(
          f"{agent}: head {config.head!r} (an actor and a critic on float actions) takes network='mlp', "
          f"found {config.network!r}"
        )
      if terms_lib.from_config(config):
        raise ConfigError(
          f"{agent}: head {config.head!r} composes no loss terms (ranking, CQL, BC, extra_terms): "
          f"set their coefficients to 0"
        )

  @classmethod
  def network_head(cls, reparametrized: bool) -> str:
    """The registered head a config naming this one builds: `reparametrized_head` for a reparametrised
    config where the head has one (the plain Q head's is 'tanh'), else this head itself."""
    return cls.reparametrized_head if reparametrized and cls.reparametrized_head else cls.name

  @classmethod
  def from_config(cls, config) -> "Head":
    """The head with the options of an AgentConfig (fields the head reads)."""
    del config
    return cls()

  # -- network -------------------------------------------------------------------------------------

  def network_fn(self, num_actions: int, network: str, hidden_sizes: Sequence[int]) -> Callable[..., NetworkOutput]:
    def fn(observation, taus=None, head_weights=None):
      del taus, head_weights
      h = make_torso(network, hidden_sizes)(observation)
      return NetworkOutput(values=hk.Linear(num_actions, name="q")(h))

    return fn

  @property
  def num_heads(self) -> int:
    return 1

  def init_taus(self) -> Optional[jax.Array]:
    """The taus `init` traces the network with (IQN: [1, 1])."""
    return None

  def make_networks(self, config, spec) -> AgentNetworks:
    """AgentNetworks of this head on config.network's torso for `spec` (an EnvironmentSpec)."""
    fn = self.network_fn(int(spec.num_actions), config.network, config.hidden_sizes)
    return AgentNetworks(
      transformed=hk.without_apply_rng(hk.transform(fn)),
      head=self,
      num_actions=int(spec.num_actions),
      observation_shape=tuple(int(d) for d in spec.observation_shape),
      observation_dtype=np.dtype(spec.observation_dtype),
      num_heads=self.num_heads,
    )

  # -- inputs --------------------------------------------------------------------------------------

  def sample_inputs(self, key: jax.Array, rows: int) -> HeadInputs:
    """One update's random inputs; the key is split in four (REM, taus, taus', selection taus)."""
    keys = jax.random.split(key, 4)
    return self._inputs(keys, rows)

  def _inputs(self, keys, rows: int) -> HeadInputs:
    del keys, rows
    return HeadInputs()

  def policy_inputs(self, key: jax.Array) -> HeadInputs:
    """The inputs of one acting step (a batch of one observation)."""
    del key
    return HeadInputs()

  # -- values --------------------------------------------------------------------------------------

  def action_values(self, out: NetworkOutput, alpha: Any = None, inputs: Optional[HeadInputs] = None) -> jax.Array:
    del alpha, inputs
    return out.values

  def greedy_actions(self, out: NetworkOutput) -> Optional[jax.Array]:
    del out
    return None

  def dataset_actions(self, networks, action) -> jax.Array:
    """The int32 actions the loss indexes values with, from a batch's action field."""
    del networks
    return action.astype(jnp.int32)

  def term_view(self, ctx):
    """The LossContext the terms read (a head with several values per row maps it to rows of
    [rows, A] values here; see rbve.agents.heads.decoupled)."""
    return ctx

  def diagnostics(self, out: NetworkOutput) -> dict:
    """Scalar metrics of the network output on a batch (gradient stopped), logged with the loss's."""
    del out
    return {}

  def q_of_action(self, values, a) -> jax.Array:
    """values[b, a[b]] [B] (Q(s, a) from a head's values)."""
    return losses.select(values, a)

  def td_error(self, backup, x: TdInput) -> jax.Array:
    """td [B] from the backup's losses.py function on action values."""
    q_tm1 = self.action_values(x.out, x.alpha, x.inputs)
    if not backup.bootstraps:
      return backup.td_error(q_tm1, x.a_tm1, x.r_t, x.d_t, None, None, x.a_t, x.g)
    q_t = self.action_values(x.out_t, x.alpha_target, x.inputs)
    q_t_online = self.action_values(x.out_t_online, x.alpha, x.inputs) if backup.online_next else None
    return backup.td_error(q_tm1, x.a_tm1, x.r_t, x.d_t, q_t, q_t_online, x.a_t, x.g)

  def td_loss(self, backup, x: TdInput, config) -> jax.Array:
    """td_loss(td) [B] with td = self.td_error(backup, x)."""
    return losses.td_loss(self.td_error(backup, x), config.td_loss, config.huber_delta)

  # -- the loss ------------------------------------------------------------------------------------

  def make_loss(self, config):
    """The transition loss composing config's backup and terms with this head."""
    return TransitionLoss(config, self)

  # -- acting --------------------------------------------------------------------------------------

  def make_policy(self, networks, config, epsilon: float):
    """policy(policy_params, key, observation [*obs]) -> (action int32[], q_of_action float32[]):
    greedy w.r.t. action_values (or greedy_actions) with probability 1 - epsilon, else uniform."""
    del config
    num_actions = networks.num_actions

    def policy(policy_params, key, observation):
      k_values, k_explore, k_action = jax.random.split(key, 3)
      obs = jnp.asarray(observation)[None]
      inputs = self.policy_inputs(k_values)
      out = networks.apply(policy_params.params, obs, inputs.taus, inputs.head_weights)
      q = self.action_values(out, jnp.exp(policy_params.log_alpha), inputs)
      greedy = self.greedy_actions(out)
      q = q[0]
      greedy = jnp.argmax(q).astype(jnp.int32) if greedy is None else greedy[0]
      explore = jax.random.uniform(k_explore) < epsilon
      random_action = jax.random.randint(k_action, (), 0, num_actions, dtype=jnp.int32)
      action = jnp.where(explore, random_action, greedy)
      return action, q[action]

    return policy

  def policy_values(self, networks, policy_params, key: jax.Array, observation) -> jax.Array:
    """Q(s, .) of one observation as the policy sees it (its network inputs from policy_inputs(key)):
    [A], or the head's per-observation value array (the decoupled heads' [D, K])."""
    inputs = self.policy_inputs(key)
    out = networks.apply(policy_params.params, jnp.asarray(observation)[None], inputs.taus, inputs.head_weights)
    return self.action_values(out, jnp.exp(policy_params.log_alpha), inputs)[0]

  def make_actor(self, policy, environment, *, discount: float, seed: int):
    """An EvaluatorActor playing `policy` (a dm_env environment or a seed -> environment factory)."""
    return actors.EvaluatorActor(policy, environment, discount=discount, seed=seed)

  def __repr__(self) -> str:
    return f"{type(self).__name__}()"


def uniform_head_weights(num_heads: int) -> jax.Array:
  """The mean over heads as REM weights: 1 / H each."""
  return jnp.full((num_heads,), 1.0 / num_heads, jnp.float32)
