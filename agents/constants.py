"""Agent constants with one definition each (the registries define head and backup names:
rbve.agents.heads.HEADS, rbve.agents.backups.BACKUPS)."""

EVALUATION_EPSILON = 0.4**8  # Tables 4-6: epsilon of the evaluation policy.
