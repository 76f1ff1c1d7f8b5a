"""How a closed-loop run can end (``record["reason"]``), declared once; see ``warp_sp.sim.closed_loop``."""
from __future__ import annotations

#: How a closed-loop run can end (``record["reason"]``; see ``warp_sp.sim.closed_loop``), successes first.
SUCCESS_REASONS = ("goal_reached", "path_end", "window_end")
FAILURE_REASONS = ("collision", "off_road", "timeout", "no_feasible_trajectory", "planner_error")
OUTCOMES = SUCCESS_REASONS + FAILURE_REASONS


__all__ = ["SUCCESS_REASONS", "FAILURE_REASONS", "OUTCOMES"]
