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
