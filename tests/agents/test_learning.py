"""The generic learner: configs, loss composition, target and alpha schedules, K per call, seeds,
errors, policies."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from rbve.agents import losses
from rbve.agents.builders import AgentBuilder, EnvironmentSpec, builder_for
from rbve.agents.config import AGENTS, AgentConfig, agent_config, atari_config
from rbve.agents.learning import default_updates_per_call
from rbve.datasets.learner_data import stacked_batches
from rbve.errors import ConfigError, NonFiniteLossError
from rbve.types import Transitions

OBS_DIM, NUM_ACTIONS, SIZE = 4, 3, 40
SPEC = EnvironmentSpec((OBS_DIM,), np.dtype(np.float32), NUM_ACTIONS)
SMALL = dict(batch_size=8, rem_heads=3, iqn_num_online=4, iqn_num_target=4, iqn_num_policy=4)


class TinyStore(NamedTuple):
  """A device store stand-in: uniform sampling with replacement, jit-safe."""

  data: Transitions

  def sample(self, key, batch_size):
    index = jax.random.randint(key, (batch_size,), 0, self.data.action.shape[0])
    return jax.tree.map(lambda x: x[index], self.data)


def _transitions(size=SIZE, seed=0, reward_scale=1.0) -> Transitions:
  rng = np.random.default_rng(seed)
  f32 = np.float32
  return Transitions(
    observation=rng.normal(size=(size, OBS_DIM)).astype(f32),
    action=rng.integers(0, NUM_ACTIONS, size).astype(np.int32),
    reward=(reward_scale * rng.normal(size=size)).astype(f32),
    discount=np.where(rng.random(size) < 0.1, 0.0, 0.99).astype(f32),
    next_observation=rng.normal(size=(size, OBS_DIM)).astype(f32),
    next_action=rng.integers(0, NUM_ACTIONS, size).astype(np.int32),
    return_to_go=(3.0 * rng.normal(size=size)).astype(f32),
    episode_return=rng.normal(size=size).astype(f32),
  )


@pytest.fixture(scope="module")
def store():
  return TinyStore(jax.tree.map(jnp.asarray, _transitions()))


_CACHE = {}


def _learner(name, **overrides):
  """(learner, builder), cached per config: a Learner is pure, and reusing it reuses its compiled
  programs (compilation dominates this file's run time)."""
  key = (name, tuple(sorted(overrides.items())))
  if key not in _CACHE:
    builder = builder_for(name, **{**SMALL, **overrides})
    _CACHE[key] = (builder.make_learner(builder.make_networks(SPEC)), builder)
  return _CACHE[key]


_POLICIES = {}


def _policy(name, evaluation=True, epsilon=None, **overrides):
  key = (name, evaluation, epsilon, tuple(sorted(overrides.items())))
  if key not in _POLICIES:
    learner, builder = _learner(name, **overrides)
    _POLICIES[key] = jax.jit(builder.make_policy(learner.networks, evaluation, epsilon))
  return _POLICIES[key]


K = 3  # updates per call in most tests


def _with(t: Transitions, **fields) -> Transitions:
  """Transitions._replace (Transitions defines __len__, which NamedTuple._make trips over)."""
  return Transitions(*[fields.get(f, getattr(t, f)) for f in Transitions._fields])


def _leaves_equal(a, b):
  return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def _assert_trees_close(a, b, rtol=1e-6, atol=1e-7):
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)


# ---------------------------------------------------------------------------------- configs


