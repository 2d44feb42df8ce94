"""TD backups as small objects around the pure functions of `rbve.agents.losses`.

A backup says where the target's next action a' comes from and which losses.py function turns
action values into a TD error (sign: target - prediction):

  'sarsa'     a' = the dataset's next action a_t (behaviour value estimation, eq. 3)
              td = r_t + d_t Q'(s', a_t) - Q(s, a)                   losses.sarsa_td_error
  'max'       a' = argmax_a' Q'(s', a') (eq. 2)                     losses.q_learning_td_error
  'double_q'  a' = argmax_a' Q_online(s', a') (van Hasselt et al.)  losses.double_q_learning_td_error
  'mc'        no bootstrap: td = G^B(s) - Q(s, a)                   losses.monte_carlo_error
  'none'      no TD term (BC)
  'policy'    a' from the actor at s' (actor-critic heads: TD3+BC's smoothed target action, CRR's
              samples); the head's loss computes the target (rbve.agents.actor_critic_losses)

A head whose TD error has another form (the tanh head's eq. 6, IQN's quantile loss, BCQ's filtered
argmax) asks the backup only for a' (`on_dataset`, `selector`).
"""

from __future__ import annotations

from typing import Any, Optional

import jax

from rbve.agents import losses


class Backup:
  """One backup kind; instances are stateless (see the module docstring)."""

  name = ""
  has_td = True  # False: no TD term at all ('none')
  bootstraps = True  # needs the target network at s' (False for 'mc' and 'none')
  online_next = False  # needs the online network at s' too (a' chosen by it)
  on_dataset = False  # a' is the dataset's next action (SARSA)

  def selector(self, out_t: Any, out_t_online: Any) -> Optional[Any]:
    """The network output at s' whose greedy action is a' (None: a' is the dataset action)."""
    del out_t, out_t_online
    return None

  def td_error(self, q_tm1, a_tm1, r_t, d_t, q_t, q_t_online, a_t, g) -> jax.Array:
    """The TD error [B] from action values Q(s, .) [B, A] (and Q'(s', .), Q_online(s', .))."""
    raise NotImplementedError

  def has_target(self, batch) -> Optional[jax.Array]:
    """1.0 where the backup has a target, 0.0 where a SARSA backup would bootstrap on the padding
    action of a truncated end (`next_action_valid`); None when every row has one."""
    del batch
    return None

  def __repr__(self) -> str:
    return f"Backup({self.name!r})"


class Sarsa(Backup):
  name = "sarsa"
  on_dataset = True

  def td_error(self, q_tm1, a_tm1, r_t, d_t, q_t, q_t_online, a_t, g):
    del q_t_online, g
    return losses.sarsa_td_error(q_tm1, a_tm1, r_t, d_t, q_t, a_t)

  def has_target(self, batch):
    if batch.next_action_valid is None:
      return None
    return batch.next_action_valid.astype(jax.numpy.float32)


class Max(Backup):
  name = "max"

  def selector(self, out_t, out_t_online):
    del out_t_online
    return out_t

  def td_error(self, q_tm1, a_tm1, r_t, d_t, q_t, q_t_online, a_t, g):
    del q_t_online, a_t, g
    return losses.q_learning_td_error(q_tm1, a_tm1, r_t, d_t, q_t)


class DoubleQ(Backup):
  name = "double_q"
  online_next = True

  def selector(self, out_t, out_t_online):
    del out_t
    return out_t_online

  def td_error(self, q_tm1, a_tm1, r_t, d_t, q_t, q_t_online, a_t, g):
    del a_t, g
    return losses.double_q_learning_td_error(q_tm1, a_tm1, r_t, d_t, q_t, q_t_online)


class MonteCarlo(Backup):
  name = "mc"
  bootstraps = False

  def td_error(self, q_tm1, a_tm1, r_t, d_t, q_t, q_t_online, a_t, g):
    del r_t, d_t, q_t, q_t_online, a_t
    return losses.monte_carlo_error(q_tm1, a_tm1, g)


class NoBackup(Backup):
  name = "none"
  has_td = False
  bootstraps = False


class FromPolicy(Backup):
  """a' from the actor at s': only actor-critic heads take it (their loss computes the target)."""

  name = "policy"


# The registry: name -> backup (one line per backup).
BACKUPS: dict[str, Backup] = {b.name: b for b in (Sarsa(), Max(), DoubleQ(), MonteCarlo(), NoBackup(), FromPolicy())}
BACKUP_NAMES: tuple[str, ...] = tuple(BACKUPS)


def get(name: str) -> Backup:
  """The registered backup `name` (KeyError-free: config validation names the valid ones)."""
  return BACKUPS[name]
