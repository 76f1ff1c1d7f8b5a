"""Where the goal lies on the route, and the target speed that arrives there when it opens (ours).

The closed loop plans with a target speed (Eq. 7's speed term).  A goal whose time window opens
after the start is met only inside that window; a planner that drives at the nominal target speed
passes it early, and a route that ends at the goal's far end then ends the run before the goal
can be met.  ``goal_on_route`` finds once, per scene, the arc-length range of the reference path
that meets the goal, with the goal state's window and speed interval (``GoalOnRoute``);
``timed_v_target`` turns it into each cycle's target speed:

* a goal that may be met standing (no speed interval above 0) is approached to arrive in its range
  ``GOAL_DWELL_S`` before the window opens, aiming at the range's middle at a speed from which the
  ego can stop there (``GOAL_BRAKE``); from ``GOAL_ENTRY_M`` past its entry on (at most its middle)
  the target is 0: the ego waits inside, standing, until the window opens.  While it is awaited,
  every plan keeps its front behind the range's end (``GoalOnRoute.stop_line``, the evaluator's
  ``PlanningProblem.s_max``), so that the ego stops inside however short the range is;
* a goal with a speed interval above 0 must be passed moving: its range's middle is aimed at the
  middle of its window (at most ``GOAL_AIM_MAX_STEPS`` after it opens), so that a small lead or lag
  still falls inside the window;
* the target may rise above the nominal one where the window requires it, up to the top speed of
  the scene's sampling box (``warp_sp.scenes.scenario.goal_speed_cap``), the same cap
  ``goal_reachable`` assumes.

The episode ends a run as "goal_missed" when the ego passes the range before the window opens or
reaches the route's end with the goal on the route not met (``warp_sp.sim.outcomes``).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Optional

import numpy as np

#: [m] spacing of the path points probed for the goal's arc-length range
GOAL_PROBE_DS = 0.5
#: [m/s^2] the acceleration of the schedule the target speed follows (a comfortable one)
GOAL_SCHEDULE_ACCEL = 1.0
#: [m] from this far into the goal's range past its entry (at most its middle) the ego waits
GOAL_ENTRY_M = 2.0
#: [steps] a goal passed moving whose window is longer than this (or open-ended) is aimed this far after it opens
GOAL_AIM_MAX_STEPS = 100
#: [s] a goal that may be met standing is reached this long before its window opens, then waited for
GOAL_DWELL_S = 1.0
#: [m/s^2] the deceleration from which the target speed can still stop at the aim point
GOAL_BRAKE = 1.5
#: [m] the ego's centre this far past the range (before the window opens) has passed the goal
GOAL_PASS_M = 1.0
#: [m] while a goal that may be met standing is awaited, the ego's centre stays this far inside its range's end
GOAL_STOP_MARGIN = 0.5


@dataclass(frozen=True)
class GoalOnRoute:
    """The goal's place on the route: the arc-length range [s_lo, s_hi] [m] of reference-path
    points (d = 0, path heading) that meet the goal state, its step window [k_lo, k_hi] (0.1 s
    steps; k_hi 10**9 when open-ended) and its speed interval [v_lo, v_hi] [m/s] (0, inf when it
    has none).  ``timed``: the window opens after the first executed step."""

    s_lo: float
    s_hi: float
    k_lo: int
    k_hi: int
    v_lo: float = 0.0
    v_hi: float = math.inf
    timed: bool = True

    @property
    def may_stand(self) -> bool:
        """Whether the goal can be met standing (its speed interval holds 0)."""
        return self.v_lo <= 0.0

    @property
    def s_mid(self) -> float:
        """[m] the middle of the range: the point the schedule aims at."""
        return 0.5 * (self.s_lo + self.s_hi)

    @property
    def s_dwell(self) -> float:
        """[m] from here on (``GOAL_ENTRY_M`` past the entry, at most the middle) a goal that may be met
        standing is waited for."""
        return self.s_lo + min(GOAL_ENTRY_M, 0.5 * (self.s_hi - self.s_lo))

    @property
    def k_aim(self) -> float:
        """The step a goal passed moving is aimed at: the middle of its window (capped)."""
        return 0.5 * (self.k_lo + min(self.k_hi, self.k_lo + GOAL_AIM_MAX_STEPS))

    def stop_line(self, ego_length: float) -> float:
        """[m] the arc length the footprint's front must not pass while a goal that may be met standing
        is awaited (``PlanningProblem.s_max``): the ego's centre ``GOAL_STOP_MARGIN`` inside the range's
        end (not before its entry).  A receding-horizon planner that only follows a target speed of 0
        brakes too late for a short range; this line makes every plan stop inside it."""
        return max(self.s_lo, self.s_hi - GOAL_STOP_MARGIN) + 0.5 * float(ego_length)

    def as_record(self) -> dict:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else
                    (round(v, 3) if isinstance(v, float) else v)) for k, v in asdict(self).items()}


def goal_on_route(scene, goal_test=None) -> Optional[GoalOnRoute]:
    """The ``GoalOnRoute`` of a scene (``warp_sp.scenes.protocol.SceneLike``), or None when no
    path point ahead of the ego, before the route's end, meets the goal (a goal without a position,
    or one the route does not pass).  Each goal state is probed with the scene's own goal test at
    the first step of its window and a speed inside its interval; of the states the path meets,
    the one whose window opens first counts.  goal_test(x, y, heading, v, step) -> bool array: the
    goal test of many states at once (``StepChecker.goal_points``, the kernels); None: the scene's
    own ``is_goal_reached``, state by state."""
    path = scene.path
    s0 = float(scene.initial_state.s)
    s = np.arange(s0, min(float(scene.s_route_end), float(path.s[-1])), GOAL_PROBE_DS)
    if len(s) == 0:
        return None
    x, y, th = (np.interp(s, path.s, getattr(path, k)) for k in ("x", "y", "theta"))
    first = int(scene.t_start) + 1
    best = None
    for win, speeds in zip(scene.goal_windows(), scene.goal_speeds()):
        k_lo, k_hi = (first, 10 ** 9) if win is None else (max(int(win[0]), first), int(win[1]))
        if k_lo > k_hi:
            continue
        v_lo, v_hi = (0.0, math.inf) if speeds is None else (max(float(speeds[0]), 0.0), float(speeds[1]))
        v_probe = min(max(float(scene.v_target), v_lo), v_hi)
        if goal_test is not None:
            hit = np.asarray(goal_test(x, y, th, v_probe, k_lo), bool).reshape(len(s))
        else:
            hit = np.array([scene.is_goal_reached(float(a), float(b), float(c), v_probe, k_lo)
                            for a, b, c in zip(x, y, th)])
        if not hit.any():
            continue
        g = GoalOnRoute(float(s[hit].min()), float(s[hit].max()), k_lo, k_hi, v_lo, v_hi,
                        timed=bool(win is not None and win[0] > first))
        if best is None or g.k_lo < best.k_lo:
            best = g
    return best


def cruise_speed(dist: float, t: float, v: Optional[float], accel: float = GOAL_SCHEDULE_ACCEL) -> float:
    """[m/s] the speed to hold that covers ``dist`` [m] in ``t`` [s] (>= 0).

    v: the ego's speed [m/s]; None gives the average speed dist / t.  With v, the cruise speed v_c
    is reached from v at ``accel`` [m/s^2] first: dist = v_c t - (v_c - v) |v_c - v| / (2 accel), so
    a standing ego aims above the average speed (it loses distance while it speeds up) and a fast
    one below it.  Where no such v_c exists (the speed change takes longer than t at ``accel``),
    the end speed of the constant-acceleration ramp that covers dist in t: v_c = 2 dist / t - v."""
    if v is None or dist <= 0.0:
        return max(0.0, dist / t)
    short = dist - float(v) * t  # > 0: holding v arrives short, speed up
    at = accel * t
    disc = at * at - 2.0 * accel * abs(short)
    if disc >= 0.0:
        v_c = float(v) + math.copysign(at - math.sqrt(disc), short)
    else:  # out of reach at ``accel``: the ramp that arrives at t
        v_c = 2.0 * dist / t - float(v)
    return max(0.0, v_c)


def timed_v_target(v_nominal: float, s: float, step: int, goal: Optional[GoalOnRoute], dt: float,
                   v: Optional[float] = None, v_cap: Optional[float] = None,
                   accel: float = GOAL_SCHEDULE_ACCEL) -> float:
    """[m/s] the cycle's target speed at arc length ``s`` [m], absolute step ``step``, ego speed ``v``
    (see the module docstring).  ``v_nominal`` once the window is open, past the range, or without a
    timed goal.  ``v_cap``: the highest target [m/s] (the box's top speed; default ``v_nominal``)."""
    if goal is None or not goal.timed or step >= goal.k_lo or s > goal.s_hi:
        return float(v_nominal)
    cap = float(v_nominal) if v_cap is None else max(float(v_cap), float(v_nominal))
    dist = max(0.0, goal.s_mid - s)
    if goal.may_stand:
        if s >= goal.s_dwell:
            return 0.0  # inside, before the window: wait standing
        t = max((goal.k_lo - step) * dt - GOAL_DWELL_S, dt)
        v_c = min(cruise_speed(dist, t, v, accel), math.sqrt(2.0 * GOAL_BRAKE * dist))  # slow enough to stop there
    else:
        v_c = cruise_speed(dist, max((goal.k_aim - step) * dt, dt), v, accel)
    return float(min(cap, v_c))


def passed_early(goal: Optional[GoalOnRoute], s: float, step: int) -> bool:
    """Whether the ego at arc length ``s`` has passed the goal's range before its window opened."""
    return goal is not None and step < goal.k_lo and s > goal.s_hi + GOAL_PASS_M


def waiting_inside(goal: Optional[GoalOnRoute], s: float, step: int) -> bool:
    """Inside the goal's range before its window opens: the route's end (often just past such a
    goal) does not end the run, and the plans must stay on the mapped road."""
    return goal is not None and step < goal.k_lo and goal.s_lo <= s <= goal.s_hi + GOAL_PASS_M


__all__ = ["GoalOnRoute", "goal_on_route", "cruise_speed", "timed_v_target", "passed_early", "waiting_inside",
           "GOAL_PROBE_DS", "GOAL_SCHEDULE_ACCEL", "GOAL_ENTRY_M", "GOAL_AIM_MAX_STEPS", "GOAL_DWELL_S", "GOAL_BRAKE", "GOAL_PASS_M",
           "GOAL_STOP_MARGIN"]
