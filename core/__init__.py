"""rbve: Regularized Behavior Value Estimation and offline-RL baselines in JAX/Haiku.

Layers, each importing only those before it (checked by `.ci/layers`; docs/architecture.md):
  rbve.errors, rbve.types, rbve.overrides, rbve.io, rbve.caching  errors, batch types, small helpers
  rbve.jax_runtime   process-wide JAX settings (CPU threefry lowering, persistent XLA cache)
  rbve.environments  bsuite, Atari, memory testbed and DMLab environments by task name
  rbve.datasets      RLDS reading/writing, episode -> transition transforms, stores, streams, generators
  rbve.agents        losses (pure functions), networks, the generic learner, actors, builders
  rbve.experiments   the runtime: ExperimentConfig, the training loop, checkpointing, logging
  rbve.launch        where a run or sweep executes: one process, learner + evaluator, Ray
  rbve.studies       the paper's studies and tables (bsuite study, Atari table, analyses, demo)
  rbve.commands, rbve.cli  the command line
"""

__version__ = "0.1.0"


def load_policy(run, step=None):
  """The policy of a trained run (rbve.experiments.policy.load_policy): act, values, and with
  rbve.rollout a dm_env or gymnasium environment played; docs/policies.md."""
  return _policy_module().load_policy(run, step)


def rollout(policy, environment, episodes=1, **kwargs):
  """rbve.experiments.policy.rollout: `episodes` episodes of a loaded policy in a dm_env or gymnasium env."""
  return _policy_module().rollout(policy, environment, episodes, **kwargs)


def _policy_module():
  # A facade resolved when called: the top package is imported by every layer (for __version__), so it
  # names the policy module by string and no layer comes to depend on the runtime through it.
  import importlib

  return importlib.import_module("rbve.experiments.policy")
