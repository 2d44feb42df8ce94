"""The actor-critic heads TD3BC and CRR (rbve.agents.heads.actor_critic, loss_fns.Td3BcLoss / CrrLoss)
and the Learner's seams they use: each loss object by hand on 2 rows of stand-in networks, Polyak
targets and the delayed actor on a few updates, learner steps on real dm-control data, a run through
run_experiment that resumes bit for bit and restores, and a learning check on point_mass."""

import argparse
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rbve.agents import builders, heads
from rbve.agents.config import CONTINUOUS_AGENTS, AgentConfig, agent_config, for_float_actions
from rbve.agents.loss_fns import LossParams
from rbve.agents.modules import ActorOutput
from rbve.errors import ConfigError
from rbve.types import Transitions

pytest.importorskip("dm_control")

SPEC = builders.EnvironmentSpec((4,), np.dtype("float32"), 0, (-1.0, -1.0), (1.0, 1.0))


class StandIn:
  """Networks whose outputs are simple functions of the params, for numbers by hand:
  actor mean = k_actor * s[:, :2], std = 0.5; critic k: Q_k(s, a) = c_k (sum(s) + a_0 + 2 a_1)."""

  action_minimum, action_maximum = (-1.0, -1.0), (1.0, 1.0)

  def __init__(self, head, num_critics):
    self.head, self.num_critics = head, num_critics

  def act(self, params, observation):
    mean = params["actor"] * observation[:, :2]
    return ActorOutput(mean=mean, std=jnp.full_like(mean, 0.5))

  def q(self, params, observation, action):
    base = jnp.sum(observation, axis=-1) + action[:, 0] + 2.0 * action[:, 1]
    return params["critic"][None, : self.num_critics] * base[:, None]


def np_q(c, s, a):
  return c * (s.sum(-1) + a[:, 0] + 2.0 * a[:, 1])


S = np.asarray([[0.2, -0.4, 1.0, 0.0], [0.6, 0.8, -1.0, 0.5]], np.float32)
S_NEXT = np.asarray([[0.5, 0.5, 0.0, 0.0], [-0.4, 0.2, 0.3, -0.3]], np.float32)
A = np.asarray([[0.1, -0.2], [0.5, 0.5]], np.float32)
A_NEXT = np.asarray([[0.0, 0.3], [-0.5, 0.9]], np.float32)
R = np.asarray([1.0, -0.5], np.float32)
D = np.asarray([0.99, 0.0], np.float32)


def batch(valid=None):
  return Transitions(
    observation=jnp.asarray(S),
    action=jnp.asarray(A),
    reward=jnp.asarray(R),
    discount=jnp.asarray(D),
    next_observation=jnp.asarray(S_NEXT),
    next_action=jnp.asarray(A_NEXT),
    return_to_go=jnp.zeros(2),
    episode_return=jnp.zeros(2),
    next_action_valid=None if valid is None else jnp.asarray(valid),
  )


ONLINE = {"actor": jnp.float32(1.5), "critic": jnp.asarray([1.0, 2.0], jnp.float32)}
TARGET = {"actor": jnp.float32(0.5), "critic": jnp.asarray([-1.0, 3.0], jnp.float32)}


def loss_of(name, group, key=jax.random.PRNGKey(0), valid=None, **overrides):
  config = agent_config(name, batch_size=2, **overrides)
  head = heads.from_config(config)
  networks = StandIn(head, 2 if name == "TD3BC" else 1)
  return head.make_loss(config)(
    networks, LossParams(ONLINE, jnp.zeros(())), LossParams(TARGET, jnp.zeros(())), batch(valid), key, group=group
  )