def test_agents_and_family_parsing():
  assert AGENTS == ("B", "BR", "BRr", "Q", "QR", "QRr", "DDQN", "MC", "CQL", "REM", "BCQ", "BC", "IQN")
  brr = agent_config("BRr")
  assert (brr.backup, brr.ranking_coef, brr.reparametrized, brr.network_head) == ("sarsa", 0.05, True, "tanh")
  qr = agent_config("QR")
  assert (qr.backup, qr.ranking_coef, qr.reparametrized) == ("max", 0.05, False)
  qr_ = agent_config("Qr")  # a combination the paper does not name is a config line, not a file
  assert (qr_.backup, qr_.ranking_coef, qr_.reparametrized) == ("max", 0.0, True)
  assert agent_config("B").backup == "sarsa" and agent_config("Q").backup == "max"
  assert agent_config("DDQN").backup == "double_q" and agent_config("CQL").cql_coef == 0.01
  assert agent_config("BCQ").head == "bcq" and agent_config("BCQ").bcq_threshold == 0.3
  assert agent_config("BRr", n_step=5).n_step == 5
  cfg = AgentConfig()
  assert (cfg.learning_rate, cfg.batch_size, cfg.target_update_period, cfg.discount) == (1e-4, 128, 2500, 0.99)
  assert (cfg.alpha_batch_multiplier, cfg.alpha_lr_factor, cfg.ranking_margin, cfg.ranking_beta) == (4, 0.5, 0.05, 0.5)
  assert cfg.evaluation_epsilon == 0.4**8
  atari = atari_config("QRr")
  assert (
    atari.batch_size,
    atari.network,
    atari.target_update_period,
    atari.learning_rate,
    atari.discount,
    atari.frame_stack,
  ) == (256, "nature_dqn", 2500, 1e-4, 0.99, 4)
  assert atari_config("QRr", batch_size=32).batch_size == 32


def test_config_errors_name_the_fix():
  with pytest.raises(ConfigError, match="BRr.*DDQN.*IQN"):
    agent_config("BRR")
  with pytest.raises(ConfigError, match="unknown agent"):
    agent_config("dqn")
  with pytest.raises(ConfigError, match="unknown field.*learning_rate"):
    agent_config("B", learnin_rate=1e-3)
  with pytest.raises(ConfigError, match="backup must be one of"):
    agent_config("B", backup="expected_sarsa")
  with pytest.raises(ConfigError, match="batch_size must be a positive integer"):
    agent_config("B", batch_size=0)
  with pytest.raises(ConfigError, match="reparametrized=True needs head='q'"):
    agent_config("REM", reparametrized=True)
  with pytest.raises(ConfigError, match="discount"):
    agent_config("B", discount=1.5)


def test_default_updates_per_call():
  assert default_updates_per_call("nature_dqn", "cpu") == 1
  assert default_updates_per_call("nature_dqn", "gpu") > 1
  assert default_updates_per_call("mlp", "cpu") > 1


# ----------------------------------------------------------------------- init


@pytest.mark.parametrize("name", AGENTS + ("Qr",))
def test_init_run_op_by_op_equals_the_compiled_init_bit_for_bit(name):
  """Learner.init runs init_pure op by op (decision 0117): its state equals, bit for bit, each seed's
  row of init_seeds, the compiled (vmapped) init that a grid's members start from."""
  learner, _ = _learner(name, updates_per_call=K)
  key = jax.random.PRNGKey(7)
  eager = learner.init(key)
  seeds = learner.init_seeds(jnp.stack([key, jax.random.PRNGKey(3)]))
  assert jax.tree.structure(eager) == jax.tree.structure(seeds)
  for a, b in zip(jax.tree.leaves(eager), jax.tree.leaves(seeds)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[0])
  other = learner.init(jax.random.PRNGKey(3))
  for a, b in zip(jax.tree.leaves(other), jax.tree.leaves(seeds)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[1])


# ----------------------------------------------------------------------- every agent trains


@pytest.mark.parametrize("name", AGENTS + ("Qr",))
def test_each_agent_runs_with_finite_metrics(name, store):
  learner, builder = _learner(name, updates_per_call=K)
  state = learner.init(jax.random.PRNGKey(1))
  state, metrics = learner.update(state, store)
  assert int(state.step) == K
  assert all(np.isfinite(v) for v in metrics.values()), metrics
  cfg = learner.config
  expected = {"loss", "td_loss", "alpha"}
  if cfg.head != "bc":
    expected |= {"q_mean", "q_max", "action_gap", "ranking_violations", "behaviour_value_error"}
  if cfg.backup in ("sarsa", "max", "double_q"):
    expected.add("behaviour_td_error")
  parts = ["td_loss"] if cfg.backup != "none" else []
  if cfg.ranking_coef:
    expected |= {"ranking_loss", "ranking_at_guard", "ranking_weight_mean"}
    parts.append("ranking_loss")
  if cfg.reparametrized:
    expected |= {"alpha_loss", "alpha_reg_loss", "qhat_saturated", "qhat_abs_mean"}
  if cfg.cql_coef:
    expected.add("cql_loss")
    parts.append("cql_loss")
  if cfg.bc_coef:
    expected.add("bc_loss")
    parts.append("bc_loss")
  if len(parts) > 1:  # each part's share of the loss (K = 3: no gradient diagnostics)
    expected |= {f"{p}_share" for p in parts}
  assert set(metrics) == expected
  # Parameters moved, the target did not (period 2500).
  assert not _leaves_equal(state.params, state.target_params)
  # The evaluation policy acts on one observation.
  policy = _policy(name, updates_per_call=K)
  action, q = policy(learner.policy_params(state), jax.random.PRNGKey(2), np.zeros(OBS_DIM, np.float32))
  assert 0 <= int(action) < NUM_ACTIONS and np.isfinite(float(q))


