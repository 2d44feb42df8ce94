"""Sweep grids of the bsuite study (appendix D.1) and a stable id for every run.

A sweep is methods x hyperparameter grid x datasets x seeds:
  grid(method) = {learning rate} x {the method's regularisation coefficient} (lr alone if none)
  datasets     = {task} x {epsilon} (appendix C.1: cartpole, catch, mountain_car; epsilon 0 ... 0.5)
  seeds        = the behaviour seeds that generated the datasets (D.1 step 2); a run's training
                 seed is the same number, so a cell (method, setting, task, epsilon) has one run
                 per seed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from typing import Any, ClassVar, Iterable, Sequence

from rbve import errors

TASKS: tuple[str, ...] = ("cartpole", "catch", "mountain_car")
EPSILONS: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)
SEEDS: tuple[int, ...] = (0, 1, 2, 3, 4)
MAIN_METHODS: tuple[str, ...] = ("DDQN", "BCQ", "REM", "CQL", "BRr", "QRr")
ABLATIONS: tuple[str, ...] = ("B", "BR", "QR", "BC", "MC")
METHODS: tuple[str, ...] = MAIN_METHODS + ABLATIONS
LEARNING_RATES: tuple[float, ...] = (8e-5, 1e-4, 3e-4)
COEFFICIENTS: tuple[float, ...] = (0.005, 0.01, 0.05, 0.1, 1.0)

# The AgentConfig field a method's regularisation coefficient sets (methods without one are absent).
# BCQ's only regularising knob is the action-filter threshold tau (a ratio of BC probabilities in
# [0, 1]); it is swept over the same values: 0.005 is nearly unconstrained, 1 keeps the BC argmax.
COEFFICIENT_FIELD: dict[str, str] = {
  "BR": "ranking_coef",
  "BRr": "ranking_coef",
  "QR": "ranking_coef",
  "QRr": "ranking_coef",
  "CQL": "cql_coef",
  "BCQ": "bcq_threshold",
}


@dataclasses.dataclass(frozen=True)
class Preset:
  """What a study runs and for how long: `paper` is appendix D.1 / table 4, `reduced` fits 2 cores.

  score_window: the protocol score is the mean evaluation return over the evaluations in the final
  `score_window` share of training (D.1.1: the average of the evaluations at the end of training).
  dataset_fraction: share of the generated experience kept (appendix C.1 subsamples to 10%).
  dataset_episodes: episodes of online training recorded per dataset; None uses the paper's counts.
  """

  name: str
  num_steps: int
  batch_size: int = 128
  eval_every: int = 20_000
  eval_episodes: int = 10
  score_window: float = 0.1
  tasks: tuple[str, ...] = TASKS
  epsilons: tuple[float, ...] = EPSILONS
  seeds: tuple[int, ...] = SEEDS
  methods: tuple[str, ...] = METHODS
  learning_rates: tuple[float, ...] = LEARNING_RATES
  coefficients: tuple[float, ...] = COEFFICIENTS
  dataset_fraction: float = 0.1
  dataset_episodes: dict[str, int] | None = None

  def replace(self, **changes: Any) -> "Preset":
    return dataclasses.replace(self, **changes)


PAPER = Preset(name="paper", num_steps=2_000_000, batch_size=128, eval_every=20_000, eval_episodes=10)

# 2 CPU cores, under an hour: 3 tasks x 3 noise levels x 2 seeds, one learning rate (the paper's
# chosen 1e-4, appendix D) and the paper's chosen coefficients (ranking 0.05, CQL 0.01, BCQ
# threshold 0.3), 5,000 updates per run evaluated at 2,500 and 5,000 (5 episodes each), small
# datasets (all episodes of a short online run). A point on the protocol's curve, not the paper's
# numbers.
REDUCED = Preset(
  name="reduced",
  num_steps=5_000,
  batch_size=128,
  eval_every=2_500,
  eval_episodes=5,
  score_window=0.5,
  epsilons=(0.0, 0.2, 0.4),
  seeds=(0, 1),
  learning_rates=(1e-4,),
  coefficients=(0.05,),
  dataset_fraction=1.0,
  dataset_episodes={"cartpole": 60, "catch": 200, "mountain_car": 20},
)

# About two hours on 2 CPU cores with the compiled path (`--fuse --eval-backend jax --launcher ray`):
# the main methods plus B and BR, all three tasks on the paper's datasets (appendix C.1: the paper's
# episode counts, 10% kept), epsilon 0, 0.2, 0.4, 3 seeds, the paper's chosen settings (lr 1e-4,
# ranking 0.05, CQL 0.01, BCQ threshold 0.3), 100,000 updates per run (a twentieth of the paper's),
# evaluated every 5,000 with 10 episodes, scored on the final 10% as the paper does
# (docs/decisions/0111-medium-preset.md).
MEDIUM = Preset(
  name="medium",
  num_steps=100_000,
  batch_size=128,
  eval_every=5_000,
  eval_episodes=10,
  score_window=0.1,
  epsilons=(0.0, 0.2, 0.4),
  seeds=(0, 1, 2),
  methods=MAIN_METHODS + ("B", "BR"),
  learning_rates=(1e-4,),
  coefficients=(0.05,),
)

# Hyperparameter selection under an evaluation budget (rbve.studies.selection; docs/decisions/0121): each
# method's paper grid (appendix D: learning rates x its coefficients), 3 seeds, the three tasks at one noise
# level (0.2), the paper's datasets, every run's final policy over 100 episodes: 756 runs of 10,000 updates,
# evaluated every 2,500 and scored on the final quarter (the evaluations at 7,500 and 10,000). Measured on 2
# cores: the 756 runs in 38 min, the 9 datasets in about 15 min, FQE's post-pass (--select fqe --fqe-steps
# 2000, one run after another in one process) about 6 s per run, 75 min; about 2 h 10 min in all, inside
# the three hours it was sized for (docs/reproducing.md#selection-under-an-evaluation-budget-selection-preset).
SELECTION = Preset(
  name="selection",
  num_steps=10_000,
  batch_size=128,
  eval_every=2_500,
  eval_episodes=10,
  score_window=0.25,
  epsilons=(0.2,),
  seeds=(0, 1, 2),
  methods=("DDQN", "BCQ", "REM", "CQL", "BRr", "QRr", "B", "BR"),
)

# Coefficient per method where a preset fixes a single one (the paper's tuned values, appendix D).
SINGLE_COEFFICIENT: dict[str, float] = {"CQL": 0.01, "BCQ": 0.3}

PRESETS: dict[str, Preset] = {"paper": PAPER, "medium": MEDIUM, "reduced": REDUCED, "selection": SELECTION}


def get_preset(name: str) -> Preset:
  if name not in PRESETS:
    raise errors.ConfigError(f"preset {name!r} unknown: expected one of {sorted(PRESETS)}")
  return PRESETS[name]


@dataclasses.dataclass(frozen=True)
class RunSpec:
  """One run of a sweep: a method with one hyperparameter setting, one dataset, one seed."""

  study: str
  method: str
  task: str
  epsilon: float
  seed: int
  learning_rate: float
  coefficient: float | None
  num_steps: int
  batch_size: int = 128
  eval_every: int = 20_000
  eval_episodes: int = 10
  score_window: float = 0.1
  dataset_fraction: float = 0.1
  dataset_episodes: int | None = None
  load_fraction: float = 1.0  # share of the dataset's episodes trained on (figure 6's subsampling)
  extra: tuple[tuple[str, Any], ...] = ()  # more AgentConfig overrides, sorted (key, value) pairs

  SCHEDULE: ClassVar[tuple[str, ...]] = ("num_steps", "batch_size", "eval_every", "eval_episodes", "score_window")

  @classmethod
  def of(cls, preset: Any, **fields: Any) -> "RunSpec":
    """A run on `preset`'s schedule (the SCHEDULE fields it has: updates, batch size, evaluation cadence
    and episodes, the scored window; RunSpec's defaults for the others) with `fields` for the rest."""
    return cls(**{name: getattr(preset, name) for name in cls.SCHEDULE if hasattr(preset, name)}, **fields)

  @property
  def setting(self) -> str:
    """The hyperparameter setting, the unit over which the best is chosen: 'lr=0.0001 coef=0.05'."""
    text = f"lr={self.learning_rate:g}"
    if self.coefficient is not None:
      text += f" coef={self.coefficient:g}"
    for k, v in self.extra:
      text += f" {k}={v}"
    return text

  @property
  def dataset(self) -> str:
    frac = f"/frac{self.load_fraction:g}" if self.load_fraction != 1.0 else ""
    return f"{self.task}/eps{self.epsilon:g}/seed{self.seed}{frac}"

  @property
  def cell(self) -> tuple[str, str, str, float]:
    """Runs that differ only in seed share a cell (averaged over seeds in the table)."""
    return (self.method, self.setting, self.task, self.epsilon)

  @property
  def run_id(self) -> str:
    """Stable across processes and machines: readable fields + 8 hex digits of the full config."""
    digest = hashlib.sha1(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:8]
    coef = "none" if self.coefficient is None else f"{self.coefficient:g}"
    return f"{self.method}_{self.task}_eps{self.epsilon:g}_seed{self.seed}_lr{self.learning_rate:g}_coef{coef}_{digest}"

  def experiment_fields(self, run_dir: str | os.PathLike) -> dict[str, Any]:
    """The ExperimentConfig fields a study's run of this spec has whatever its data: the method and its
    overrides, the schedule, the seed and RUN_DIR (no TensorBoard; the two newest checkpoints kept)."""
    return {
      "agent": self.method,
      "num_steps": self.num_steps,
      "agent_overrides": self.agent_overrides(),
      "eval_every": self.eval_every,
      "eval_episodes": self.eval_episodes,
      "score_window": self.score_window,
      "seed": self.seed,
      "workdir": str(run_dir),
      "tensorboard": False,
      "keep_checkpoints": 2,
    }

  def agent_overrides(self) -> dict[str, Any]:
    """AgentConfig overrides: learning rate, batch size, the coefficient's field, `extra`."""
    overrides: dict[str, Any] = {"learning_rate": self.learning_rate, "batch_size": self.batch_size}
    if self.coefficient is not None:
      field = COEFFICIENT_FIELD.get(self.method)
      if field is None:
        raise errors.ConfigError(
          f"run {self.method}: a coefficient {self.coefficient} was given but {self.method} has "
          f"no regularisation coefficient (methods with one: {sorted(COEFFICIENT_FIELD)}); pass "
          f"None"
        )
      overrides[field] = self.coefficient
    overrides.update(dict(self.extra))
    return overrides

  def to_dict(self) -> dict[str, Any]:
    d = dataclasses.asdict(self)
    d["extra"] = json.dumps(dict(self.extra), sort_keys=True) if self.extra else ""
    return d

  @classmethod
  def from_dict(cls, d: dict[str, Any]) -> "RunSpec":
    """Inverse of to_dict, also from CSV strings."""

    def num(x: Any, kind: type) -> Any:
      return None if x in (None, "", "None") else kind(float(x)) if kind is int else kind(x)

    extra = d.get("extra") or ""
    extra_t = tuple(sorted(json.loads(extra).items())) if isinstance(extra, str) and extra else ()
    return cls(
      study=str(d["study"]),
      method=str(d["method"]),
      task=str(d["task"]),
      epsilon=float(d["epsilon"]),
      seed=int(float(d["seed"])),
      learning_rate=float(d["learning_rate"]),
      coefficient=num(d.get("coefficient"), float),
      num_steps=int(float(d["num_steps"])),
      batch_size=int(float(d["batch_size"])),
      eval_every=int(float(d["eval_every"])),
      eval_episodes=int(float(d["eval_episodes"])),
      score_window=float(d["score_window"]),
      dataset_fraction=float(d["dataset_fraction"]),
      dataset_episodes=num(d.get("dataset_episodes"), int),
      load_fraction=float(d.get("load_fraction", 1.0) or 1.0),
      extra=extra_t,
    )