def test_td3bc_losses_by_hand():
  # Critic, no smoothing noise: a' = clip(0.5 s'[:, :2]); target r + d min(Q'_1, Q'_2), Q'_k = c'_k base.
  a_t = np.clip(0.5 * S_NEXT[:, :2], -1, 1)
  target = R + D * np.minimum(np_q(-1.0, S_NEXT, a_t), np_q(3.0, S_NEXT, a_t))
  td1, td2 = target - np_q(1.0, S, A), target - np_q(2.0, S, A)
  critic = np.mean(0.5 * td1**2) + np.mean(0.5 * td2**2)
  value, m = loss_of("TD3BC", "critic", td3_policy_noise=0.0)
  np.testing.assert_allclose(value, critic, rtol=1e-6)
  np.testing.assert_allclose(m["critic_loss"], critic, rtol=1e-6)
  # Actor: pi = 1.5 s[:, :2]; -lambda mean Q_1(s, pi) + mean (pi - a)^2, lambda = 2.5 / mean |Q_1|.
  pi = 1.5 * S[:, :2]
  q_pi = np_q(1.0, S, pi)
  actor = -2.5 / np.mean(np.abs(q_pi)) * np.mean(q_pi) + np.mean((pi - A) ** 2)
  value, m = loss_of("TD3BC", "actor")
  np.testing.assert_allclose(value, actor, rtol=1e-6)
  np.testing.assert_allclose(m["lambda"], 2.5 / np.mean(np.abs(q_pi)), rtol=1e-6)
  # group=None: the sum; the smoothing noise moves the critic's target only.
  total, m = loss_of("TD3BC", None, td3_policy_noise=0.0)
  np.testing.assert_allclose(total, critic + actor, rtol=1e-6)
  assert float(loss_of("TD3BC", "critic")[0]) != pytest.approx(critic)


def test_td3bc_smoothing_noise_is_the_critic_keys_normal_draw():
  # The loss splits its key into (critic, actor); the critic draws n ~ N(0, 1) [B, D] from the first.
  key = jax.random.PRNGKey(3)
  n = np.asarray(jax.random.normal(jax.random.split(key)[0], (2, 2), jnp.float32))
  a_t = np.clip(0.5 * S_NEXT[:, :2] + np.clip(0.2 * n, -0.5, 0.5), -1, 1)
  target = R + D * np.minimum(np_q(-1.0, S_NEXT, a_t), np_q(3.0, S_NEXT, a_t))
  critic = np.mean(0.5 * (target - np_q(1.0, S, A)) ** 2) + np.mean(0.5 * (target - np_q(2.0, S, A)) ** 2)
  np.testing.assert_allclose(loss_of("TD3BC", "critic", key)[0], critic, rtol=1e-5)


def normal_logpdf(a, mean, std):
  return np.sum(-0.5 * ((a - mean) / std) ** 2 - np.log(std) - 0.5 * math.log(2 * math.pi), axis=-1)


@pytest.mark.parametrize("weight", ["exp", "binary"])
def test_crr_losses_by_hand(weight):
  key = jax.random.PRNGKey(5)
  k_critic, k_actor = jax.random.split(key)
  m = 4
  # Critic ('policy' backup): a'_j = clip(0.5 s'[:, :2] + 0.5 n_j), target r + d mean_j Q'(s', a'_j), c' = -1.
  n = np.asarray(jax.random.normal(k_critic, (2, m, 2), jnp.float32))
  a_t = np.clip(0.5 * S_NEXT[:, None, :2] + 0.5 * n, -1, 1)
  q_t = np.stack([np_q(-1.0, S_NEXT, a_t[:, j]) for j in range(m)], axis=1)
  td = R + D * q_t.mean(axis=1) - np_q(1.0, S, A)
  value, _ = loss_of("CRR", "critic", key, crr_weight=weight)
  np.testing.assert_allclose(value, np.mean(0.5 * td**2), rtol=1e-5)
  # Actor: a_j = clip(1.5 s[:, :2] + 0.5 n_j) with the actor key's draw; A = Q(s, a) - mean_j Q(s, a_j).
  n = np.asarray(jax.random.normal(k_actor, (2, m, 2), jnp.float32))
  mean = 1.5 * S[:, :2]
  a_j = np.clip(mean[:, None] + 0.5 * n, -1, 1)
  q_j = np.stack([np_q(1.0, S, a_j[:, j]) for j in range(m)], axis=1)
  adv = np_q(1.0, S, A) - q_j.mean(axis=1)
  w = np.minimum(np.exp(adv), 20.0) if weight == "exp" else (adv > 0).astype(np.float32)
  policy = np.mean(-w * normal_logpdf(A, mean, 0.5))
  value, metrics = loss_of("CRR", "actor", key, crr_weight=weight)
  np.testing.assert_allclose(value, policy, rtol=1e-5)
  np.testing.assert_allclose(metrics["advantage_mean"], adv.mean(), rtol=1e-5)


