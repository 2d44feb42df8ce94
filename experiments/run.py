"""`run_experiment(config)`: train one agent offline; evaluate, log, checkpoint and resume exactly.

A single run is a plan with one member (rbve.experiments.plan): `run_experiment(config)` is
`execute(prepare(config))[0]`. The loop, with K = updates_per_call learner updates per compiled call:

  state = restore(latest checkpoint) or learner.init(PRNGKey(seed))
  while step < num_steps:
    state, metrics = learner.update(state, store)          # K updates, sampling inside jit
    step += K
    every log_every:        a train.csv row (the call's metrics, averaged over its K updates)
    every eval_every / end: evaluate -> an eval.csv row (mean return, over-estimation error, ...)
    every checkpoint_every / end: checkpoint {learner state} + {step, evaluations, CSV rows}

Exact resume: all training randomness lives in the learner state (its rng is split inside each
update), and evaluation `s` uses keys and an environment seeded only by (seed, s). A run killed at
any moment and started again with the same config and workdir restores its newest checkpoint, drops
the CSV rows written after it, and repeats the same updates: final parameters, evaluation history
and CSV rows equal those of a run never interrupted (wall-clock figures go to timing.csv and
TensorBoard only).

Files under `workdir`: run.json (the run record, written at the start: the resolved agent config,
environment spec, data and evaluation settings; see restore.py), checkpoints/ckpt_<step>/ (see
checkpointing.py), logs/{train,eval,timing}.csv, logs/tensorboard/ (events), experiment.json (the
final summary, written when the run completes).
"""

from __future__ import annotations

from typing import Sequence

from rbve.experiments.config import ExperimentConfig
from rbve.experiments.plan import RESULT_FILE, Callback, ExperimentResult, execute, prepare

__all__ = ["RESULT_FILE", "ExperimentResult", "run_experiment"]


def run_experiment(
  config: ExperimentConfig,
  *,
  stop_after: int | None = None,
  callbacks: Sequence[Callback] = (),
) -> ExperimentResult:
  """Trains `config.agent` on the dataset, evaluating, logging and checkpointing; resumes if it can.

  Args:
    config: the run.
    stop_after: pause once at least this many updates are done (checkpointing there); the same call
      without it later continues the run. For tests and time-sliced schedulers.
    callbacks: called as callback(step, learner_state) after each compiled call's logging,
      evaluation and checkpointing (raising from one aborts the run as a kill would).
  """
  return execute(prepare(config), stop_after=stop_after, callbacks=callbacks)[0]
