"""Actor-critic heads for float actions: TD3+BC and CRR (docs/decisions/0112-0114).

Both build ActorCriticNetworks (rbve.agents.modules): params {'actor': ..., 'critic': ...}, the
critic an MLP on concat(flatten(s), a) per critic, the actor an MLP on flatten(s):

  'td3bc'  Td3BcHead  twin critics Q_1, Q_2; deterministic actor mu(s) = mid + h tanh(Linear(D)(torso))
  'crr'    CrrHead    one critic; Gaussian policy N(mean(s), std(s)^2), mean = mid + h tanh(.),
                      std = h exp(clip(Linear(D)(torso), -5, 2))

with mid, h the middle and half-range of the action bounds. The losses are rbve.agents.loss_fns.
Td3BcLoss and CrrLoss; the Learner steps the critic every update and the actor every
policy_update_period updates (ParamGroup). The policy plays mu(s) (TD3+BC) or the Gaussian's mean
(CRR), with probability epsilon a uniform action in the bounds instead (the evaluation epsilon of
decision 0028), and reports Q_1(s, a) of the action played.
"""

from __future__ import annotations

from typing import Sequence

import haiku as hk
import jax
import jax.numpy as jnp
import numpy as np

from rbve.agents import actor_critic_losses as ac_losses
from rbve.agents import config_checks as C
from rbve.agents.heads.base import Head
from rbve.agents.loss_fns import CrrLoss, Td3BcLoss
from rbve.agents.modules import ActorCriticNetworks, ActorOutput, preprocess
from rbve.errors import ConfigError


def _flat(observation):
  return hk.Flatten()(preprocess(observation))


def critic_fn(num_critics: int, hidden_sizes: Sequence[int]):
  """(observation [B, *obs], action [B, D]) -> Q_k(s, a) [B, num_critics], an MLP per critic."""

  def fn(observation, action):
    x = jnp.concatenate([_flat(observation), action.astype(jnp.float32)], axis=-1)
    qs = [hk.nets.MLP(tuple(hidden_sizes) + (1,), name=f"critic_{k}")(x)[..., 0] for k in range(num_critics)]
    return jnp.stack(qs, axis=-1)

  return fn


def deterministic_actor_fn(minimum, maximum, hidden_sizes: Sequence[int]):
  """observation -> ActorOutput(mean = mid + h tanh(Linear(D)(MLP(s))))."""
  dims = len(minimum)

  def fn(observation):
    h = hk.nets.MLP(tuple(hidden_sizes), activate_final=True, name="actor_torso")(_flat(observation))
    x = jnp.tanh(hk.Linear(dims, name="action")(h))
    return ActorOutput(mean=ac_losses.scale_to_bounds(x, minimum, maximum))

  return fn


def gaussian_actor_fn(minimum, maximum, hidden_sizes: Sequence[int]):
  """observation -> ActorOutput(mean = mid + h tanh(.), std = h exp(clip(log std, -5, 2)))."""
  dims = len(minimum)
  half = 0.5 * (np.asarray(maximum, np.float32) - np.asarray(minimum, np.float32))

  def fn(observation):
    h = hk.nets.MLP(tuple(hidden_sizes), activate_final=True, name="actor_torso")(_flat(observation))
    mean = ac_losses.scale_to_bounds(jnp.tanh(hk.Linear(dims, name="mean")(h)), minimum, maximum)
    log_std = jnp.clip(hk.Linear(dims, name="log_std")(h), ac_losses.LOG_STD_MIN, ac_losses.LOG_STD_MAX)
    return ActorOutput(mean=mean, std=jnp.asarray(half) * jnp.exp(log_std))

  return fn


class ActorCriticHead(Head):
  """An actor and a critic on float actions (see the module docstring); subclasses set the critic
  count, the actor kind and the loss."""

  actor_critic = True
  action_dims = 1
  backups = ("policy",)
  config_fields = {"policy_update_period": C.positive_int}
  num_critics = 1
  gaussian = False
  loss_class = None

  def make_networks(self, config, spec) -> ActorCriticNetworks:
    minimum = tuple(float(x) for x in (getattr(spec, "action_minimum", ()) or ()))
    maximum = tuple(float(x) for x in (getattr(spec, "action_maximum", ()) or ()))
    if not minimum or len(minimum) != len(maximum):
      raise ConfigError(
        f"agent {config.name}: head {self.name!r} needs float actions with bounds "
        f"(EnvironmentSpec.action_minimum / action_maximum), found {minimum!r} / {maximum!r}; "
        f"train it on float-action data (an rlu_control dataset, a control task)"
      )
    actor = (gaussian_actor_fn if self.gaussian else deterministic_actor_fn)(minimum, maximum, config.hidden_sizes)
    return ActorCriticNetworks(
      actor=hk.without_apply_rng(hk.transform(actor)),
      critic=hk.without_apply_rng(hk.transform(critic_fn(self.num_critics, config.hidden_sizes))),
      head=self,
      num_actions=int(spec.num_actions),
      observation_shape=tuple(int(d) for d in spec.observation_shape),
      observation_dtype=np.dtype(spec.observation_dtype),
      action_minimum=minimum,
      action_maximum=maximum,
      num_critics=self.num_critics,
    )

  def make_loss(self, config):
    return self.loss_class(config, self)

  def policy_values(self, networks, policy_params, key, observation):
    """Q_1(s, pi(s)) of one observation: the critic's value of the actor's action (the Gaussian's mean)."""
    del key
    obs = jnp.asarray(observation)[None]
    return networks.q(policy_params.params, obs, networks.act(policy_params.params, obs).mean)[0, 0]

  def make_policy(self, networks, config, epsilon: float):
    """policy(params, key, observation) -> (action float32 [D], Q_1(s, action)): the actor's
    action (the Gaussian's mean), or with probability epsilon a uniform action in the bounds."""
    del config
    lo = jnp.asarray(networks.action_minimum, jnp.float32)
    hi = jnp.asarray(networks.action_maximum, jnp.float32)

    def policy(policy_params, key, observation):
      k_explore, k_action = jax.random.split(key)
      obs = jnp.asarray(observation)[None]
      action = networks.act(policy_params.params, obs).mean[0]
      random_action = jax.random.uniform(k_action, lo.shape, jnp.float32, lo, hi)
      action = jnp.where(jax.random.uniform(k_explore) < epsilon, random_action, action)
      q = networks.q(policy_params.params, obs, action[None])[0, 0]
      return action.astype(jnp.float32), q

    return policy


class Td3BcHead(ActorCriticHead):
  """TD3+BC: twin critics and a deterministic tanh actor (Fujimoto & Gu, 2021)."""

  name = "td3bc"
  config_fields = {"td3_alpha": C.non_negative, "td3_policy_noise": C.non_negative, "td3_noise_clip": C.non_negative}
  num_critics = 2
  loss_class = Td3BcLoss


class CrrHead(ActorCriticHead):
  """CRR: a critic and a Gaussian policy (Wang et al., 2020); backup 'policy' (the expectation over
  pi' at s', m samples) or 'sarsa' (the dataset's next action)."""

  name = "crr"
  backups = ("policy", "sarsa")
  config_fields = {
    "crr_weight": C.one_of("exp", "binary"),
    "crr_beta": C.positive,
    "crr_max_weight": C.positive,
    "crr_samples": C.positive_int,
  }
  gaussian = True
  loss_class = CrrLoss
