"""The RL Unplugged Atari table (section 3.2, appendix D.1 and D.1.1), end to end.

  rbve experiment atari (--games pong breakout ... | --game-set online|offline|all)
      [--agents QRr BRr CQL DDQN] [--runs 1 2 3 4 5] --data-dir DIR --out OUT
      [--preset paper|tiny] [--launcher local|ray] [--ray-address ADDR] [--steps N]
      [--eval-episodes E] [--max-eval-frames F] [--fraction P] [--subsample episodes|checkpoints]
      [--variant rlu_atari|rlu_atari_checkpoints|rlu_atari_checkpoints_ordered] [--streaming]
      [--return-bin below_mean|above_mean]
      [--set FIELD=VALUE ...] [--list]

One run per (game, agent, run r). Run r trains on the RLU dataset `rlu_atari/<Game>_run_<r>` (D.1
step 2: five datasets per game) with seed r and table 5's settings (`atari_config`: Nature-DQN torso,
batch 256, target period 2500, lr 1e-4, discount 0.99, 4 stacked frames) for N learner updates
(table 5: 2M), checkpointing every `checkpoint_every` updates. `--variant` reads the same data from a
checkpoint variant (one split per checkpoint); `--fraction` keeps a seeded share of its episodes or,
with `--subsample checkpoints`, of its checkpoints (figure 6's subsampled datasets); `--return-bin`
keeps the episodes below or above the mean return (figure 10). Then the final
snapshot is evaluated (D.1.1, Atari) in the RLU evaluation environment
(`atari_envs.make_environment`: sticky actions, frame skip 4, at most `max_eval_frames` frames per
episode) for E episodes with evaluation epsilon 0.4**8:

  raw score        = mean over the E episodes of the unclipped episode score
  normalised score = 100 (raw - random) / (online DQN - random)    (atari_scores.normalized_score)

Outputs under OUT:
  runs.csv                       one row per finished (game, agent, run): raw and normalised score,
                                 wall time, evaluation statistics, the run's settings
  runs/<run_id>/                 the run's workdir (checkpoints, logs, experiment.json, result.json)
  tables/{offline,online}_selection.{md,csv}
                                 raw per-game scores of our agents (mean over runs) beside the RLU
                                 baselines, last row the median normalised score [25, 75]
                                 (atari_scores.write_tables)
  tables/selected.{md,csv}       the same table over the games run
  tables_normalized/...          the offline / online tables with normalised per-game scores
  summary.json                   per agent: median normalised score over the games run, its [25, 75]
                                 bootstrap interval (games and runs resampled), per-game means, and
                                 `aggregates` (below)
  tables/aggregates.{md,csv}     per agent IQM, median, mean and optimality gap (gamma 100) of the
                                 normalised scores with stratified bootstrap 95% intervals over runs
                                 (runs resampled within each game), aggregates_improvement.csv
                                 (P(X > Y), statistics.DEFAULT_PAIRS), aggregates_profile.{csv,png}
                                 (performance profile); see docs/statistics.md
A rerun with the same settings skips finished runs (row in runs.csv or result.json marker) and resumes
an interrupted one from its newest checkpoint (run_experiment restores it). The run id digests every
setting that changes a result, so other settings never reuse a run directory.

Launchers: `local` runs the runs one after the other in this process (one GPU: one run at a time);
`ray` makes each unfinished run a Ray task, with one GPU per task when the cluster has GPUs.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from rbve import environments, errors
from rbve import io as rbve_io
from rbve.agents.config import atari_config
from rbve.datasets import rlu_atari
from rbve.environments import atari_envs
from rbve.experiments import run as run_lib
from rbve.experiments.config import ExperimentConfig
from rbve.launch import local, ray_sweep
from rbve.overrides import parse_overrides
from rbve.studies import atari_scores, statistics, study_command

LAUNCHERS: tuple[str, ...] = ("local", "ray")
GAME_SETS: tuple[str, ...] = ("online", "offline", "all")
VARIANT = "rlu_atari"  # the paper's variant: one 'train' split holding every checkpoint
RLU_RUNS: tuple[int, ...] = (1, 2, 3, 4, 5)
DEFAULT_AGENTS: tuple[str, ...] = ("QRr", "BRr", "CQL", "DDQN")


@dataclasses.dataclass(frozen=True)
class Preset:
  """How long and how precisely every run of the table trains and is evaluated.

  num_steps: learner updates per run (table 5: 2M).
  eval_episodes: episodes of the final-snapshot evaluation (D.1.1's '100', read as 100 episodes).
  eval_envs: environments the evaluation plays in lockstep (one batched policy call per step).
  max_eval_frames: per-episode frame cap of the evaluation environment (the protocol's 108,000).
  shuffle_buffer: transitions held by a --streaming run's shuffle buffer (ExperimentConfig's default,
    20,000: about 1.1 GB of stacked Atari frames, written into every checkpoint).
  checkpoint_every / log_every: cadences (capped at num_steps); an interrupted run loses at most
    `checkpoint_every` updates.
  agent_overrides: AgentConfig fields changed from table 5 (none for the paper).
  games / agents / runs: what the table covers when the command line does not say.
  """

  name: str
  num_steps: int
  eval_episodes: int
  max_eval_frames: int
  checkpoint_every: int
  log_every: int
  agent_overrides: tuple[tuple[str, Any], ...] = ()
  games: tuple[str, ...] = ()  # () : every RLU game
  agents: tuple[str, ...] = DEFAULT_AGENTS
  runs: tuple[int, ...] = RLU_RUNS
  eval_envs: int = 1
  shuffle_buffer: int = ExperimentConfig.shuffle_buffer


PAPER = Preset(
  name="paper",
  num_steps=2_000_000,
  eval_episodes=100,
  max_eval_frames=108_000,
  checkpoint_every=100_000,
  log_every=10_000,
  eval_envs=10,
)
# CPU smoke test: 4 updates of batch 8, one evaluation episode of at most 200 frames (50 steps); a
# streamed run holds 64 transitions (the default 20,000 would repeat a smoke test's few episodes
# about a hundred times to fill it, and write 1.1 GB into each checkpoint).
TINY = Preset(
  name="tiny",
  num_steps=4,
  eval_episodes=1,
  max_eval_frames=200,
  checkpoint_every=2,
  log_every=2,
  shuffle_buffer=64,
  agent_overrides=(("batch_size", 8),),
  games=("Pong",),
  agents=("BRr", "DDQN"),
  runs=(1,),
)
PRESETS: dict[str, Preset] = {"paper": PAPER, "tiny": TINY}


@dataclasses.dataclass(frozen=True)
class AtariRun:
  """One cell of the table: `agent` trained on dataset run `run` of `game`, evaluated at the end.

  It has what the launchers (rbve.launch.local / ray_sweep) read of a run: run_id, setting, to_dict.
  """

  game: str  # CamelCase RLU name
  agent: str
  run: int  # RLU dataset run 1..5, also the training and evaluation seed
  num_steps: int
  eval_episodes: int
  max_eval_frames: int
  eval_envs: int = 1  # environments of the final evaluation played in lockstep
  fraction: float = 1.0  # share of the dataset's `subsample` units kept (seeded by the run)
  subsample: str = "episodes"  # what `fraction` counts: episodes, checkpoints or transitions
  variant: str = VARIANT  # which RLU dataset layout is read (rlu_atari.VARIANTS)
  return_bin: str = ""  # '', or figure 10's 'below_mean' / 'above_mean' episodes (rlu_atari.RETURN_BINS)
  streaming: bool = False  # stream from disk instead of a store in memory (full 50M-transition runs)
  overrides: tuple[tuple[str, Any], ...] = ()  # AgentConfig overrides on top of table 5, sorted
  preset: str = "paper"
  study: str = "atari"

  @property
  def task(self) -> str:
    return f"atari/{self.game}"

  @property
  def seed(self) -> int:
    return self.run

  @property
  def setting(self) -> str:
    """'table5', or 'table5 batch_size=8 ...' with the overrides."""
    return " ".join(["table5"] + [f"{k}={v}" for k, v in self.overrides])

  @property
  def run_id(self) -> str:
    """'<Game>_<agent>_run<r>_<8 hex digits of every setting>': stable across machines."""
    digest = hashlib.sha1(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:8]
    return f"{self.game}_{self.agent}_run{self.run}_{digest}"

  def to_dict(self) -> dict[str, Any]:
    d = dataclasses.asdict(self)
    d["overrides"] = json.dumps(dict(self.overrides), sort_keys=True) if self.overrides else ""
    return d


# ------------------------------------------------------------------------------------------------
# The run list


def select_games(games: Sequence[str] | None, game_set: str | None) -> list[str]:
  """CamelCase RLU games: the named ones (any spelling, order kept), or a set ('online': the 9
  tuning games, 'offline': the other 37, 'all': 46)."""
  if games and game_set:
    raise errors.ConfigError("pass either --games or --game-set, not both")
  if games:
    out: list[str] = []
    for g in games:
      name = atari_envs.canonical_game(g)
      if name not in out:
        out.append(name)
    return out
  sets = {
    "online": atari_envs.ONLINE_SELECTION_GAMES,
    "offline": atari_envs.OFFLINE_SELECTION_GAMES,
    "all": atari_envs.RLU_GAMES,
  }
  if game_set not in sets:
    raise errors.ConfigError(f"--game-set {game_set!r}: expected one of {', '.join(GAME_SETS)}")
  return list(sets[game_set])


def make_runs(
  preset: Preset,
  *,
  games: Sequence[str],
  agents: Sequence[str] | None = None,
  runs: Sequence[int] | None = None,
  num_steps: int | None = None,
  eval_episodes: int | None = None,
  max_eval_frames: int | None = None,
  fraction: float = 1.0,
  overrides: Mapping[str, Any] | None = None,
  streaming: bool = False,
  subsample: str = "episodes",
  variant: str = VARIANT,
  return_bin: str | None = None,
  eval_envs: int | None = None,
) -> list[AtariRun]:
  """games x agents x runs (that nesting order), each agent checked against atari_config."""
  agents = tuple(agents) if agents else preset.agents
  runs = tuple(runs) if runs else preset.runs
  merged = {**dict(preset.agent_overrides), **dict(overrides or {})}
  for agent in agents:
    atari_config(agent, **merged)  # ConfigError for an unknown agent or field
  for r in runs:
    if r not in RLU_RUNS:
      raise errors.ConfigError(f"--runs: {r} is not an RL Unplugged dataset run; expected values in {list(RLU_RUNS)}")
  steps = preset.num_steps if num_steps is None else int(num_steps)
  episodes = preset.eval_episodes if eval_episodes is None else int(eval_episodes)
  frames = preset.max_eval_frames if max_eval_frames is None else int(max_eval_frames)
  envs = preset.eval_envs if eval_envs is None else int(eval_envs)
  if envs < 1:
    raise errors.ConfigError(f"--eval-envs {envs}: expected at least 1")
  if steps < 1 or episodes < 1:
    raise errors.ConfigError(f"--steps and --eval-episodes must be >= 1; found {steps}, {episodes}")
  if frames < 4:
    raise errors.ConfigError(
      f"--max-eval-frames {frames}: expected at least one agent step (4 frames); the protocol's cap is 108000"
    )
  if not 0.0 < fraction <= 1.0:
    raise errors.ConfigError(f"--fraction {fraction}: expected 0 < fraction <= 1 (a percentage p is fraction p/100)")
  if subsample not in rlu_atari.SUBSAMPLE:
    raise errors.ConfigError(f"--subsample {subsample!r}: expected one of {', '.join(rlu_atari.SUBSAMPLE)}")
  if variant not in rlu_atari.VARIANTS:
    raise errors.ConfigError(f"--variant {variant!r}: expected one of {', '.join(rlu_atari.VARIANTS)}")
  if return_bin and return_bin not in rlu_atari.RETURN_BINS:
    raise errors.ConfigError(f"--return-bin {return_bin!r}: expected one of {', '.join(rlu_atari.RETURN_BINS)}")
  extra = tuple(sorted(merged.items()))
  return [
    AtariRun(
      game=g,
      agent=a,
      run=int(r),
      num_steps=steps,
      eval_episodes=episodes,
      max_eval_frames=frames,
      eval_envs=envs,
      fraction=float(fraction),
      subsample=subsample,
      variant=variant,
      return_bin=return_bin or "",
      overrides=extra,
      preset=preset.name,
      streaming=bool(streaming),
    )
    for g in games
    for a in agents
    for r in runs
  ]


def cadences(num_steps: int, checkpoint_every: int, log_every: int) -> tuple[int, int]:
  """(checkpoint_every, log_every) capped at num_steps; each must divide num_steps."""
  ckpt, log = min(checkpoint_every, num_steps), min(log_every, num_steps)
  for name, value in (("--checkpoint-every", ckpt), ("log_every", log)):
    if value < 1 or num_steps % value:
      raise errors.ConfigError(
        f"{name}={value} does not divide --steps {num_steps}: a run checkpoints at multiples of "
        f"it and ends at --steps. Fix: pass --steps a multiple of {value}, or --checkpoint-every "
        f"a divisor of {num_steps}"
      )
  return ckpt, log


# ------------------------------------------------------------------------------------------------
# One run


def dataset_source(
  data_dir: str | os.PathLike, game: str, run: int, variant: str = VARIANT
) -> tuple[str, dict[str, Any]]:
  """(dataset, load kwargs) of `<variant>/<Game>_run_<run>` under data_dir.

  A local data_dir gives the dataset's directory `<data_dir>/<variant>/<Game>_run_<run>` (the layout
  of TFDS and of `rbve dataset atari --out DIR`); a remote one (gs://...) the TFDS name + data_dir.
  """
  text = os.fspath(data_dir)
  if "://" in text:
    return rlu_atari.tfds_name(game, run, variant), {"data_dir": text}
  path = Path(text).expanduser() / variant / rlu_atari.config_name(game, run)
  if not path.is_dir():
    raise errors.DatasetError(
      f"{path}: no such dataset; expected the RLU dataset {rlu_atari.tfds_name(game, run, variant)} "
      f"there (<data-dir>/{variant}/<Game>_run_<run>/<version>/). Fix: copy the RL Unplugged data "
      f"into --data-dir, pass a gs:// data dir, or write a local one with `rbve dataset atari "
      f"--game {game} --run {run} --variant {variant} --episodes N --out {text}`"
    )
  return str(path), {}


@functools.lru_cache(maxsize=64)
def environment_factory(game: str, max_frames: int) -> Callable[[int], Any]:
  """seed -> RLU evaluation environment of `game` capped at `max_frames` frames per episode.

  Cached, so runs of one process share one factory and run_experiment reuses compiled programs.
  """
  return environments.environment_factory(f"atari/{game}", max_frames=int(max_frames))


def experiment_config(
  spec: AtariRun,
  run_dir: Path,
  dataset: str,
  load_kwargs: Mapping[str, Any],
  *,
  checkpoint_every: int,
  log_every: int,
  progress: bool = False,
  tensorboard: bool = False,
) -> Any:
  """The run_experiment config of one run: no evaluation during training, one at the end."""
  load_kwargs = dict(load_kwargs)
  if spec.fraction < 1.0:
    load_kwargs.update(fraction=spec.fraction, subsample=spec.subsample, seed=spec.seed)
  if spec.return_bin:
    load_kwargs.update(return_bin=spec.return_bin)
  return ExperimentConfig(
    agent=spec.agent,
    dataset=dataset,
    task=spec.task,
    num_steps=spec.num_steps,
    agent_overrides=dict(spec.overrides),
    loader="rlu_atari",
    load_kwargs=load_kwargs,
    environment_factory=environment_factory(spec.game, spec.max_eval_frames),
    eval_every=0,
    eval_episodes=spec.eval_episodes,
    eval_envs=spec.eval_envs,
    score_window=1.0,
    seed=spec.seed,
    workdir=str(run_dir),
    checkpoint_every=checkpoint_every,
    log_every=log_every,
    keep_checkpoints=2,
    progress=progress,
    print_evaluations=progress,
    tensorboard=tensorboard,
    streaming=spec.streaming,
    shuffle_buffer=PRESETS[spec.preset].shuffle_buffer if spec.preset in PRESETS else ExperimentConfig.shuffle_buffer,
  )


def _last_timing(run_dir: Path) -> float | None:
  """wall_time_s of the last logs/timing.csv row (written just before the final evaluation)."""
  rows = rbve_io.read_csv(run_dir / "logs" / "timing.csv")
  return float(rows[-1]["wall_time_s"]) if rows else None


def train_and_evaluate(
  spec: AtariRun,
  run_dir: Path,
  *,
  data_dir: str,
  checkpoint_every: int,
  log_every: int,
  progress: bool = False,
  tensorboard: bool = False,
) -> dict[str, Any]:
  """Trains one run (resuming from its checkpoint), evaluates the final snapshot; returns the
  metrics of its CSV row (score: the raw evaluation score)."""
  run_dir = Path(run_dir)
  dataset, load_kwargs = dataset_source(data_dir, spec.game, spec.run, spec.variant)
  config = experiment_config(
    spec,
    run_dir,
    dataset,
    load_kwargs,
    checkpoint_every=checkpoint_every,
    log_every=log_every,
    progress=progress,
    tensorboard=tensorboard,
  )
  result = run_lib.run_experiment(config)
  final = [e for e in result.evaluations if int(e["step"]) == spec.num_steps]
  if not result.completed or not final:
    raise errors.RbveError(
      f"run {spec.run_id} stopped at step {result.final_step} of "
      f"{spec.num_steps} without its final evaluation; start it again to "
      f"resume from {run_dir / 'checkpoints'}"
    )
  ev = final[-1]
  raw = float(ev["mean_return"])
  before_eval = _last_timing(run_dir)
  return {
    "game": spec.game,
    "agent": spec.agent,
    "run": spec.run,
    "score": raw,
    "raw_score": raw,
    "normalized_score": float(atari_scores.normalized_score(spec.game, raw)),
    "std_return": float(ev["std_return"]),
    "episodes": int(ev["episodes"]),
    "episode_length": float(ev["episode_length"]),
    "overestimation_error": float(ev["overestimation_error"]),
    "q_mean": float(ev["q_mean"]),
    "updates_per_call": result.updates_per_call,
    "resumed_from": "" if result.resumed_from is None else int(result.resumed_from),
    "run_wall_s": round(float(result.wall_time_s), 3),  # over every attempt of the run
    "eval_wall_s": ("" if before_eval is None else round(float(result.wall_time_s) - before_eval, 3)),
    "dataset": dataset,
  }


# ------------------------------------------------------------------------------------------------
# The table


def check_datasets(specs: Sequence[AtariRun], data_dir: str) -> None:
  """Fails before any training when a local dataset the runs need is missing."""
  if "://" in os.fspath(data_dir):
    return
  missing = []
  for key in sorted({(s.game, s.run, s.variant) for s in specs}):
    try:
      dataset_source(data_dir, *key)
    except errors.DatasetError:
      missing.append(f"{key[2]}/{key[0]}_run_{key[1]}")
  if missing:
    raise errors.DatasetError(
      f"--data-dir {data_dir}: missing {len(missing)} RLU dataset(s) the runs need: "
      f"{', '.join(missing[:10])}{' ...' if len(missing) > 10 else ''}; expected "
      f"{data_dir}/<variant>/<Game>_run_<run>/<version>/. Fix: copy the RL Unplugged data there, "
      f"pass a gs:// data dir, or write local ones with `rbve dataset atari --game G --run R "
      f"--episodes N --out {data_dir}`"
    )


def agent_scores(rows: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, list[float]]]:
  """{agent: {game: raw score of each run}} from CSV rows."""
  out: dict[str, dict[str, list[float]]] = {}
  for r in rows:
    out.setdefault(str(r["agent"]), {}).setdefault(str(r["game"]), []).append(float(r["raw_score"]))
  return out


def write_outputs(out: Path, specs: Sequence[AtariRun], *, reps: int = 2000) -> dict[str, Any]:
  """Tables and summary.json from the runs.csv rows of `specs` (other rows of the CSV are left out)."""
  ids = {s.run_id for s in specs}
  rows = [r for r in local.ResultsStore(out).rows() if r["run_id"] in ids]
  if not rows:
    return {}
  order = list(dict.fromkeys(s.agent for s in specs))  # table columns in the --agents order
  scores = agent_scores(rows)
  scores = {a: scores[a] for a in order if a in scores}
  paths = atari_scores.write_tables(scores, out / "tables", reps=reps)
  games = sorted({str(r["game"]) for r in rows})
  header, table = atari_scores.score_table(scores, selection=games, reps=reps)
  for ext, fmt in (("md", atari_scores.to_markdown), ("csv", atari_scores.to_csv)):
    path = out / "tables" / f"selected.{ext}"
    rbve_io.atomic_write(path, fmt(header, table))
    paths[f"selected_{ext}"] = path
  paths.update(
    {
      f"normalized_{k}": v
      for k, v in atari_scores.write_tables(scores, out / "tables_normalized", normalized=True, reps=reps).items()
    }
  )
  normalized_by_agent = {a: atari_scores.normalized_scores(per_game) for a, per_game in scores.items()}
  paths.update(
    statistics.write_report(out / "tables", normalized_by_agent, gamma=100.0, reps=reps, score_label="normalised score")
  )
  summary: dict[str, Any] = {}
  for agent, per_game in scores.items():
    normalized = normalized_by_agent[agent]
    med, lo, hi = atari_scores.median_with_interval(normalized, reps=reps)
    summary[agent] = {
      "games": len(per_game),
      "runs": sum(len(v) for v in per_game.values()),
      "median_normalized": med,
      "interval_25_75": [lo, hi],
      "per_game_normalized": {g: float(v.mean()) for g, v in normalized.items()},
      "per_game_raw": {g: float(sum(v) / len(v)) for g, v in per_game.items()},
      "aggregates": {
        k: dataclasses.asdict(e) for k, e in statistics.aggregate_intervals(normalized, gamma=100.0, reps=reps).items()
      },
    }
  path = out / "summary.json"
  rbve_io.atomic_write(path, json.dumps(summary, indent=1, sort_keys=True))
  paths["summary"] = path
  return paths


def task_resources(cluster: Mapping[str, float], cpus_per_run: float) -> dict[str, float]:
  """Ray resources of one run: `cpus_per_run` CPUs, and one GPU when the cluster has any."""
  return {"num_cpus": float(cpus_per_run), "num_gpus": 1.0 if cluster.get("GPU", 0) >= 1 else 0.0}


def _ray_sweep(
  specs: Sequence[AtariRun],
  fn: Callable[..., Any],
  out: Path,
  *,
  address: str | None,
  num_cpus: int | None,
  cpus_per_run: float,
  progress: bool,
) -> Any:
  started = ray_sweep.init_ray(address, num_cpus)
  import ray

  try:
    resources = task_resources(ray.cluster_resources(), cpus_per_run)
    kwargs: dict[str, Any] = {"cpus_per_run": resources["num_cpus"]}
    if resources["num_gpus"]:
      kwargs["gpus_per_run"] = resources["num_gpus"]
    print(
      f"[ray] {ray.cluster_resources().get('CPU', 0):g} CPUs, "
      f"{ray.cluster_resources().get('GPU', 0):g} GPUs; per run {resources}",
      flush=True,
    )
    return ray_sweep.run_sweep(specs, fn, out, progress=progress, shutdown=False, **kwargs)
  finally:
    if started:
      ray.shutdown()


def run_table(
  specs: Sequence[AtariRun],
  out: str | Path,
  *,
  data_dir: str,
  checkpoint_every: int,
  log_every: int,
  launcher: str = "local",
  ray_address: str | None = None,
  num_cpus: int | None = None,
  cpus_per_run: float = 1.0,
  progress: bool = True,
  run_progress: bool = False,
  tensorboard: bool = False,
  reps: int = 2000,
) -> study_command.StudyResult:
  """Every unfinished run on `launcher`, then the tables from every finished run of `specs`."""
  if launcher not in LAUNCHERS:
    raise errors.ConfigError(f"--launcher {launcher!r}: expected one of {', '.join(LAUNCHERS)}")
  out = Path(out)
  out.mkdir(parents=True, exist_ok=True)
  t0 = time.perf_counter()
  pending = local.ResultsStore(out).pending(specs)
  check_datasets(pending, data_dir)
  fn = functools.partial(
    train_and_evaluate,
    data_dir=os.fspath(data_dir),
    checkpoint_every=checkpoint_every,
    log_every=log_every,
    progress=run_progress,
    tensorboard=tensorboard,
  )
  if launcher == "ray" and pending:
    res = _ray_sweep(
      specs, fn, out, address=ray_address, num_cpus=num_cpus, cpus_per_run=cpus_per_run, progress=progress
    )
  else:
    res = local.run_sweep(specs, fn, out, progress=progress)
  outputs = write_outputs(out, specs, reps=reps)
  return study_command.StudyResult.of_sweep(out, res, len(specs), t0, outputs=outputs)


# ------------------------------------------------------------------------------------------------
# CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
  parser.add_argument(
    "--preset",
    choices=sorted(PRESETS),
    default="paper",
    help="paper: table 5 (2M updates, 100 evaluation episodes, 108k frames); "
    "tiny: a CPU smoke test (4 updates of batch 8, 1 episode of 200 frames)",
  )
  games = parser.add_mutually_exclusive_group()
  games.add_argument("--games", nargs="+", default=None, help="RLU games, any spelling (pong, MsPacman, ms_pacman)")
  games.add_argument(
    "--game-set",
    choices=GAME_SETS,
    default=None,
    help="online: the 9 tuning games; offline: the other 37; all: 46 (default: all; tiny preset: pong)",
  )
  parser.add_argument("--agents", nargs="+", default=None, help=f"agent acronyms (default {' '.join(DEFAULT_AGENTS)})")
  parser.add_argument(
    "--runs",
    nargs="+",
    type=int,
    default=None,
    help="RLU dataset runs 1..5 (default all five; also the training seeds)",
  )
  parser.add_argument(
    "--data-dir",
    required=True,
    help="TFDS data_dir holding <variant>/<Game>_run_<r>/<version>/: a local "
    "directory (e.g. written by `rbve dataset atari --out DIR`) or gs://...",
  )
  parser.add_argument("--out", required=True, help="output directory (runs.csv, runs/, tables/, summary.json)")
  parser.add_argument(
    "--launcher",
    choices=LAUNCHERS,
    default="local",
    help="local: runs one after the other in this process; ray: one Ray task per "
    "run (one GPU each when the cluster has GPUs)",
  )
  ray_sweep.add_ray_arguments(parser)
  parser.add_argument("--cpus-per-run", type=float, default=1.0, help="Ray CPUs per run")
  parser.add_argument("--steps", type=int, default=None, help="learner updates per run (paper 2000000)")
  parser.add_argument(
    "--eval-episodes", type=int, default=None, help="episodes of the final evaluation (paper preset 100)"
  )
  parser.add_argument(
    "--eval-envs",
    type=int,
    default=None,
    help="environments the final evaluation plays in lockstep, one batched policy "
    "call per step (paper preset 10, tiny 1)",
  )
  parser.add_argument(
    "--max-eval-frames", type=int, default=None, help="frame cap per evaluation episode (protocol 108000)"
  )
  parser.add_argument(
    "--checkpoint-every", type=int, default=None, help="updates between checkpoints (paper preset 100000)"
  )
  parser.add_argument(
    "--fraction", type=float, default=1.0, help="share of each dataset kept, counted in --subsample units (default 1)"
  )
  parser.add_argument(
    "--subsample",
    choices=rlu_atari.SUBSAMPLE,
    default="episodes",
    help="what --fraction counts: episodes, 1M-step checkpoints or transitions (seeded by the run)",
  )
  parser.add_argument(
    "--variant",
    default=VARIANT,
    choices=rlu_atari.VARIANTS,
    help="RLU dataset layout read under --data-dir (default rlu_atari, as the paper)",
  )
  parser.add_argument(
    "--return-bin",
    default=None,
    choices=rlu_atari.RETURN_BINS,
    help="train on the episodes whose return is below / above the dataset's mean (figure 10); default: all",
  )
  parser.add_argument(
    "--streaming",
    action="store_true",
    help="stream each dataset from disk (shuffle buffer) instead of loading it into "
    "memory: needed for full runs (about 7 GB of RAM per million transitions)",
  )
  parser.add_argument(
    "--set",
    dest="overrides",
    action="append",
    metavar="FIELD=VALUE",
    help="AgentConfig override on top of table 5 (repeatable)",
  )
  parser.add_argument("--tensorboard", action="store_true", help="also write TensorBoard events")
  parser.add_argument("--list", action="store_true", help="print the run list and exit")
  parser.add_argument("--run-progress", action="store_true", help="show each run's progress bar")
  parser.add_argument("--no-progress", action="store_true")


def specs_from_args(args: argparse.Namespace) -> tuple[Preset, list[AtariRun]]:
  preset = PRESETS[args.preset]
  game_list = args.games or (None if args.game_set else list(preset.games) or None)
  games = select_games(game_list, None if game_list else (args.game_set or "all"))
  specs = make_runs(
    preset,
    games=games,
    agents=args.agents,
    runs=args.runs,
    num_steps=args.steps,
    eval_episodes=args.eval_episodes,
    max_eval_frames=args.max_eval_frames,
    fraction=args.fraction,
    overrides=parse_overrides(args.overrides),
    streaming=args.streaming,
    subsample=args.subsample,
    variant=args.variant,
    return_bin=args.return_bin,
    eval_envs=args.eval_envs,
  )
  return preset, specs


def run(args: argparse.Namespace) -> int:
  preset, specs = specs_from_args(args)
  steps = specs[0].num_steps
  ckpt, log = cadences(steps, args.checkpoint_every or preset.checkpoint_every, preset.log_every)
  if args.list:
    return study_command.print_run_list(specs)
  out = study_command.start(args.out, preset, args, specs, checkpoint_every=ckpt, log_every=log)
  games = sorted({s.game for s in specs})
  agents = list(dict.fromkeys(s.agent for s in specs))
  print(
    f"Atari table, preset {preset.name}: {len(games)} games x {len(agents)} agents x "
    f"{len({s.run for s in specs})} runs = {len(specs)} runs of {steps} updates -> {out}",
    flush=True,
  )
  res = run_table(
    specs,
    out,
    data_dir=args.data_dir,
    checkpoint_every=ckpt,
    log_every=log,
    **study_command.launch_options(args),
    cpus_per_run=args.cpus_per_run,
    run_progress=args.run_progress,
    tensorboard=args.tensorboard,
  )
  if "selected_md" in res.outputs:
    print(f"\nraw scores of the games run (full tables: {out / 'tables'}):")
    print(res.outputs["selected_md"].read_text())
  if "summary" in res.outputs:
    for agent, s in json.loads(res.outputs["summary"].read_text()).items():
      lo, hi = s["interval_25_75"]
      print(
        f"{agent}: median normalised score {s['median_normalized']:.1f} [{lo:.1f}, {hi:.1f}] "
        f"over {s['games']} games ({s['runs']} runs)"
      )
  if "aggregates_md" in res.outputs:
    print("\n" + res.outputs["aggregates_md"].read_text())
  return study_command.finish(res, f"CSV {res.csv_path}")
