"""The plain Q head: Q(s, .) = Linear(A)(torso(s))."""

from __future__ import annotations

from rbve.agents.heads.base import Head


class PlainQ(Head):
  name = "q"
  reparametrizable = True
  recurrent_ready = True
  reparametrized_head = "tanh"  # a reparametrised 'q' config builds the tanh x alpha head