# ---------------------------------------------------------------------- loss composition


def _fixed_batch(n, seed=3):
  return jax.tree.map(jnp.asarray, _transitions(n, seed))


def test_b_and_br_losses_are_the_sarsa_composition_by_hand():
  batch = _fixed_batch(8)
  key = jax.random.PRNGKey(0)
  for name in ("B", "BR"):
    learner, _ = _learner(name, updates_per_call=K)
    state = learner.init(jax.random.PRNGKey(4))
    # Make the target differ from the online network, as after a few thousand updates.
    target = jax.tree.map(lambda p: p + 0.1, state.params)
    state = state._replace(target_params=target)
    net = learner.networks

    def by_hand(params):
      q_tm1 = net.apply(params, batch.observation).values
      q_t = net.apply(target, batch.next_observation).values
      td = losses.sarsa_td_error(q_tm1, batch.action, batch.reward, batch.discount, q_t, batch.next_action)
      loss = jnp.mean(0.5 * td**2)
      if name == "BR":
        w = jnp.exp(jnp.minimum((batch.return_to_go - jnp.mean(batch.return_to_go)) / 0.5, 20.0))
        q_a = jnp.take_along_axis(q_tm1, batch.action[:, None], 1)
        hinge = jnp.maximum(q_tm1 - q_a + 0.05, 0.0) ** 2
        hinge = hinge * (1 - jax.nn.one_hot(batch.action, NUM_ACTIONS))
        loss = loss + 0.05 * jnp.mean(w * jnp.sum(hinge, -1))
      return loss

    loss, metrics = jax.jit(learner._loss)(state.params, state.log_alpha, target, state.target_log_alpha, batch, key)
    np.testing.assert_allclose(loss, jax.jit(by_hand)(state.params), rtol=1e-6)
    assert metrics["ranking_violations"] >= 0.0
    # One update applies Adam to the gradient of exactly that loss.
    new_state, _ = learner.update_batches(state, jax.tree.map(lambda x: x[None], batch))
    grads = jax.jit(jax.grad(by_hand))(state.params)
    updates, _ = optax.adam(1e-4).update(grads, optax.adam(1e-4).init(state.params))
    _assert_trees_close(new_state.params, optax.apply_updates(state.params, updates), rtol=1e-5, atol=1e-8)
    assert int(new_state.step) == 1 and float(new_state.log_alpha) == 0.0


def test_q_learning_family_uses_the_max_backup_ddqn_the_double():
  batch = _fixed_batch(8)
  for name, backup in (("Q", "max"), ("DDQN", "double_q")):
    learner, _ = _learner(name, updates_per_call=K)
    state = learner.init(jax.random.PRNGKey(5))
    target = jax.tree.map(lambda p: p * 0.5, state.params)
    net = learner.networks

    @jax.jit
    def by_hand(params):
      q_tm1 = net.apply(params, batch.observation).values
      q_t = net.apply(target, batch.next_observation).values
      if backup == "max":
        td = losses.q_learning_td_error(q_tm1, batch.action, batch.reward, batch.discount, q_t)
      else:
        q_online = net.apply(params, batch.next_observation).values
        td = losses.double_q_learning_td_error(q_tm1, batch.action, batch.reward, batch.discount, q_t, q_online)
      return jnp.mean(0.5 * td**2)

    loss, _ = jax.jit(learner._loss)(
      state.params, state.log_alpha, target, state.target_log_alpha, batch, jax.random.PRNGKey(0)
    )
    np.testing.assert_allclose(loss, by_hand(state.params), rtol=1e-6)