def test_crr_sarsa_backup_uses_the_dataset_next_action_and_its_mask():
  # Q'(s', a_next) with c' = -1; the second row has no valid next action and is left out.
  td = R + D * np_q(-1.0, S_NEXT, A_NEXT) - np_q(1.0, S, A)
  value, _ = loss_of("CRR", "critic", valid=np.asarray([True, False]), backup="sarsa")
  np.testing.assert_allclose(value, 0.5 * td[0] ** 2, rtol=1e-6)


def test_configs_records_and_checks():
  assert CONTINUOUS_AGENTS == ("TD3BC", "CRR")
  td3 = agent_config("TD3BC")
  assert (td3.learning_rate, td3.batch_size, td3.hidden_sizes, td3.discount) == (3e-4, 256, (256, 256), 0.99)
  assert (td3.target_tau, td3.target_update_period, td3.policy_update_period, td3.td3_alpha) == (0.005, 2, 2, 2.5)
  assert (td3.td3_policy_noise, td3.td3_noise_clip) == (0.2, 0.5)
  crr = agent_config("CRR")
  assert (crr.learning_rate, crr.batch_size, crr.crr_weight, crr.crr_beta, crr.crr_max_weight) == (
    1e-4,
    256,
    "exp",
    1.0,
    20.0,
  )
  assert crr.crr_samples == 4 and crr.target_tau == 1.0 and crr.policy_update_period == 1
  for config in (td3, crr, agent_config("CRR", crr_weight="binary", backup="sarsa")):
    assert AgentConfig.from_dict(config.to_dict()) == config
    assert for_float_actions(config) == config  # already a float-action head
  old = agent_config("BR").to_dict()
  for field in ("target_tau", "policy_update_period", "crr_weight", "td3_alpha"):
    del old[field]  # a record written before the fields
  assert AgentConfig.from_dict(old) == agent_config("BR")
  with pytest.raises(ConfigError, match="backups"):
    agent_config("TD3BC", backup="sarsa")
  with pytest.raises(ConfigError, match="backups"):
    agent_config("B", backup="policy")
  with pytest.raises(ConfigError, match="terms"):
    agent_config("CRR", ranking_coef=0.05)
  with pytest.raises(ConfigError, match="crr_weight"):
    agent_config("CRR", crr_weight="softmax")
  with pytest.raises(ConfigError, match="target_tau"):
    agent_config("TD3BC", target_tau=0.0)
  with pytest.raises(ConfigError, match="float actions"):
    builders.builder_for("CRR").make_networks(builders.EnvironmentSpec((4,), np.dtype("float32"), 3))


# -- the Learner's seams ---------------------------------------------------------------------------------


def random_batches(k, rows, seed=0):
  rng = np.random.default_rng(seed)
  f = lambda *shape: jnp.asarray(rng.uniform(-1, 1, size=shape).astype(np.float32))  # noqa: E731
  return Transitions(
    observation=f(k, rows, 4),
    action=f(k, rows, 2),
    reward=f(k, rows),
    discount=jnp.full((k, rows), 0.99, jnp.float32),
    next_observation=f(k, rows, 4),
    next_action=f(k, rows, 2),
    return_to_go=f(k, rows),
    episode_return=f(k, rows),
    next_action_valid=None,
  )


