"""AgentConfig's fields belong to parts (the learner, heads, loss terms), each checking its own."""

from __future__ import annotations

import dataclasses

import pytest

from rbve.agents import config as config_lib
from rbve.agents import config_checks as C
from rbve.agents import heads
from rbve.agents.config import AgentConfig, agent_config
from rbve.agents.heads.q import PlainQ
from rbve.errors import ConfigError


def test_every_field_has_exactly_one_owner():
  owners = config_lib.field_owners()  # raises where two parts claim a field
  assert set(owners) == {f.name for f in dataclasses.fields(AgentConfig)}
  assert owners["ranking_beta"] == "Ranking" and owners["alpha_lr_factor"] == "AlphaTd"
  assert owners["rem_heads"] == "Rem" and owners["crr_weight"] == "CrrHead" and owners["burn_in"] == "RecurrentCore"
  assert owners["policy_update_period"] == "ActorCriticHead"  # inherited by TD3+BC's and CRR's heads
  assert owners["learning_rate"] == "learner"


@pytest.mark.parametrize(
  "name, field, value, message",
  [
    ("REM", "rem_heads", 0, "AgentConfig REM: rem_heads must be a positive integer, found 0"),
    ("BRr", "ranking_beta", 0.0, "AgentConfig BRr: ranking_beta must be > 0, found 0.0"),
    ("BRr", "ranking_values", "v", "ranking_values must be one of \\('q', 'qhat'\\), found 'v'"),
    ("BRr", "alpha_factor_mode", "adam", "alpha_factor_mode must be one of \\('step_size', 'gradient'\\)"),
    ("BCQ", "bcq_threshold", 1.5, "bcq_threshold must lie in \\[0, 1\\], found 1.5"),
    ("CRR", "crr_weight", "soft", "crr_weight must be one of \\('exp', 'binary'\\)"),
    ("TD3BC", "policy_update_period", 0, "policy_update_period must be a positive integer"),
    ("B", "action_bins", 1, "action_bins must be >= 2 \\(bins per action dimension\\), found 1"),
    ("B", "burn_in", -1, "burn_in must be an integer >= 0, found -1"),
    ("B", "lstm_size", 0, "lstm_size must be a positive integer, found 0 or None \\(the core's default\\)"),
    ("B", "max_grad_norm", 0.0, "max_grad_norm must be > 0 or None, found 0.0"),
    ("B", "target_tau", 0.0, "target_tau must lie in \\(0, 1\\], found 0.0"),
    ("B", "hidden_sizes", (8, 0), "hidden_sizes must be positive layer widths"),
    ("B", "extra_terms", (("nope", 1.0),), "extra_terms must be \\(key, coefficient\\) pairs"),
  ],
)
def test_each_part_checks_its_fields_by_name(name, field, value, message):
  with pytest.raises(ConfigError, match=message):
    agent_config(name, **{field: value})


def test_a_field_is_checked_whichever_agent_it_is_set_on():
  # rem_heads belongs to REM's head, yet a bad value is an error on any agent (it is a bad value).
  with pytest.raises(ConfigError, match="AgentConfig B: rem_heads must be a positive integer"):
    agent_config("B", rem_heads=-3)


def test_the_named_head_checks_the_combinations():
  with pytest.raises(ConfigError, match="head 'iqn' takes the backups \\('sarsa', 'max', 'double_q'\\)"):
    agent_config("IQN", backup="mc")
  with pytest.raises(ConfigError, match="head='bc' has no action values"):
    agent_config("BC", ranking_coef=0.1)
  with pytest.raises(ConfigError, match="head 'td3bc' composes no loss terms"):
    agent_config("TD3BC", cql_coef=0.1)


def test_a_registered_head_may_not_claim_a_field_another_part_owns():
  class Narrow(PlainQ):
    name = "narrow"
    config_fields = {"rem_heads": C.at_least(4, "a wide enough mixture")}

  heads.register("narrow", Narrow)
  try:
    with pytest.raises(ValueError, match="'rem_heads' has two owners: Rem and Narrow"):
      config_lib.field_owners()
  finally:
    del heads.HEADS["narrow"]
  assert config_lib.field_owners()["rem_heads"] == "Rem"