def method_grid(method: str, preset: Preset) -> list[tuple[float, float | None]]:
  """(learning rate, coefficient) pairs for one method: lr x coefficients, or lr alone."""
  if method in COEFFICIENT_FIELD:
    coefs: Sequence[float | None] = preset.coefficients
    if len(preset.coefficients) == 1 and method in SINGLE_COEFFICIENT:
      coefs = (SINGLE_COEFFICIENT[method],)
  else:
    coefs = (None,)
  return [(lr, c) for lr in preset.learning_rates for c in coefs]


def make_runs(
  preset: Preset,
  *,
  tasks: Iterable[str] | None = None,
  methods: Iterable[str] | None = None,
  epsilons: Iterable[float] | None = None,
  seeds: Iterable[int] | None = None,
  study: str = "bsuite",
) -> list[RunSpec]:
  """The run list: methods x grid x tasks x epsilons x seeds, in that nesting order."""
  tasks = tuple(tasks) if tasks else preset.tasks
  methods = tuple(methods) if methods else preset.methods
  epsilons = tuple(epsilons) if epsilons is not None and len(tuple(epsilons)) else preset.epsilons
  seeds = tuple(seeds) if seeds is not None and len(tuple(seeds)) else preset.seeds
  for t in tasks:
    if t not in TASKS:
      raise errors.ConfigError(f"--tasks: {t!r} is not a bsuite task of the study; expected {TASKS}")
  for m in methods:
    if m not in METHODS and m not in ("Q", "BRr", "IQN"):
      raise errors.ConfigError(f"--methods: {m!r} unknown; expected names from {METHODS}")
  runs = []
  for method in methods:
    for lr, coef in method_grid(method, preset):
      for task in tasks:
        for eps in epsilons:
          for seed in seeds:
            runs.append(
              RunSpec.of(
                preset,
                study=study,
                method=method,
                task=task,
                epsilon=float(eps),
                seed=int(seed),
                learning_rate=lr,
                coefficient=coef,
                dataset_fraction=preset.dataset_fraction,
                dataset_episodes=(preset.dataset_episodes or {}).get(task),
              )
            )
  return runs


def group_by_seeds(runs: Sequence[RunSpec]) -> list[list[RunSpec]]:
  """Runs equal up to the seed, each group in input order (candidates for one vmapped program)."""
  groups: dict[tuple, list[RunSpec]] = {}
  for r in runs:
    key = dataclasses.replace(r, seed=0)
    groups.setdefault(key, []).append(r)
  return list(groups.values())


def protocol_score(history: Sequence[tuple[int, float]], num_steps: int, window: float) -> float:
  """Mean evaluation return over evaluations at step >= (1 - window) * num_steps (D.1.1).

  history: (learner step, mean evaluation return) pairs. Falls back to the last evaluation when none
  lies inside the window. Raises ConfigError on an empty history.
  """
  if not history:
    raise errors.ConfigError("protocol score: the run has no evaluations; set eval_every <= num_steps")
  start = (1.0 - window) * num_steps
  inside = [r for s, r in history if s >= start - 1e-9]
  if not inside:
    inside = [max(history)[1]]
  return float(sum(inside) / len(inside))
