"""Closed-loop simulation of a planner on a scene (method notes 1.6, the FISS+ protocol).

Every cycle (0.1 s) the planner gets the current Frenet state as a ``PlanningProblem``; the ego
then jumps to row 1 of the chosen plan (0.1 s later) and that row's full Frenet state is the
next start state: no re-projection, controller or noise.  With the paper's planners alone a
cycle without a plan ends the run; wrapped in ``warp_sp.planners.safety.SafePlanner`` (the default of
``warp_sp.planners.registry``) the safety layer keeps driving (the rest of the last plan, a stop, or an
emergency stop) and each cycle records which layer made the plan.  After each move the executed
pose is checked independently of the planner: against the obstacles' true oriented rectangles
(shapely), against the drivable area (the lanelet polygons), then the CommonRoad goal, then the
end of the reference path, then the time budget.

Goal timing (ours, ``goal_timing``; on by default; ``warp_sp.sim.goal_timing``): a goal whose time
window opens after the start sets each cycle's target speed so that the ego enters the goal's
range on the route shortly before the window opens and waits there (or, for a goal with a speed
interval, arrives when it opens), and while the goal is awaited the plans stay on the mapped road
(``PlanningProblem.s_max`` = the map's end along the path).

Off road: a run whose footprint starts outside the drivable area (an ego placed at the very end of
the map) is checked from its first pose inside it (``record["start_off_road"]``).

Outcomes (``record["reason"]``; the one definition of success is ``warp_sp.sim.outcomes``):
  success: "goal_reached" (CommonRoad GoalRegion.is_reached), "path_end" (within 3 m of the route's
           end, where the route does not meet the goal at all), "window_end" (the end of a capped
           15 s window reached without failure, only for scenes with ``scene.capped``; see
           ``warp_sp.scenes.scenario``);
  failure: "goal_missed" (the goal lies on the route and the run passed its range before its
           window opened, or reached the route's end without meeting it), "collision",
           "off_road" (the footprint left the drivable area), "timeout", "no_feasible_trajectory"
           (no plan at all: only without the safety layer, or when even the emergency stop is
           kinematically impossible), "planner_error" (an exception in ``plan``, its text in
           ``record["error"]``).
The safety margin: ``record["min_obstacle_distance"]`` (the smallest footprint-to-footprint gap)
and ``record["min_ttc_s"]`` (the smallest constant-velocity time to collision while the ego moved).
The paper's N_fail is ``record["planner_failed"]``: the planner itself (with its fallback) found
no feasible candidate in some cycle, whatever the safety layer then did.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import time
import traceback
from pathlib import Path
from typing import Callable, Iterable, Optional, Union

import numpy as np

from ..core.containers import TRAJ, EgoState
from ..core.cost import cost_terms, terms_dict
from ..core.params import CostWeights
from ..planners.base import PlanContext
from ..planners.safety import LAYER_CODE, LAYERS
from ..scenes.geometry import rect_overlap
from ..scenes.protocol import SceneLike
from ..scenes.scenario import EGO_LENGTH, EGO_WIDTH, Scene, ScenarioError, build_scene, scenario_id_of

from ..scenes.geometry import time_to_collision
from ..scenes.goal import ANGLE_INTERVAL_ERROR
from ..scenes.scenario import goal_speed_cap
from .goal_timing import GoalOnRoute, goal_on_route, passed_early, timed_v_target, waiting_inside
from .outcomes import FAILURE_REASONS, SUCCESS_REASONS
from .records import load_records, prepare_records



def executed_cost(v_target: float, s_d, s_dd, d, d_dd, s_ddd, d_ddd, min_center_dist,
                  weights: CostWeights = CostWeights(), dt: float = 0.1) -> dict:
    """Eq. 7 of the executed trajectory (n executed 0.1 s states), with the one NumPy
    implementation of the cost terms (``warp_sp.core.cost.cost_terms``) that the oracle uses too.

    All inputs are (n,) arrays per executed step [SI units]; min_center_dist is the smallest
    ego-obstacle centre distance at that step [m] (inf where no obstacle is present, giving 0).
    The time term is n dt.  Returns the terms (named as ``warp_sp.core.params.COST_TERMS``) and "total"."""
    return terms_dict(cost_terms(s_d, s_dd, d, d_dd, s_ddd, d_ddd, min_center_dist, v_target, weights, dt))


#: How a collision happened, after nuPlan's ``no_ego_at_fault_collisions`` metric: the ego stands
#: (speed <= STOPPED_SPEED); the obstacle stands; the obstacle comes from behind (its centre more
#: than 150 deg off the ego's heading, seen from the ego's rear axle, as nuPlan measures it); the
#: ego's front edge touches it; any other contact (lateral).  The ego is at fault for the
#: stopped-obstacle, front and lateral contacts.
COLLISION_TYPES = ("stopped_ego", "stopped_obstacle", "active_rear", "active_front", "active_lateral")
AT_FAULT_TYPES = ("stopped_obstacle", "active_front", "active_lateral")
STOPPED_SPEED = 0.05  #: [m/s] nuPlan's threshold of a standing vehicle
#: [m] the ego's rear axle behind its centre: b (centre of gravity to rear axle) of the default
#: vehicle, commonroad-vehicle-models parameters_vehicle3 (VW Vanagon), the CoG taken at the centre
REAR_AXLE_OFFSET = 1.4227


def classify_collision(scene: SceneLike, x: float, y: float, heading: float, speed: float, step: int,
                       ego_length: float = EGO_LENGTH, ego_width: float = EGO_WIDTH,
                       rear_axle: float = REAR_AXLE_OFFSET, assume_contact: bool = False) -> Optional[dict]:
    """What the ego rectangle at (x, y, heading) [m, rad], moving at ``speed`` [m/s], hits at
    absolute step ``step``: None without contact, else a dict with ``type`` (COLLISION_TYPES),
    ``at_fault``, the ``obstacle`` column, ``ego_speed`` and ``obstacle_speed`` [m/s] (from its
    positions one step apart).  With several obstacles in contact, one the ego is at fault for
    wins.  assume_contact: the caller's own test found a contact (``Episode``: the scene's
    ``collides``); where this test, rounding differently at touching distance, finds none, the
    nearest obstacle by centre distance is classified instead of returning None.
    rear_axle: [m] behind the centre, the point the "behind" angle is measured from.  NumPy only.
    Lateral contacts count as at fault (nuPlan: only where the ego straddles lanes or leaves the
    drivable area; we do not check that, so the count is conservative)."""
    ob = scene.obstacles
    if step < 0 or step >= ob.n_steps:
        return None
    idx = np.nonzero(ob.valid[step])[0]
    if len(idx) == 0:
        return None
    hit = rect_overlap(x, y, heading, ego_length, ego_width, ob.center[step, idx, 0], ob.center[step, idx, 1],
                       ob.heading[step, idx], ob.length[idx], ob.width[idx])
    if not hit.any():
        if not assume_contact:
            return None
        hit = np.zeros(len(idx), bool)
        hit[int(np.argmin(np.hypot(ob.center[step, idx, 0] - x, ob.center[step, idx, 1] - y)))] = True
    c, s = math.cos(heading), math.sin(heading)
    front = (x + 0.5 * ego_length * c, y + 0.5 * ego_length * s)  # the front edge: a rectangle of width 0
    ax, ay = x - rear_axle * c, y - rear_axle * s
    best = None
    for j in idx[hit]:
        j = int(j)
        other = step - 1 if step > 0 and ob.valid[step - 1, j] else (step + 1 if step + 1 < ob.n_steps
                                                                      and ob.valid[step + 1, j] else None)
        v_obs = (float(np.linalg.norm(ob.center[step, j] - ob.center[other, j])) / (abs(step - other) * scene.dt)
                 if other is not None else 0.0)
        dx, dy = ob.center[step, j, 0] - ax, ob.center[step, j, 1] - ay
        angle = abs(math.atan2(-s * dx + c * dy, c * dx + s * dy))
        if speed <= STOPPED_SPEED:
            kind = "stopped_ego"
        elif v_obs <= STOPPED_SPEED:
            kind = "stopped_obstacle"
        elif angle > math.radians(150.0):
            kind = "active_rear"
        elif bool(rect_overlap(front[0], front[1], heading + 0.5 * math.pi, ego_width, 0.0, ob.center[step, j, 0],
                               ob.center[step, j, 1], ob.heading[step, j], ob.length[j], ob.width[j])):
            kind = "active_front"
        else:
            kind = "active_lateral"
        info = {"type": kind, "at_fault": kind in AT_FAULT_TYPES, "obstacle": j, "ego_speed": float(speed),
                "obstacle_speed": v_obs}
        if best is None or (info["at_fault"] and not best["at_fault"]):
            best = info
    return best


def _stats(ms: list) -> dict:
    if not ms:
        return {"mean_cycle_ms": None, "p95_cycle_ms": None, "std_cycle_ms": None, "max_cycle_ms": None}
    a = np.asarray(ms)
    return {"mean_cycle_ms": float(a.mean()), "p95_cycle_ms": float(np.percentile(a, 95)),
            "std_cycle_ms": float(a.std()), "max_cycle_ms": float(a.max())}


def _finite_or_none(x: float) -> Optional[float]:
    return float(x) if x is not None and math.isfinite(x) else None


class Episode:
    """One closed-loop run of one scene, advanced cycle by cycle.

    ``context()`` gives the cycle's ``PlanContext``; ``advance(result, cycle_ms)`` executes the
    plan's first step, checks the new state and returns True when the run has ended;
    ``record()`` is the JSON-serialisable record.  ``run_scenario`` drives one episode with one
    planner; a lockstep driver can advance many episodes with one batched planner call."""

    def __init__(self, scene: SceneLike, planner_name: str, max_cycles: Optional[int] = None,
                 weights: CostWeights = CostWeights(), ego_length: float = EGO_LENGTH,
                 ego_width: float = EGO_WIDTH, window_end_is_success: bool = True, keep_plans: bool = False,
                 check_off_road: bool = True, goal_timing: bool = True, checks=None):
        self.scene = scene
        #: the step checks: a ``warp_sp.sim.step_checks.SlotChecks`` (the Warp kernels, one slot of
        #: a checker on the planner's device), or None: the scene's own methods (NumPy / CommonRoad)
        self.checks = checks
        self.goal_timing = goal_timing
        self._goal_found = False  # goal / timing: found at first use (with the kernels: after a refill's upload)
        self._goal: Optional[GoalOnRoute] = None
        self.v_cap = goal_speed_cap(float(scene.initial_pose[3]))
        self.planner_name = planner_name
        self.weights = weights
        self.ego_length, self.ego_width = float(ego_length), float(ego_width)
        self.window_end_is_success = window_end_is_success
        self.keep_plans = keep_plans
        self.check_off_road = check_off_road
        self.step = int(scene.t_start)
        self.ego = EgoState(**vars(scene.initial_state))
        x, y, th, v = (float(u) for u in scene.initial_pose)
        # A footprint that starts outside the drivable area (the ego placed at the very end of the
        # map) has not left it: the off-road check is armed at the first executed pose inside it.
        # (With the kernels it is asked at the first check: a lockstep refill uploads its slots once.)
        self._start_off_road: Optional[bool] = None
        self.road_armed = True
        self.poses = [[x, y, th]]
        if checks is None:
            self._resolve_start()
        self.executed = [[self.step, x, y, th, v, self.ego.s, self.ego.d]]
        self.cycle_ms: list = []
        self.plan_costs: list = []
        self.n_eval: list = []
        self.n_val: list = []
        self.n_feas: list = []
        self.layers: list = []
        self.n_fallback = 0
        self.stage_sum: dict = {}
        self.rows0: list = []  # row 0 of each executed plan = the executed state of that step
        self.dists: list = []
        self.min_rect = math.inf
        self.min_ttc = math.inf  # [s] the smallest constant-velocity time to collision while the ego moved
        self.plans: list = []
        self.reason: Optional[str] = None
        self.collision: Optional[dict] = None  # classify_collision of the colliding step
        self.success = False
        self.error: Optional[str] = None
        self.goal_hit = self.path_end_hit = False
        self.first_fail_cycle: Optional[int] = None
        self.previous_end: Optional[np.ndarray] = None  # the planner's own last end state
        limit = scene.n_steps - scene.t_start
        if max_cycles is not None:
            limit = min(limit, int(max_cycles))
        self.limit = limit
        self.n_cycles = 0
        self.done = False
        self._check_budget()

    @property
    def goal(self) -> Optional[GoalOnRoute]:
        """Where the goal lies on the route (None: the route does not meet it); its outcomes hold
        with or without the goal timing."""
        if not self._goal_found:
            self._goal = goal_on_route(self.scene, None if self.checks is None else self.checks.goal_points)
            self._goal_found = True
        return self._goal

    @goal.setter
    def goal(self, g: Optional[GoalOnRoute]) -> None:
        self._goal, self._goal_found = g, True

    @property
    def timing(self) -> Optional[GoalOnRoute]:
        """Ours: a goal whose time window opens later sets a target speed that arrives on time, and
        while it is awaited the plans stay on the mapped road (PlanningProblem.s_max)."""
        g = self.goal
        return g if self.goal_timing and g is not None and g.timed else None

    def _resolve_start(self) -> None:
        if self._start_off_road is None:
            x, y, th = self.poses[0]
            self._start_off_road = bool(self.check_off_road and self._off_road(x, y, th, self.ego_length, self.ego_width))
            self.road_armed = not self._start_off_road

    @property
    def start_off_road(self) -> bool:
        self._resolve_start()
        return bool(self._start_off_road)

    def _off_road(self, x: float, y: float, th: float, length: float, width: float) -> bool:
        if self.checks is not None:
            return self.checks.off_road(x, y, th, length, width)
        return bool(self.scene.off_road(x, y, th, length, width))

    def _check_budget(self) -> None:
        if not self.done and self.n_cycles >= self.limit:
            sc = self.scene
            if sc.capped and self.window_end_is_success and self.step >= sc.n_steps:
                self.reason, self.success = "window_end", True
            else:
                self.reason = "timeout"
            self.done = True

    def context(self) -> PlanContext:
        problem = self.scene.problem(self.ego, t0=self.step)
        if self.timing is not None and self.step < self.timing.k_lo:  # the goal is awaited
            s_max = float(self.scene.s_map_end)  # never off the mapped road
            if self.timing.may_stand:  # stop inside the range, however short
                s_max = min(s_max, self.timing.stop_line(self.ego_length))
            problem = dataclasses.replace(problem, v_target=timed_v_target(
                problem.v_target, self.ego.s, self.step, self.timing, self.scene.dt, v=self.ego.s_d,
                v_cap=self.v_cap), s_max=s_max)
        return PlanContext(problem=problem, step=self.step, previous_end=self.previous_end,
                           ego_poses=np.asarray(self.poses, dtype=np.float64), scene=self.scene)

    def fail(self, exc: BaseException, cycle_ms: float) -> None:
        """The planner raised: a recorded failure ("planner_error"), never a crash of the run."""
        self.cycle_ms.append(float(cycle_ms))
        self.reason = "planner_error"
        self.error = f"{type(exc).__name__}: {exc}\n{''.join(traceback.format_exception(exc, limit=5))}"
        self.done = True

    def advance(self, res, cycle_ms: float) -> bool:
        """Execute one cycle's ``PlanResult``; returns True when the run has ended.  (The lockstep
        loop calls the two halves itself, ``execute`` and ``conclude``, to check all its episodes'
        poses in one launch in between.)"""
        if self.execute(res, cycle_ms) is None:
            return True
        self.conclude()
        return self.done

    def execute(self, res, cycle_ms: float) -> Optional[np.ndarray]:
        """The first half of ``advance``: book the cycle and move the ego to the plan's row 1.
        Returns [x, y, heading, v, x0, y0] (the new pose and row 0's position) to check, or None
        when the run ended here (no plan)."""
        if self.done:
            raise RuntimeError("Episode.advance: the run has ended")
        sc = self.scene
        self.cycle_ms.append(float(cycle_ms))
        self.n_eval.append(int(res.n_evaluated))
        self.n_val.append(int(res.n_validated))
        self.n_feas.append(int(res.n_feasible))
        self.n_fallback += int(bool(res.fallback))
        failed = bool(getattr(res, "planner_failed", False)) or not res.success
        if failed and self.first_fail_cycle is None:
            self.first_fail_cycle = self.n_cycles
        for k, val in (res.timings or {}).items():
            self.stage_sum[k] = self.stage_sum.get(k, 0.0) + float(val)
        traj = None if res.trajectory is None else np.asarray(res.trajectory, dtype=np.float64)
        if not res.success or traj is None or traj.ndim != 2 or len(traj) < 2:
            self.layers.append(None)
            self.reason, self.done = "no_feasible_trajectory", True
            return None
        layer = getattr(res, "layer", None) or "planner"
        self.layers.append(layer)
        end = getattr(res, "end_state", None)
        self.previous_end = (np.asarray(end, dtype=np.float64).reshape(3).copy()
                             if layer == "planner" and end is not None and np.all(np.isfinite(end)) else None)
        self.n_cycles += 1
        self.plan_costs.append(float(res.cost))
        if self.keep_plans:
            self.plans.append(traj.tolist())
        r0, r1 = traj[0], traj[1]
        self.rows0.append(r0)
        # move: the ego jumps to plan point 1 with its full Frenet state
        self.ego = EgoState(s=float(r1[TRAJ["s"]]), s_d=float(r1[TRAJ["s_d"]]), s_dd=float(r1[TRAJ["s_dd"]]),
                            d=float(r1[TRAJ["d"]]), d_d=float(r1[TRAJ["d_d"]]), d_dd=float(r1[TRAJ["d_dd"]]))
        x, y, th, v = (float(r1[TRAJ[k]]) for k in ("x", "y", "theta", "v"))
        self.step += 1
        self.poses.append([x, y, th])
        self.executed.append([self.step, x, y, th, v, self.ego.s, self.ego.d])
        return np.array([x, y, th, v, float(r0[TRAJ["x"]]), float(r0[TRAJ["y"]])])

    def conclude(self, check=None) -> None:
        """The second half of ``advance``: the checks of the executed pose and the step's outcome.
        check: its ``PoseCheck`` when the caller checked many episodes in one launch; None: this
        episode's own checks (its checker slot, else the scene's own methods)."""
        sc = self.scene
        self._resolve_start()
        _, x, y, th, v = self.executed[-1][:5]
        el, ew = self.ego_length, self.ego_width
        x0, y0 = float(self.rows0[-1][TRAJ["x"]]), float(self.rows0[-1][TRAJ["y"]])
        if check is None and self.checks is not None:
            check = self.checks.check([x, y, th, v], self.step, [x0, y0])
        if check is None:
            self.dists.append(sc.min_center_distance(x0, y0, self.step - 1))
            self.min_rect = min(self.min_rect, sc.min_obstacle_distance(x, y, th, self.step, el, ew))
            self.min_ttc = min(self.min_ttc, time_to_collision(sc.obstacles, self.step, x, y, th, v, el, ew, sc.dt))
            hit = bool(sc.collides(x, y, th, self.step, el, ew))
        else:
            self.dists.append(check.center_dist)
            self.min_rect = min(self.min_rect, check.min_rect)
            self.min_ttc = min(self.min_ttc, check.ttc)
            hit = check.hit
        if hit:
            self.reason = "collision"
            self.collision = classify_collision(sc, x, y, th, v, self.step, el, ew, assume_contact=True)
        elif self._left_road(x, y, th, check):
            self.reason = "off_road"
        elif self._goal_reached(x, y, th, v, check):
            self.reason, self.success, self.goal_hit = "goal_reached", True, True
        elif passed_early(self.goal, self.ego.s, self.step):
            self.reason = "goal_missed"  # past the goal's range before its window opened
        elif self._route_end_ends_run():
            self.path_end_hit = True
            if self.goal is None:  # the route does not meet the goal: its end is where the run can get
                self.reason, self.success = "path_end", True
            else:  # the goal lies on the route and was not met
                self.reason = "goal_missed"
        if self.reason is not None:
            self.done = True
        self._check_budget()

    def _goal_reached(self, x: float, y: float, th: float, v: float, check) -> bool:
        if check is None:
            return bool(self.scene.is_goal_reached(x, y, th, v, self.step))
        if check.goal_error:  # as GoalArrays._angle_in
            raise AssertionError(ANGLE_INTERVAL_ERROR)
        return check.goal

    def _left_road(self, x: float, y: float, th: float, check=None) -> bool:
        """Whether this executed pose is off road after the footprint has been on it (the check is
        armed at the first pose inside the drivable area; from the start where that one is)."""
        if not self.check_off_road:
            return False
        outside = (bool(self.scene.off_road(x, y, th, self.ego_length, self.ego_width)) if check is None
                   else check.off_road)
        left = outside and self.road_armed and not self._out_only_past_route_end(x, y, th)
        self.road_armed = self.road_armed or not outside
        return left

    def _out_only_past_route_end(self, x: float, y: float, th: float) -> bool:
        """Whether the footprint leaves the road only beyond the route's end, where the run ends as
        "path_end" in this very step: the route often ends where the map does (SinD's maps end
        about 2 m past it), and a front bumper crossing that open end has not left the road.  The
        footprint is cut at the route's end (along the heading) and its rear part tested."""
        s_end = float(self.scene.s_route_end)
        front = s_end - self.ego.s  # [m] from the centre to the route's end, along the path
        if not (front < 0.5 * self.ego_length and self._route_end_ends_run()):
            return False
        rear = -0.5 * self.ego_length
        length = front - rear
        if length <= 0.0:
            return True
        mid = 0.5 * (front + rear)
        cx, cy = x + mid * math.cos(th), y + mid * math.sin(th)
        return not self._off_road(cx, cy, th, length, self.ego_width)

    def _route_end_ends_run(self) -> bool:
        """The ego is at the route's end (``reached_path_end``) and not inside the range of a goal
        whose window has not opened yet (``goal_timing.waiting_inside``: a route often ends just past
        such a goal, and the goal can still be met there)."""
        return self.scene.reached_path_end(self.ego.s) and not waiting_inside(self.goal, self.ego.s, self.step)

    def record(self) -> dict:
        sc = self.scene
        if self.rows0:
            R = np.asarray(self.rows0)
            terms = executed_cost(sc.v_target, R[:, TRAJ["s_d"]], R[:, TRAJ["s_dd"]], R[:, TRAJ["d"]],
                                  R[:, TRAJ["d_dd"]], R[:, TRAJ["s_ddd"]], R[:, TRAJ["d_ddd"]],
                                  np.asarray(self.dists), self.weights, sc.dt)
        else:
            terms = executed_cost(sc.v_target, *([[]] * 7), weights=self.weights, dt=sc.dt)
        cyc = self.cycle_ms
        n_plans = max(len(cyc), 1)
        n_layers = {name: sum(1 for l in self.layers if l == name) for name in LAYERS}
        rec = {
            "scenario_id": sc.scenario_id,
            "planner": self.planner_name,
            "success": bool(self.success),
            "reason": self.reason,
            "n_cycles": self.n_cycles,
            "final_step": self.step,
            "t_start": sc.t_start,
            "n_steps": sc.n_steps,
            "capped": bool(sc.capped),
            "v_target": float(sc.v_target),
            "goal": None if self.goal is None else self.goal.as_record(),
            "goal_timing": self.timing is not None,
            "start_off_road": self.start_off_road,
            "goal_reached": self.goal_hit,
            "path_end_reached": self.path_end_hit,
            "goal_reachable": getattr(sc, "goal_reachable", None),
            "planner_failed": self.first_fail_cycle is not None,
            "first_fail_cycle": self.first_fail_cycle,
            "layers": "".join(LAYER_CODE[l] for l in self.layers),
            "n_layers": n_layers,
            "safety_share": (1.0 - n_layers["planner"] / self.n_cycles) if self.n_cycles else None,
            "cycle_times_ms": [round(c, 4) for c in cyc],
            **_stats(cyc),
            "J_total": terms["total"],
            "J_terms": {k: v_ for k, v_ in terms.items() if k != "total"},
            "mean_plan_cost": float(np.mean(self.plan_costs)) if self.plan_costs else None,
            "min_obstacle_distance": _finite_or_none(self.min_rect),
            "min_ttc_s": _finite_or_none(self.min_ttc),
            "collision": self.collision,
            "n_fallback": int(self.n_fallback),
            "fallback_rate": self.n_fallback / n_plans if cyc else None,
            "mean_n_evaluated": float(np.mean(self.n_eval)) if self.n_eval else None,
            "mean_n_validated": float(np.mean(self.n_val)) if self.n_val else None,
            "mean_n_feasible": float(np.mean(self.n_feas)) if self.n_feas else None,
            "stage_ms": {k: 1e3 * s / n_plans for k, s in self.stage_sum.items()},
            "executed": [[int(e[0])] + [round(float(u), 5) for u in e[1:]] for e in self.executed],
            "error": self.error,
        }
        if self.keep_plans:
            rec["plans"] = self.plans
        return rec