def test_sarsa_backups_leave_out_rows_without_a_dataset_next_action():
  """A row whose next action is the padding of a truncated end (next_action_valid False) adds no
  TD term to B (SARSA): the loss is the mean over the other rows, whatever that row holds. The max
  backup (Q) keeps every row."""
  key = jax.random.PRNGKey(0)
  for name, masked in (("B", True), ("BRr", True), ("Q", False)):
    learner, _ = _learner(name, updates_per_call=K)
    n = learner.sample_batch_size  # BRr: B2 = 4 B1 rows, the last 3 B1 only in alpha's stage
    batch = _fixed_batch(n)
    valid = np.ones(n, bool)
    valid[[6, 7, n - 1]] = False
    flagged = _with(batch, next_action_valid=jnp.asarray(valid))
    moved = _with(flagged, next_action=jnp.where(valid, flagged.next_action, (flagged.next_action + 1) % NUM_ACTIONS))
    state = learner.init(jax.random.PRNGKey(4))
    target = jax.tree.map(lambda p: p + 0.1, state.params)
    loss_fn = jax.jit(learner._loss)
    args = (state.params, state.log_alpha, target, state.target_log_alpha)
    _, plain = loss_fn(*args, batch, key)
    _, with_flag = loss_fn(*args, flagged, key)
    _, with_moved = loss_fn(*args, moved, key)
    if not masked:
      np.testing.assert_allclose(with_flag["td_loss"], plain["td_loss"], rtol=1e-6)
      continue
    for term in ("td_loss", "alpha_loss") if name == "BRr" else ("td_loss",):
      np.testing.assert_allclose(with_moved[term], with_flag[term], rtol=1e-6)
    assert abs(float(with_flag["td_loss"]) - float(plain["td_loss"])) > 1e-6
    if name == "B":  # by hand: the mean of 0.5 td^2 over the six rows with a target
      net = learner.networks
      q_tm1 = net.apply(state.params, batch.observation).values
      q_t = net.apply(target, batch.next_observation).values
      td = losses.sarsa_td_error(q_tm1, batch.action, batch.reward, batch.discount, q_t, batch.next_action)
      np.testing.assert_allclose(with_flag["td_loss"], jnp.mean(0.5 * td[:6] ** 2), rtol=1e-5)


# ------------------------------------------------------------- target and alpha schedules


def test_target_params_change_exactly_at_the_period(store):
  learner, _ = _learner("B", target_update_period=5, updates_per_call=1)
  state = learner.init(jax.random.PRNGKey(6))
  initial = state.target_params
  for step in range(1, 11):
    before = state
    state, _ = learner.update(state, store)
    if step % 5:
      assert _leaves_equal(state.target_params, before.target_params), step
      assert not _leaves_equal(state.target_params, state.params), step
    else:
      assert _leaves_equal(state.target_params, state.params), step
      assert not _leaves_equal(state.target_params, before.target_params), step
  assert not _leaves_equal(state.target_params, initial)


def test_reparametrised_alpha_two_stage_update(store):
  learner, _ = _learner("BRr", target_update_period=4, updates_per_call=1)
  cfg = learner.config
  assert learner.sample_batch_size == 4 * cfg.batch_size == 32
  state = learner.init(jax.random.PRNGKey(7))
  assert float(jnp.exp(state.log_alpha)) == 1.0  # alpha starts at 1

  # alpha's gradient comes from all B2 rows, theta's only from the first B1 rows.
  batch = _fixed_batch(32)
  other = _with(batch, reward=batch.reward.at[8:].add(5.0), return_to_go=batch.return_to_go.at[8:].add(-5.0))
  grad = jax.jit(jax.grad(learner._loss, argnums=(0, 1), has_aux=True))
  args = (state.target_params, state.target_log_alpha)
  (g_theta, g_rho), _ = grad(state.params, state.log_alpha, *args, batch, jax.random.PRNGKey(0))
  (g_theta2, g_rho2), _ = grad(state.params, state.log_alpha, *args, other, jax.random.PRNGKey(0))
  _assert_trees_close(g_theta, g_theta2, rtol=1e-6, atol=1e-9)
  assert abs(float(g_rho) - float(g_rho2)) > 1e-3
  assert float(g_rho) != 0.0

  # First Adam step: |d theta| = eta1 = 1e-4 per moved weight, |d rho| = eta1 * 1/2 * sqrt(1/4).
  new, _ = learner.update_batches(state, jax.tree.map(lambda x: x[None], batch))
  d_rho = abs(float(new.log_alpha - state.log_alpha))
  np.testing.assert_allclose(d_rho, 1e-4 * 0.5 * 0.5, rtol=1e-3)
  d_theta = np.concatenate(
    [np.abs(np.ravel(a - b)) for a, b in zip(jax.tree.leaves(new.params), jax.tree.leaves(state.params))]
  )
  np.testing.assert_allclose(d_theta.max(), 1e-4, rtol=1e-3)
  assert float(new.target_log_alpha) == 0.0

  # The target alpha follows alpha exactly at target updates, and only then.
  for step in range(1, 9):
    before = state
    state, _ = learner.update(state, store)
    assert float(state.log_alpha) != float(before.log_alpha)
    if step % 4:
      assert float(state.target_log_alpha) == float(before.target_log_alpha)
    else:
      assert float(state.target_log_alpha) == float(state.log_alpha)
  assert float(state.target_log_alpha) != 0.0


