"""Checks of AgentConfig fields, declared by the part that owns each field.

An agent is one flat frozen AgentConfig (one record, one `--set field=value`), but its fields belong to
parts: the learner (rbve.agents.config.LEARNER_FIELDS), each head (`Head.config_fields`), each loss term
(`Term.config_fields`; the alpha step's are its terms'). A part declares its fields with one check each:

  config_fields = {"rem_heads": positive_int, "bcq_threshold": unit_interval, "crr_weight": one_of("exp", "binary")}

and a head checks combinations of fields in `Head.check_config(config)`. `owners()` maps every field to the
part that owns it (tests/agents/test_config.py checks that every field has exactly one owner).
"""

from __future__ import annotations

from typing import Any, Callable

from rbve.errors import ConfigError

# check(value) -> None or the complaint ("must be ..."), which the caller prefixes with the agent and field.
Check = Callable[[Any], "str | None"]


def _is_number(value: Any) -> bool:
  return isinstance(value, (int, float)) and not isinstance(value, bool)


def one_of(*options: Any) -> Check:
  options = tuple(options[0]) if len(options) == 1 and isinstance(options[0], (tuple, list)) else options

  def check(value: Any) -> str | None:
    return None if value in options else f"must be one of {options}, found {value!r}"

  return check


def positive_int(value: Any) -> str | None:
  if isinstance(value, bool) or not isinstance(value, int) or value < 1:
    return f"must be a positive integer, found {value!r}"
  return None


def non_negative_int(value: Any) -> str | None:
  if isinstance(value, bool) or not isinstance(value, int) or value < 0:
    return f"must be an integer >= 0, found {value!r}"
  return None


def non_negative(value: Any) -> str | None:
  return None if _is_number(value) and value >= 0 else f"must be a number >= 0, found {value!r}"


def positive(value: Any) -> str | None:
  if not _is_number(value) or not value >= 0:
    return f"must be a number >= 0, found {value!r}"
  return None if value > 0 else f"must be > 0, found {value!r}"


def unit_interval(value: Any) -> str | None:
  return None if _is_number(value) and 0.0 <= value <= 1.0 else f"must lie in [0, 1], found {value!r}"


def boolean(value: Any) -> str | None:
  return None if isinstance(value, bool) else f"must be True or False, found {value!r}"


def optional(check: Check, none_means: str = "") -> Check:
  def checked(value: Any) -> str | None:
    if value is None:
      return None
    found = check(value)
    return None if found is None else found + (f" or None ({none_means})" if none_means else " or None")

  return checked


def at_least(minimum: int, what: str) -> Check:
  def check(value: Any) -> str | None:
    found = positive_int(value)
    if found is not None:
      return found
    return None if value >= minimum else f"must be >= {minimum} ({what}), found {value!r}"

  return check


def check_fields(config: Any, fields: dict[str, Check]) -> None:
  """Raises ConfigError naming the agent, the field and what it must be, for the first field that fails."""
  for name, check in fields.items():
    complaint = check(getattr(config, name))
    if complaint is not None:
      raise ConfigError(f"AgentConfig {config.name}: {name} {complaint}")


def own_fields(part: type) -> dict[str, Check]:
  """The fields a head or term class declares itself (not those it inherits)."""
  return dict(vars(part).get("config_fields", {}))
