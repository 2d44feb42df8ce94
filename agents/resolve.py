"""The one place that decides an agent's final config from what it trains on.

  agent = resolve(name, overrides, data_spec, task=task)

- Sequence data (a sequence loader: data_spec.batches == 'sequences'): the recurrent agent `name` with
  table 6's settings (rbve.agents.recurrent_agents.recurrent_config), its core chosen by the
  observations ('r2d2' on images, 'mlp_lstm' on vectors) unless the overrides name a `network`.
- Transition data: `name`'s config (rbve.agents.config.agent_config), from table 5's Atari settings on
  an 'atari/...' task; with float action vectors (data_spec.float_actions), its head's float-action form
  (rbve.agents.config.for_float_actions: the decoupled discretised Q heads).
The overrides apply to the base config (table 5 or 6 included) before a float-action head is chosen.

A recurrent agent named on transition data, or a recurrent core set on it, is refused here, so "is this
run recurrent" has one answer: the data's.
"""

from __future__ import annotations

from typing import Any, Mapping

from rbve.agents import recurrent_agents
from rbve.agents.config import AGENTS, AgentConfig, agent_config, atari_config, for_float_actions
from rbve.environments import ATARI_PREFIX
from rbve.errors import ConfigError


def recurrent_core(data_spec: Any) -> str:
  """The recurrent core for a dataset's observations: 'r2d2' on images, 'mlp_lstm' on vectors."""
  return "r2d2" if data_spec.image_observations else "mlp_lstm"


def resolve(name: str, overrides: Mapping[str, Any], data_spec: Any, *, task: str = "") -> AgentConfig:
  """The AgentConfig agent `name` trains with on data of `data_spec` (rbve.datasets.DataSpec), evaluated
  on `task` (module docstring)."""
  overrides = dict(overrides)
  if data_spec.batches == "sequences":
    return recurrent_agents.recurrent_config(name, **{"network": recurrent_core(data_spec), **overrides})
  if name in recurrent_agents.RECURRENT_AGENTS and name not in AGENTS:
    raise ConfigError(
      f"{name} is a recurrent agent: it trains on sequences; pass a sequence loader (--loader sequences or rlu_dmlab)"
    )
  make = atari_config if task.startswith(ATARI_PREFIX) else agent_config
  config = make(name, **overrides)
  if data_spec.float_actions:
    config = for_float_actions(config)
  if config.recurrent:
    raise ConfigError(
      f"agent {name}: network={config.network!r} is a recurrent core, but the data are transitions "
      f"(loader kind {data_spec.batches!r}); pass a sequence loader (--loader sequences or rlu_dmlab)"
    )
  return config
