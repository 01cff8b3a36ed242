"""Baselines to compare LWLSPI against (numpy + scipy; may use sims, never pipeline).

- ``baselines.dp``: the "limit", finite-horizon dynamic programming with the known
  model on a grid over the true state, optimising the evaluation metric itself.
"""

from baselines.dp import Axis, FiniteHorizonDP, NotSolvedError, box_actions, limit_metrics

__all__ = ["Axis", "FiniteHorizonDP", "NotSolvedError", "box_actions", "limit_metrics"]