CHECK_MODES = ("kernels", "scene")


def episode_checks(scene: SceneLike, mode: str, device="cpu", ego_length: float = EGO_LENGTH,
                   ego_width: float = EGO_WIDTH):
    """The ``Episode.checks`` of a per-scenario run: a one-slot ``StepChecker`` on ``device`` for
    ``mode`` "kernels" where the scene has the tables (a cached scene), else None (its own methods)."""
    if mode not in CHECK_MODES:
        raise ValueError(f"checks: {mode!r} is not one of {', '.join(CHECK_MODES)}")
    if mode == "scene":
        return None
    from .step_checks import own_checks
    return own_checks(scene, device, ego_length, ego_width)


def run_scenario(scene: SceneLike, planner, max_cycles: Optional[int] = None, progress: Optional[Callable] = None,
                 weights: Optional[CostWeights] = None, ego_length: float = EGO_LENGTH,
                 ego_width: float = EGO_WIDTH, window_end_is_success: bool = True,
                 keep_plans: bool = False, check_off_road: bool = True, on_cycle: Optional[Callable] = None,
                 goal_timing: bool = True, checks: str = "kernels") -> dict:
    """Run ``planner`` closed loop on ``scene``; returns a JSON-serialisable record.

    planner: ``warp_sp.planners.base.Planner`` (``reset()`` is called first); wrap it in
      ``warp_sp.planners.safety.SafePlanner`` for the safety layer (``warp_sp.planners.registry`` does).
    max_cycles: stop after this many cycles (failure "timeout" unless a success came first).
    progress: optional callback(step, record_so_far) after every cycle.
    weights: cost weights of the executed cost (Eq. 7); None (default) takes the planner's own
      (``planner.evaluator.config.weights``), so that plans and the executed run are priced alike.
    window_end_is_success: for capped scenes, reaching n_steps is "window_end" (success)
      instead of "timeout".
    keep_plans: also store every cycle's chosen trajectory (large) under "plans".
    check_off_road: end the run as "off_road" when the ego footprint leaves the drivable area.
    goal_timing: a goal whose time window opens later lowers the target speed so that the ego
      arrives when it opens (``warp_sp.sim.goal_timing``; ours, on by default).
    on_cycle: optional callback(ctx, result) after each plan call (e.g. a plot recorder).
    checks: "kernels" (default): a cached scene's step checks run as the Warp kernels of
      ``kernels.episode`` on the planner's evaluator device (the lockstep loop's code); "scene":
      the scene's own NumPy methods (the reference).  A scene built from CommonRoad always uses
      its own (CommonRoad's goal test, shapely's road area).

    Record keys: scenario_id, planner, success, reason, n_cycles, final_step, cycle_times_ms,
    mean/p95/std/max_cycle_ms, J_total, J_terms, mean_plan_cost (the mean cost of the chosen plan
    per cycle, Eq. 7 over the plan's own horizon), min_obstacle_distance (rectangle distance [m],
    None if never any obstacle), collision (``classify_collision`` of the
    colliding step: type, at_fault, obstacle, speeds; None without one), n_fallback,
    fallback_rate, layers (one letter per cycle, see ``warp_sp.planners.safety.LAYER_CODE``), n_layers, safety_share, planner_failed (the planner itself found
    nothing feasible in some cycle: the paper's N_fail), first_fail_cycle, goal_reachable,
    mean_n_evaluated, mean_n_validated, mean_n_feasible, stage_ms (mean ms per timing key),
    executed (list of [step, x, y, heading, v, s, d], initial state first), goal_reached,
    path_end_reached, capped, n_steps, t_start, v_target, error."""
    planner.reset()
    if weights is None:
        ev = getattr(planner, "evaluator", None)
        weights = ev.config.weights if ev is not None else CostWeights()
    ep = Episode(scene, getattr(planner, "name", type(planner).__name__), max_cycles, weights, ego_length,
                 ego_width, window_end_is_success, keep_plans, check_off_road, goal_timing,
                 checks=episode_checks(scene, checks, getattr(getattr(planner, "evaluator", None), "device", "cpu"),
                                       ego_length, ego_width))
    while not ep.done:
        ctx = ep.context()
        t = time.perf_counter()
        try:
            res = planner.plan(ctx)
        except Exception as e:  # noqa: BLE001 - a crashing planner is a recorded failure
            ep.fail(e, (time.perf_counter() - t) * 1e3)
            break
        ep.advance(res, (time.perf_counter() - t) * 1e3)
        if on_cycle is not None:
            on_cycle(ctx, res)
        if progress is not None:
            progress(ep.step, {"n_cycles": ep.n_cycles})
    return ep.record()