def leaves(tree):
  return [np.asarray(x) for x in jax.tree.leaves(tree)]


def same(a, b):
  return all(np.array_equal(x, y) for x, y in zip(leaves(a), leaves(b)))


def test_gradient_diagnostics_where_the_loss_has_parts():
  """Parameter groups take their own gradients, so an actor-critic loss has no parts to measure: None (a
  long run's default) leaves the diagnostics off, True is refused by name."""
  builder = builders.builder_for("TD3BC", batch_size=8, hidden_sizes=(8,))
  networks = builder.make_networks(SPEC)
  assert not builder.make_learner(networks, SPEC, diagnostics=None).gradient_diagnostics
  with pytest.raises(ConfigError, match="agent TD3BC: its loss has no parts to take gradient diagnostics of"):
    builder.make_learner(networks, SPEC, diagnostics=True)


def test_td3bc_delays_the_actor_and_moves_the_targets_by_tau():
  builder = builders.builder_for("TD3BC", batch_size=8, hidden_sizes=(8,))
  networks = builder.make_networks(SPEC)
  learner = builder.make_learner(networks, SPEC, updates_per_call=1)
  assert [(g.name, g.period) for g in learner.param_groups] == [("critic", 1), ("actor", 2)]
  s0 = learner.init(jax.random.PRNGKey(0))
  states = [s0]
  for i in range(4):
    states.append(learner.update_batches(states[-1], random_batches(1, 8, seed=i))[0])
  s1, s2, s3, s4 = states[1:]
  tau = 0.005
  # Update 1: the critic steps, the actor and its Adam state do not, the targets stay.
  assert not same(s1.params["critic"], s0.params["critic"])
  assert same(s1.params["actor"], s0.params["actor"]) and same(s1.opt_state["actor"], s0.opt_state["actor"])
  assert same(s1.target_params, s0.target_params)
  # Update 2: both step; every target leaf moves to tau theta + (1 - tau) theta'.
  assert not same(s2.params["actor"], s1.params["actor"])
  assert int(np.asarray(jax.tree.leaves(s2.opt_state["actor"])[0])) == 1  # Adam's count: one actor step
  for new, online, old in zip(leaves(s2.target_params), leaves(s2.params), leaves(s1.target_params)):
    np.testing.assert_allclose(new, np.float32(tau) * online + np.float32(1 - tau) * old, rtol=1e-6, atol=1e-8)
    assert not np.array_equal(new, old)
  # Update 3: the actor and the targets wait again; update 4 moves them.
  assert same(s3.params["actor"], s2.params["actor"]) and same(s3.target_params, s2.target_params)
  assert not same(s4.params["actor"], s3.params["actor"]) and not same(s4.target_params, s3.target_params)


def test_polyak_targets_in_the_plain_learner_and_the_periodic_copy_of_crr():
  # A value agent with target_tau < 1: theta' <- tau theta + (1 - tau) theta' every update.
  builder = builders.AgentBuilder(for_float_actions(agent_config("B", batch_size=8, hidden_sizes=(8,))))
  builder = builders.AgentBuilder(builder.config.replace(target_tau=0.25, target_update_period=1))
  networks = builder.make_networks(SPEC)
  learner = builder.make_learner(networks, SPEC, updates_per_call=1)
  s0 = learner.init(jax.random.PRNGKey(1))
  s1, _ = learner.update_batches(s0, random_batches(1, 8))
  for new, online, old in zip(leaves(s1.target_params), leaves(s1.params), leaves(s0.target_params)):
    np.testing.assert_allclose(new, np.float32(0.25) * online + np.float32(0.75) * old, rtol=1e-6, atol=1e-8)
  # CRR copies the targets every target_update_period updates, and steps the actor every update.
  builder = builders.builder_for("CRR", batch_size=8, hidden_sizes=(8,), target_update_period=2)
  networks = builder.make_networks(SPEC)
  learner = builder.make_learner(networks, SPEC, updates_per_call=1)
  s0 = learner.init(jax.random.PRNGKey(2))
  s1, _ = learner.update_batches(s0, random_batches(1, 8))
  s2, _ = learner.update_batches(s1, random_batches(1, 8, seed=1))
  assert not same(s1.params["actor"], s0.params["actor"]) and same(s1.target_params, s0.target_params)
  assert same(s2.target_params, s2.params)
  with pytest.raises(ConfigError, match="parameter groups"):
    builders.Learner(networks, builder.config, traced=("learning_rate",))


