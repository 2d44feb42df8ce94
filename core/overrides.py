"""The one `--set FIELD=VALUE` parser (`rbve train`, `rbve evaluator` and the studies' commands).

  parse_overrides(['ranking_coef=0.1', 'hidden_sizes=(64, 64)', 'td_loss=huber'])
    -> {'ranking_coef': 0.1, 'hidden_sizes': (64, 64), 'td_loss': 'huber'}

A value is a Python literal ('0.1', '(64, 64)', '[1, 2]', "'x'"), true / false / none / null in any
case, or else the text itself. Field names may use '-' for '_'.
"""

from __future__ import annotations

import ast
from typing import Any, Iterable

from rbve.errors import ConfigError


def parse_value(text: str) -> Any:
  """'0.1' -> 0.1, '(64, 64)' -> (64, 64), 'true' -> True, 'none' -> None, 'huber' -> 'huber'."""
  lowered = text.strip().lower()
  if lowered in ("true", "false"):
    return lowered == "true"
  if lowered in ("none", "null"):
    return None
  try:
    return ast.literal_eval(text.strip())
  except (ValueError, SyntaxError):
    return text


def parse_overrides(items: Iterable[str] | None) -> dict[str, Any]:
  """['ranking_coef=0.1', ...] -> {'ranking_coef': 0.1, ...}; ConfigError for an item without '='."""
  out: dict[str, Any] = {}
  for item in items or []:
    if "=" not in item:
      raise ConfigError(f"--set {item!r}: expected FIELD=VALUE (an AgentConfig field, e.g. --set ranking_coef=0.1)")
    key, value = item.split("=", 1)
    key = key.strip().replace("-", "_")
    if not key:
      raise ConfigError(f"--set {item!r}: the field name is empty")
    out[key] = parse_value(value)
  return out
