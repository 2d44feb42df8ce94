"""A run is a plan (rbve.experiments.plan): traced hyperparameters in the Learner, a plan of seeds x
learning rates x ranking coefficients equal to the same runs one by one, every member a run of its own
(record, checkpoints, restore), exact resume."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from rbve.agents import builders
from rbve.agents.config import agent_config
from rbve.agents.learning import Learner
from rbve.datasets import device_store, write_rlds
from rbve.datasets.rlds_reader import Episodes
from rbve.datasets.rlds_writer import episode_from_steps
from rbve.datasets.store import TransitionStore
from rbve.environments import bsuite_envs
from rbve.errors import ConfigError
from rbve.experiments import checkpointing, data, evaluation, plan, restore
from rbve.experiments.config import ExperimentConfig
from rbve.experiments.run import run_experiment
from rbve.types import Transitions

# Grid against one by one: the batched (vmapped) matrix products round differently from single
# ones, so parameters agree to float32 rounding accumulated over the updates.
PARAM_ATOL = 1e-5  # measured at most 9e-8 after 300 updates (CPU)


def write_catch_dataset(path, episodes: int, seed: int):
  """Real bsuite catch played with uniform random actions, written as RLDS."""
  env = bsuite_envs.make_environment("catch", seed=seed)
  rng = np.random.default_rng(seed)
  out = []
  for e in range(episodes):
    ts = env.reset()
    obs, actions, rewards, discounts = [ts.observation], [], [], []
    while not ts.last():
      a = int(rng.integers(3))
      ts = env.step(a)
      obs.append(ts.observation)
      actions.append(a)
      rewards.append(float(ts.reward))
      discounts.append(float(ts.discount))
    out.append(episode_from_steps(obs, actions, rewards, discounts, episode_id=np.int64(e)))
  return write_rlds(
    path,
    out,
    observation=((50,), np.float32),
    action=np.int64,
    reward=np.float32,
    discount=np.float32,
    episode_metadata={"episode_id": np.int64, "episode_return": np.float32},
    metadata={"task": "catch", "num_actions": 3, "behaviour": "uniform"},
    name="test_catch",
  )


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
  root = tmp_path_factory.mktemp("grid_data")
  # different sizes: the grid pads them to one shape
  return {0: str(write_catch_dataset(root / "s0", 40, 0)), 1: str(write_catch_dataset(root / "s1", 50, 1))}


def config(datasets, seed, lr, coef, workdir=None, **changes):
  base = dict(
    agent="BR",
    dataset=datasets[seed],
    task="catch",
    num_steps=300,
    eval_every=300,
    eval_episodes=6,
    eval_envs=2,
    log_every=100,
    checkpoint_every=100,
    seed=seed,
    progress=False,
    print_evaluations=False,
    tensorboard=False,
    eval_backend="jax",
    workdir=None if workdir is None else str(workdir),
    agent_overrides={
      "updates_per_call": 100,
      "target_update_period": 150,
      "batch_size": 32,
      "learning_rate": lr,
      "ranking_coef": coef,
    },
  )
  base.update(changes)
  return ExperimentConfig(**base)


def grid_configs(datasets, root=None):
  return [
    config(datasets, s, lr, c, None if root is None else root / f"s{s}_lr{lr}_c{c}")
    for s in (0, 1)
    for lr in (3e-4, 1e-3)
    for c in (0.1, 1.0)
  ]


def test_traced_hyperparameters_of_a_single_point_change_no_number():
  cfg = agent_config("BR", batch_size=16, updates_per_call=5, target_update_period=3)
  spec = builders.EnvironmentSpec((4,), np.dtype(np.float32), 3)
  builder = builders.AgentBuilder(cfg)
  nets = builder.make_networks(spec)
  plain = builder.make_learner(nets, spec)
  traced = Learner(nets, cfg, loss=builder.head.make_loss(cfg), traced=("learning_rate", "ranking_coef"))
  rng = np.random.default_rng(0)
  k, b = 5, cfg.sample_batch_size
  batches = Transitions(
    observation=rng.normal(size=(k, b, 4)).astype(np.float32),
    action=rng.integers(3, size=(k, b)),
    reward=rng.normal(size=(k, b)).astype(np.float32),
    discount=np.full((k, b), 0.99, np.float32),
    next_observation=rng.normal(size=(k, b, 4)).astype(np.float32),
    next_action=rng.integers(3, size=(k, b)),
    return_to_go=rng.normal(size=(k, b)).astype(np.float32),
    episode_return=rng.normal(size=(k, b)).astype(np.float32),
  )
  key = jax.random.PRNGKey(3)
  s_plain, m_plain = plain.update_batches(plain.init(key), batches)
  s0 = traced.with_hyperparams(traced.init(key), {"learning_rate": cfg.learning_rate, "ranking_coef": cfg.ranking_coef})
  s_traced, m_traced = traced.update_batches(s0, batches)
  assert m_plain == m_traced
  for a, b_ in zip(jax.tree.leaves(s_plain.params), jax.tree.leaves(s_traced.params)):
    np.testing.assert_array_equal(a, b_)
  # another coefficient in the state is another loss
  s1 = traced.with_hyperparams(s0, {"ranking_coef": 2.0 * cfg.ranking_coef})
  _, m1 = traced.update_batches(s1, batches)
  assert m1["loss"] != m_traced["loss"]
  assert float(traced.hyperparams(s1)["ranking_coef"]) == np.float32(2.0 * cfg.ranking_coef)
  with pytest.raises(ConfigError, match="cql_coef"):
    Learner(nets, cfg, loss=builder.head.make_loss(cfg), traced=("cql_coef",))


def _stacked_params(results):
  return jax.tree.map(lambda *xs: np.stack(xs), *[r.state.params for r in results])


def test_a_plan_equals_its_runs_one_by_one_and_resumes_exactly(datasets, tmp_path):
  configs = grid_configs(datasets)
  assert plan.plan_groups(configs) == [list(range(8))]
  prepared = plan.prepare(configs)
  assert prepared.traced == ("learning_rate", "ranking_coef") and prepared.stacked
  whole = plan.execute(prepared)
  assert all(r.final_step == 300 and r.completed for r in whole)
  # the hyperparameters live in every member's state
  np.testing.assert_allclose(
    [float(r.state.opt_state.hyperparams["learning_rate"]) for r in whole], [3e-4, 3e-4, 1e-3, 1e-3] * 2, rtol=1e-6
  )
  for i in (0, 7):  # two corners of the grid one by one (each its own compile)
    alone = run_experiment(configs[i])
    for a, b in zip(jax.tree.leaves(alone.state.params), jax.tree.leaves(whole[i].state.params)):
      np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=PARAM_ATOL)
    got, want = whole[i].evaluations[-1], alone.evaluations[-1]
    assert got["step"] == want["step"] == 300
    assert got["mean_return"] == want["mean_return"]  # catch: the same episodes
    np.testing.assert_allclose(got["value_error"], want["value_error"], atol=1e-3)
  # different hyperparameters trained differently
  p = np.asarray(jax.tree.leaves(_stacked_params(whole))[0])
  assert not np.allclose(p[0], p[1]) and not np.allclose(p[0], p[2])

  # every member checkpointed in its own workdir and resumed: the same states and rows as uninterrupted
  runs = grid_configs(datasets, tmp_path / "runs")
  paused = plan.run(runs, stop_after=200)
  assert all(not r.completed and r.final_step == 200 for r in paused)
  resumed = plan.run(runs)
  assert all(r.final_step == 300 and r.completed and r.resumed_from == 200 for r in resumed)
  for a, b in zip(whole, resumed):
    for x, y in zip(jax.tree.leaves(a.state), jax.tree.leaves(b.state)):
      np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  assert [r.evaluations for r in resumed] == [r.evaluations for r in whole]
  member = tmp_path / "runs/s1_lr0.001_c1.0"
  rows = (member / "logs/train.csv").read_text().splitlines()
  assert [r.split(",")[0] for r in rows[1:]] == ["100", "200", "300"]
  assert (member / "experiment.json").is_file()
  # a member is a run: its record names what its learner traced, restore_agent rebuilds it alone
  record = restore.read_record(member)
  assert record["version"] == 2 and record["training"]["traced"] == ["learning_rate", "ranking_coef"]
  assert record["agent"]["learning_rate"] == 1e-3 and record["agent"]["ranking_coef"] == 1.0
  restored = restore.restore_agent(member)
  assert restored.step == 300
  for x, y in zip(jax.tree.leaves(restored.state), jax.tree.leaves(resumed[7].state)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  # its evaluation at the final step, done again from the checkpoint, gives the recorded row
  actor = evaluation.evaluation_actor(
    restored.builder, restored.policy, ("catch", "{}"), None, backend="jax", task="catch"
  )
  again = evaluation.evaluation_row(actor, restored.policy_params, 300, seed=1, episodes=6, envs=2)
  assert again["mean_return"] == resumed[7].evaluations[-1]["mean_return"]
  with pytest.raises(ConfigError, match="plan_groups"):
    plan.run([configs[0], configs[1].replace(eval_episodes=3)])
  with pytest.raises(ConfigError, match="different configuration"):
    plan.run([c.replace(num_steps=300, eval_episodes=4) for c in runs])


def test_a_plan_killed_between_members_checkpoints_resumes_from_their_common_step(datasets, tmp_path):
  runs = [config(datasets, s, 1e-3, 0.5, tmp_path / f"s{s}") for s in (0, 1)]
  whole = plan.run([c.replace(workdir=None) for c in runs])
  plan.run(runs, stop_after=200)
  # as if killed after member 0 wrote step 200 and before member 1 did
  shutil = __import__("shutil")
  shutil.rmtree(checkpointing.checkpoint_path(tmp_path / "s1/checkpoints", 200))
  resumed = plan.run(runs)
  assert [r.resumed_from for r in resumed] == [100, 100]
  for a, b in zip(whole, resumed):
    assert a.evaluations == b.evaluations
    for x, y in zip(jax.tree.leaves(a.state), jax.tree.leaves(b.state)):
      np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_zero_coefficient_cannot_be_traced(datasets):
  with pytest.raises(ConfigError, match="ranking_coef = 0"):
    plan.prepare([config(datasets, 0, 1e-3, 0.5), config(datasets, 0, 1e-3, 0.0)])


def test_a_plan_evaluating_in_python_gives_the_in_graph_rows_on_catch(datasets):
  configs = [config(datasets, s, 1e-3, 0.5, num_steps=200, eval_every=100) for s in (0, 1)]
  jax_rows = [r.evaluations for r in plan.run(configs)]
  py_rows = [r.evaluations for r in plan.run([c.replace(eval_backend="python") for c in configs])]
  assert [[e["step"] for e in r] for r in py_rows] == [[100, 200]] * 2
  assert py_rows == jax_rows


def test_a_fused_plan_gives_the_jax_plans_rows(datasets, tmp_path):
  """eval_backend 'jax-fused': every member's K updates before an evaluation and the vmapped evaluation
  in one compiled call; the rows of the plan that dispatches them separately, and an exact resume."""
  configs = [config(datasets, s, 1e-3, 0.5, num_steps=300, eval_every=100) for s in (0, 1)]
  jax_runs = plan.run(configs)
  fused = [c.replace(eval_backend="jax-fused") for c in configs]
  fused_runs = plan.run(fused)
  assert any(key[0] == "fused" for key in evaluation._GRID.keys())  # the fused program ran
  for a, b in zip(jax_runs, fused_runs):
    assert [e["step"] for e in b.evaluations] == [100, 200, 300]
    assert [e["mean_return"] for e in a.evaluations] == [e["mean_return"] for e in b.evaluations]
    for ea, eb in zip(a.evaluations, b.evaluations):
      for k in ea:
        np.testing.assert_allclose(ea[k], eb[k], rtol=1e-5, atol=1e-6, err_msg=k)
  fused = [c.replace(workdir=str(tmp_path / f"s{c.seed}")) for c in fused]
  assert not plan.run(fused, stop_after=200)[0].completed
  resumed = plan.run(fused)
  assert [r.evaluations for r in resumed] == [r.evaluations for r in fused_runs]


def test_bucketed_padding_shares_a_program_across_dataset_sizes_and_samples_the_same():
  assert [data.bucket_size(n) for n in (0, 1, 2, 3, 1024, 1025, 2047)] == [1, 1, 2, 4, 1024, 2048, 2048]
  assert all(n <= data.bucket_size(n) < 2 * n for n in range(1, 5000))
  rng = np.random.default_rng(0)

  def store(n):  # one episode of n transitions with random observations, rewards and actions
    obs = list(rng.normal(size=(n + 1, 4)).astype(np.float32))
    steps = episode_from_steps(obs, rng.integers(3, size=n).tolist(), rng.normal(size=n).tolist(), [1.0] * n)
    return device_store(TransitionStore.from_episodes(Episodes.concatenate("random", [steps]), num_actions=3))

  a, b, c = store(1100), store(1500), store(2000)
  one, two = data.stack_stores([a, b]), data.stack_stores([b, c])
  assert jax.tree.map(np.shape, one.base) == jax.tree.map(np.shape, two.base)  # one compiled program for both
  exact = data.stack_stores([a, b], bucket=False)
  key = jax.random.PRNGKey(3)
  for padded in (one, exact):  # each run samples its own first count transitions, padded or not
    np.testing.assert_array_equal(np.asarray(padded.count), [1100, 1500])
  sample = lambda s: jax.vmap(lambda base, n: data.PaddedStore(base, n).sample(key, 64))(s.base, s.count)
  for x, y in zip(jax.tree.leaves(sample(one)), jax.tree.leaves(sample(exact))):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