def test_the_policy_plays_the_actor_mean_inside_the_bounds():
  for name in CONTINUOUS_AGENTS:
    spec = SPEC._replace(action_minimum=(-1.0, 0.0), action_maximum=(1.0, 4.0))
    builder = builders.builder_for(name, hidden_sizes=(8,))
    networks = builder.make_networks(spec)
    state = builder.make_learner(networks, spec).init(jax.random.PRNGKey(0))
    params = builders.PolicyParams(state.params, state.log_alpha)
    obs = np.asarray([0.3, -0.2, 0.1, 0.5], np.float32)
    action, q = builder.make_policy(networks, evaluation=False)(params, jax.random.PRNGKey(1), obs)
    mean = networks.act(state.params, obs[None]).mean[0]
    np.testing.assert_array_equal(action, mean)  # deterministic: the mean
    np.testing.assert_allclose(q, networks.q(state.params, obs[None], mean[None])[0, 0])
    assert np.all(action >= np.asarray([-1.0, 0.0])) and np.all(action <= np.asarray([1.0, 4.0]))
    random_action, _ = builder.make_policy(networks, epsilon=1.0)(params, jax.random.PRNGKey(1), obs)
    assert not np.array_equal(random_action, action)


# -- real dm-control data ------------------------------------------------------------------------------

STEPS = 300  # point_mass episodes here (the protocol's 1000 would make the tests slower)


def pd_policy(observation):
  """point_mass: push towards the origin (position [2], velocity [2]); returns about 230 of 300."""
  return np.clip(-20.0 * observation[:2] - 5.0 * observation[2:], -1.0, 1.0).astype(np.float32)


@pytest.fixture(scope="module")
def point_mass(tmp_path_factory):
  from rbve.datasets import control_generation

  out = tmp_path_factory.mktemp("pm") / "data"
  control_generation.generate_control_dataset(
    "point_mass", "easy", 20, out, policy=pd_policy, epsilon=0.3, seed=1, episode_steps=STEPS
  )
  return out


def device_store(path):
  from rbve import datasets
  from rbve.datasets import rlu_control

  return datasets.device_store(rlu_control.load_rlu_control(str(path)))


def environment(seed):
  from rbve.environments import control_envs

  return control_envs.make_environment("point_mass/easy", seed=seed, episode_steps=STEPS)


@pytest.mark.parametrize(
  "name, overrides",
  [("TD3BC", {}), ("CRR", {}), ("CRR", {"crr_weight": "binary"}), ("CRR", {"backup": "sarsa"})],
)
def test_learner_steps_on_dm_control_data(point_mass, name, overrides):
  store = device_store(point_mass)
  spec = builders.EnvironmentSpec.from_environment(environment(0))
  builder = builders.builder_for(name, batch_size=16, hidden_sizes=(16,), updates_per_call=3, **overrides)
  networks = builder.make_networks(spec)
  learner = builder.make_learner(networks, spec)
  state = learner.init(jax.random.PRNGKey(0))
  for _ in range(2):
    state, metrics = learner.update(state, store)
  assert int(state.step) == 6
  assert {"loss", "critic_loss", "actor_loss", "q_mean"} <= set(metrics)
  assert all(np.isfinite(v) for v in metrics.values()), metrics