def run_many(scenes_or_paths: Iterable[Union[Scene, str, os.PathLike]], make_planner: Callable[[], object],
             out_jsonl: Union[str, os.PathLike], resume: bool = True, progress: bool = True,
             scene_kwargs: Optional[dict] = None, **run_kwargs) -> list:
    """Run many scenarios, one JSON line per scenario in ``out_jsonl`` (flushed after each).

    scenes_or_paths: Scene objects or scenario file paths (loaded with ``build_scene``).
    make_planner: () -> Planner, called once; ``run_scenario`` resets it per scenario.
    resume: skip scenario ids already in the file (otherwise the file is overwritten).
    A file that fails to load is written as {"scenario_id", "skipped": true, "reason"}.
    Returns the records written by this call."""
    from tqdm import tqdm

    out = Path(out_jsonl)
    items = list(scenes_or_paths)
    done = prepare_records(out, resume)
    planner = make_planner()
    written = []

    def _sid(it) -> str:
        return it.scenario_id if isinstance(it, Scene) else scenario_id_of(it)

    todo = [it for it in items if _sid(it) not in done]
    bar = tqdm(todo, disable=not progress, desc="scenarios", unit="scn")
    n_ok = 0
    with open(out, "a") as f:
        for it in bar:
            sid = _sid(it)
            if isinstance(it, Scene):
                scene = it
            else:
                try:
                    scene = build_scene(it, **(scene_kwargs or {}))
                except ScenarioError as e:
                    rec = {"scenario_id": sid, "skipped": True, "reason": str(e)}
                    f.write(json.dumps(rec) + "\n")
                    f.flush()
                    written.append(rec)
                    continue
            rec = run_scenario(scene, planner, **run_kwargs)
            n_ok += int(rec["success"])
            f.write(json.dumps(rec) + "\n")
            f.flush()
            written.append(rec)
            bar.set_postfix(success=f"{n_ok}/{len(written)}")
    return written


__all__ = ["Episode", "run_scenario", "episode_checks", "CHECK_MODES", "classify_collision", "COLLISION_TYPES", "AT_FAULT_TYPES", "run_many", "executed_cost", "load_records", "SUCCESS_REASONS", "FAILURE_REASONS"]
