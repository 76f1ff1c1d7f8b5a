"""How a closed-loop run can end (``record["reason"]``), and what counts as a success: declared once.

The headline measure is **goal, reachable**: the share of runs whose CommonRoad goal was reached
("goal_reached"), over the runs whose goal can be reached within the recorded window
(``record["goal_reachable"]``, ``warp_sp.scenes.scenario.goal_reachable``).

**Success** (``record["success"]``, shown beside it) is broader:

* "goal_reached": CommonRoad's goal test held at an executed step;
* "path_end": the ego came within 3 m of the route's end, where the route does not meet the goal
  at all (the route's end is the farthest a path-following planner can get);
* "window_end": a capped 15 s window ended without failure, where the goal's window lies beyond it.

Every other end is a failure: "goal_missed" (the goal lies on the route and the run passed its
range before its window opened, or reached the route's end without meeting it), "collision",
"off_road", "timeout", "no_feasible_trajectory", "planner_error".  See
``warp_sp.sim.closed_loop`` for when each is decided.
"""
from __future__ import annotations

#: The successes, then the failures (the column order of the outcome tables).
SUCCESS_REASONS = ("goal_reached", "path_end", "window_end")
FAILURE_REASONS = ("goal_missed", "collision", "off_road", "timeout", "no_feasible_trajectory", "planner_error")
OUTCOMES = SUCCESS_REASONS + FAILURE_REASONS


def is_success(reason) -> bool:
    """Whether a run that ended with ``reason`` is a success (the one definition)."""
    return reason in SUCCESS_REASONS


__all__ = ["SUCCESS_REASONS", "FAILURE_REASONS", "OUTCOMES", "is_success"]