def test_alpha_gradient_mode_scales_the_gradient_not_the_step():
  learner, _ = _learner("QRr", alpha_factor_mode="gradient", updates_per_call=K)
  state = learner.init(jax.random.PRNGKey(8))
  new, _ = learner.update_batches(state, jax.tree.map(lambda x: x[None], _fixed_batch(32)))
  # Adam normalises a constant factor away: the first step is eta1 * 1/2.
  np.testing.assert_allclose(abs(float(new.log_alpha)), 1e-4 * 0.5, rtol=1e-3)


# --------------------------------------------------------- K per call, seeds, determinism


def test_k_updates_per_call_equal_k_single_calls(store):
  many, _ = _learner("BR", updates_per_call=K)
  one, _ = _learner("BR", updates_per_call=1)
  key = jax.random.PRNGKey(9)
  s_many, m_many = many.update(many.init(key), store)
  s_one = one.init(key)
  singles = []
  for _ in range(K):
    s_one, m = one.update(s_one, store)
    singles.append(m)
  _assert_trees_close(s_many, s_one)
  for k in m_many:
    np.testing.assert_allclose(m_many[k], np.mean([m[k] for m in singles]), rtol=1e-5, atol=1e-7)
  # Streamed batches: update_batches on the batches the store would have drawn gives the same.
  batches, rng = [], many.init(key).rng
  for _ in range(K):
    rng, k_sample, _ = jax.random.split(rng, 3)
    batches.append(store.sample(k_sample, many.sample_batch_size))
  stacked = next(stacked_batches(iter(batches), K))
  s_streamed, _ = many.update_batches(many.init(key), stacked)
  _assert_trees_close(s_streamed, s_many)