def experiment(name, data, workdir, **overrides):
  from rbve.experiments.config import ExperimentConfig

  return ExperimentConfig(
    agent=name,
    dataset=str(data),
    loader="rlu_control",
    task="control/point_mass/easy",
    task_kwargs={"episode_steps": 50},
    num_steps=40,
    eval_every=20,
    eval_episodes=1,
    seed=2,
    workdir=str(workdir),
    progress=False,
    tensorboard=False,
    print_evaluations=False,
    keep_checkpoints=3,
    agent_overrides={"updates_per_call": 10, "batch_size": 16, "hidden_sizes": [16], **overrides},
  )


@pytest.mark.parametrize("name", CONTINUOUS_AGENTS)
def test_run_experiment_resumes_bitwise_restores_and_evaluates_separately(point_mass, tmp_path, name):
  from rbve import io as rbve_io
  from rbve.commands import evaluator as evaluator_command
  from rbve.experiments import restore
  from rbve.experiments.run import run_experiment

  whole = run_experiment(experiment(name, point_mass, tmp_path / "whole"))
  paused = run_experiment(experiment(name, point_mass, tmp_path / "paused"), stop_after=20)
  assert not paused.completed
  resumed = run_experiment(experiment(name, point_mass, tmp_path / "paused"))
  assert resumed.resumed_from == 20 and resumed.completed
  assert same(resumed.state, whole.state) and resumed.evaluations == whole.evaluations

  record = restore.read_record(tmp_path / "whole")
  assert record["agent"]["head"] == agent_config(name).head and record["environment_spec"]["num_actions"] == 0
  restored = restore.restore_agent(tmp_path / "whole")
  assert restored.step == 40 and restored.config == agent_config(
    name, updates_per_call=10, batch_size=16, hidden_sizes=(16,)
  )
  assert same(restored.state, whole.state)
  action, _ = jax.jit(restored.policy)(restored.policy_params, jax.random.PRNGKey(0), np.zeros(4, np.float32))
  assert np.asarray(action).shape == (2,)

  parser = argparse.ArgumentParser()
  evaluator_command.add_arguments(parser)
  csv = tmp_path / "separate.csv"
  args = parser.parse_args(["--workdir", str(tmp_path / "whole"), "--once", "--csv", str(csv)])
  assert evaluator_command.run(args) == 0
  separate = rbve_io.read_csv(csv)
  in_run = rbve_io.read_csv(tmp_path / "whole" / "logs" / "eval.csv")
  assert [int(r["step"]) for r in separate] == [int(r["step"]) for r in in_run] == [20, 40]
  for a, b in zip(separate, in_run):
    assert float(a["mean_return"]) == float(b["mean_return"])


@pytest.mark.parametrize("name, calls, learning_rate", [("TD3BC", 10, 3e-4), ("CRR", 6, 1e-3)])
def test_learns_point_mass_well_above_random(point_mass, name, calls, learning_rate):
  # 64-64 networks, batch 64; CRR at lr 1e-3 (its 1e-4 needs more updates than a test affords).
  store = device_store(point_mass)
  spec = builders.EnvironmentSpec.from_environment(environment(0))
  builder = builders.builder_for(
    name, batch_size=64, hidden_sizes=(64, 64), updates_per_call=250, learning_rate=learning_rate
  )
  networks = builder.make_networks(spec)
  learner = builder.make_learner(networks, spec)
  state = learner.init(jax.random.PRNGKey(0))
  for _ in range(calls):
    state, _ = learner.update(state, store)
  params = learner.policy_params(state)
  trained = builder.make_actor(builder.make_policy(networks), environment).run_episodes(params, 3, seed=7)
  random = builder.make_actor(builder.make_policy(networks, epsilon=1.0), environment).run_episodes(params, 3, seed=7)
  print(name, trained.mean_return, "random", random.mean_return)
  assert trained.mean_return > max(10 * random.mean_return, 0.2 * STEPS), (trained.mean_return, random.mean_return)