def test_vmapped_seeds_equal_sequential_runs(store):
  learner, _ = _learner("QRr", updates_per_call=K)
  keys = jax.random.split(jax.random.PRNGKey(10), 3)
  states = learner.init_seeds(keys)
  assert states.step.shape == (3,)
  states, metrics = learner.update_seeds(states, store)
  states, metrics = learner.update_seeds(states, store)
  assert metrics["loss"].shape == (3,)
  for i in range(3):
    s = learner.init(keys[i])
    s, _ = learner.update(s, store)
    s, m = learner.update(s, store)
    _assert_trees_close(jax.tree.map(lambda x: x[i], states), s, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(metrics["loss"][i], m["loss"], rtol=1e-5)
  # Seeds differ from each other.
  assert not np.allclose(metrics["loss"][0], metrics["loss"][1])
  # One dataset per seed (the paper's protocol): stacked stores, seed i samples only store i.
  stores = [TinyStore(jax.tree.map(jnp.asarray, _transitions(seed=20 + i))) for i in range(3)]
  states, _ = learner.update_seeds(learner.init_seeds(keys), learner.stack_stores(stores), stacked_store=True)
  for i in (0, 2):
    s, _ = learner.update(learner.init(keys[i]), stores[i])
    _assert_trees_close(jax.tree.map(lambda x: x[i], states), s, rtol=1e-5, atol=1e-7)


def test_same_seed_same_numbers(store):
  results = []
  learner, _ = _learner("CQL", updates_per_call=K)
  for _ in range(2):
    state = learner.init(jax.random.PRNGKey(11))
    state, metrics = learner.update(state, store)
    state, metrics = learner.update(state, store)
    results.append((state, metrics))
  assert _leaves_equal(results[0][0], results[1][0])
  assert results[0][1] == results[1][1]
  other, _ = learner.update(learner.init(jax.random.PRNGKey(12)), store)
  assert not _leaves_equal(other.params, results[0][0].params)


# ------------------------------------------------------------------------------ errors


def test_non_finite_loss_stops_the_run():
  learner, _ = _learner("BR", updates_per_call=K)
  state = learner.init(jax.random.PRNGKey(13))
  batches = jax.tree.map(lambda x: jnp.stack([x] * K), _fixed_batch(8))
  poisoned = _with(batches, reward=batches.reward.at[1, 2].set(jnp.inf))
  with pytest.raises(NonFiniteLossError, match=r"agent BR: .*update step 2: td_loss"):
    learner.update_batches(state, poisoned)
  # The same through the store path, and for vmapped seeds.
  data = _transitions()
  data = _with(data, reward=np.full_like(data.reward, np.inf))
  bad_store = TinyStore(jax.tree.map(jnp.asarray, data))
  with pytest.raises(NonFiniteLossError, match="update step 1"):
    learner.update(state, bad_store)
  states = learner.init_seeds(jax.random.split(jax.random.PRNGKey(0), 2))
  with pytest.raises(NonFiniteLossError, match="seed index 0"):
    learner.update_seeds(states, bad_store)


def test_update_batches_checks_the_batch_shape():
  learner, _ = _learner("BRr", updates_per_call=K)
  with pytest.raises(ConfigError, match="sample_batch_size = 32"):
    learner.update_batches(learner.init(jax.random.PRNGKey(0)), jax.tree.map(lambda x: x[None], _fixed_batch(8)))


# ------------------------------------------------------------------------ builder, policy


def test_policy_values_per_head():
  obs = np.linspace(-1, 1, OBS_DIM).astype(np.float32)
  key = jax.random.PRNGKey(0)
  # tanh head: q_of_action = alpha * Qhat.
  learner, builder = _learner("QRr", updates_per_call=K)
  state = learner.init(key)
  params = learner.policy_params(state)._replace(log_alpha=jnp.log(3.0))
  action, q = _policy("QRr", False, updates_per_call=K)(params, key, obs)
  qhat = jax.jit(learner.networks.apply)(state.params, obs[None]).values[0]
  assert int(action) == int(jnp.argmax(qhat))
  np.testing.assert_allclose(float(q), 3.0 * float(qhat[int(action)]), rtol=1e-6)
  # epsilon = 1: uniformly random actions.
  rand = _policy("QRr", True, 1.0, updates_per_call=K)
  actions = {int(rand(params, jax.random.PRNGKey(i), obs)[0]) for i in range(40)}
  assert actions == set(range(NUM_ACTIONS))
  # BCQ: argmax of Q over the actions the BC head allows.
  learner, builder = _learner("BCQ", updates_per_call=K)
  state = learner.init(key)
  out = jax.jit(learner.networks.apply)(state.params, obs[None])
  expected = losses.bcq_greedy_actions(out.values, out.logits, 0.3)[0]
  action, q = _policy("BCQ", False, updates_per_call=K)(learner.policy_params(state), key, obs)
  assert int(action) == int(expected)
  np.testing.assert_allclose(float(q), float(out.values[0, int(expected)]), rtol=1e-6)
  # REM: mean over heads.
  learner, builder = _learner("REM", updates_per_call=K)
  state = learner.init(key)
  heads = jax.jit(learner.networks.apply)(state.params, obs[None]).values[0]
  action, q = _policy("REM", False, updates_per_call=K)(learner.policy_params(state), key, obs)
  np.testing.assert_allclose(float(q), float(jnp.max(jnp.mean(heads, 0))), rtol=1e-6)


def test_environment_spec_helpers():
  import dm_env
  from dm_env import specs

  class Env(dm_env.Environment):
    def reset(self):
      return dm_env.restart(np.zeros((2, 3), np.float32))

    def step(self, action):
      return dm_env.termination(0.0, np.zeros((2, 3), np.float32))

    def observation_spec(self):
      return specs.Array((2, 3), np.float32)

    def action_spec(self):
      return specs.DiscreteArray(5)

  assert EnvironmentSpec.from_environment(Env()) == EnvironmentSpec((2, 3), np.dtype(np.float32), 5)
  spec = EnvironmentSpec.from_store(_transitions())
  assert spec == EnvironmentSpec((OBS_DIM,), np.dtype(np.float32), NUM_ACTIONS)
  with pytest.raises(ConfigError, match="AgentConfig"):
    AgentBuilder("BRr")
