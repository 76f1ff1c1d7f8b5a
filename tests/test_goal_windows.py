"""Honest outcomes and arriving when the goal opens, on hand-built scenes (``helpers.straight_scene``:
a straight lane, a rectangular goal, the cache's NumPy checks): a late-window goal at the route's
end, a goal that needs more than the nominal speed, and the map's end inside a goal's range."""
import math

import numpy as np
import pytest

from warp_sp.core.evaluator import BatchEvaluator
from warp_sp.core.params import EvalConfig, PLANNING_WEIGHTS
from warp_sp.planners.registry import PlannerOptions, make_planner
from warp_sp.scenes.geometry import time_to_collision
from warp_sp.sim.closed_loop import run_scenario
from warp_sp.sim.goal_timing import goal_on_route

from .helpers import straight_scene


@pytest.fixture(scope="module")
def fop():
    ev = BatchEvaluator(EvalConfig(weights=PLANNING_WEIGHTS), device="cpu", cpu_threads=2)
    return make_planner("fop", 1000, ev, PlannerOptions())


def _xs(rec):
    return np.array([e[1] for e in rec["executed"]])


def test_a_late_window_at_the_routes_end_is_met_by_waiting_inside(fop):
    """The goal 100-110 m opens only in the last 0.2 s (steps 148-150) and the route ends at its far
    end: with the goal timing the ego enters early, waits inside behind the stop line and meets it;
    without, it drives through and past it, which is "goal_missed" (a failure), never a success."""
    sc = straight_scene(goal_x=(100.0, 110.0), goal_steps=(148, 150), route_end=110.0, map_end=200.0)
    g = goal_on_route(sc)
    assert g.timed and g.k_lo == 148 and 99.5 <= g.s_lo - 10.0 <= 100.5 and 109.0 <= g.s_hi - 10.0 <= 110.0
    rec = run_scenario(sc, fop)
    assert rec["reason"] == "goal_reached" and rec["success"] and rec["final_step"] == 148
    x = _xs(rec)
    assert x.max() <= 110.0 and 100.0 <= x[-1] <= 110.0  # inside, never past the range
    # a window that opens 5 s later: the ego waits inside, slowing behind the stop line, until it opens
    late = straight_scene(goal_x=(100.0, 110.0), goal_steps=(198, 200), route_end=110.0, map_end=200.0, n_steps=200)
    rec = run_scenario(late, fop)
    assert rec["reason"] == "goal_reached" and rec["final_step"] == 198
    x, v = _xs(rec), np.array([e[4] for e in rec["executed"]])
    assert 100.0 <= x[-20:].min() and x.max() <= 110.0 and v[-1] < v[-20]  # inside, slowing down
    rec = run_scenario(sc, fop, goal_timing=False)  # through the range (the route's end held it) and past
    assert rec["reason"] == "goal_missed" and not rec["success"] and rec["final_step"] < 148


def test_passing_the_range_before_the_window_opens_is_missed_at_once(fop):
    """Without the goal timing, a goal whose window opens after the ego has driven through it ends
    the run as "goal_missed" when the ego is 1 m past it, long before the route's end."""
    sc = straight_scene(goal_x=(40.0, 50.0), goal_steps=(140, 150), route_end=250.0, map_end=260.0)
    rec = run_scenario(sc, fop, goal_timing=False)
    assert rec["reason"] == "goal_missed" and not rec["success"] and not rec["path_end_reached"]
    assert 51.0 < _xs(rec)[-1] < 60.0


def test_a_route_that_does_not_meet_the_goal_ends_in_a_success(fop):
    """A goal beside the route (off the lane): nothing to meet on it, so the route's end is "path_end"."""
    sc = straight_scene(goal_x=(40.0, 80.0), goal_y=(4.0, 8.0), route_end=60.0, map_end=200.0)
    assert goal_on_route(sc) is None
    rec = run_scenario(sc, fop)
    assert rec["reason"] == "path_end" and rec["success"]


def test_a_fast_goal_raises_the_target_speed(fop):
    """The goal 200-230 m must be met at 12.5-16 m/s when it opens at step 150 (15 s), from 10 m/s
    with a nominal 12 m/s: an average of at least 13.3 m/s.  The timing raises the target above the
    nominal speed (within the box's 14 m/s top, the cap goal_reachable assumes) and the ego arrives
    moving; the nominal speed would arrive 20 m short."""
    sc = straight_scene(goal_x=(200.0, 230.0), goal_steps=(150, 170), goal_speeds=(12.5, 16.0), v0=10.0,
                        v_target=12.0, n_steps=170, route_end=240.0, map_end=260.0, path_length=320.0)
    rec = run_scenario(sc, fop)
    assert rec["reason"] == "goal_reached", rec["reason"]
    v = np.array([e[4] for e in rec["executed"]])
    assert v.max() > 12.5 and 12.5 <= v[-1] <= 16.0
    slow = run_scenario(sc, fop, goal_timing=False)
    assert slow["reason"] != "goal_reached"


def test_waiting_at_the_maps_end_inside_a_goal_never_leaves_the_map(fop):
    """The goal 95-130 m opens at step 140, the route ends at 105 m and the map at 110 m: the ego
    waits for the window inside the range; the plans stay before the map's end (s_max), the
    executed footprint never passes it, and the goal is met."""
    sc = straight_scene(goal_x=(95.0, 130.0), goal_steps=(140, 150), route_end=105.0, map_end=110.0, v0=12.0)
    assert sc.s_map_end == pytest.approx(120.0, abs=0.11)  # 110 m of x, the path starting at x = -10
    rec = run_scenario(sc, fop)
    assert rec["reason"] == "goal_reached", rec["reason"]
    front = _xs(rec) + 0.5 * EvalConfig().vehicle.length
    assert front.max() <= 110.0 + EvalConfig().road_tolerance + 1e-6


def test_the_records_carry_the_gap_and_the_time_to_collision(fop):
    """A car parked at 60 m on a route past it and no goal: the ego stops behind it and times out;
    the record's smallest gap is the rectangle distance to it and the time to collision is finite."""
    sc = straight_scene(goal_x=(150.0, 160.0), goal_y=(4.0, 8.0), parked=(60.0,), route_end=200.0, map_end=260.0,
                        n_steps=120)
    rec = run_scenario(sc, fop)
    assert rec["reason"] == "timeout"
    x_near = _xs(rec).max()  # the closest pose (a stopping plan may roll back a few centimetres)
    gap = (60.0 - 2.25) - (x_near + 0.5 * EvalConfig().vehicle.length)
    assert rec["min_obstacle_distance"] == pytest.approx(gap, abs=0.05)
    assert 0.0 < rec["min_ttc_s"] < 5.0


def test_time_to_collision_hand_computed():
    """Ego at x = 0 at 10 m/s towards a car standing at x = 20: the fronts meet when the gap
    20 - 2.25 - 4.569 / 2 = 15.4655 m is closed, at 1.547 s, i.e. at 1.6 s on the 0.1 s grid;
    no TTC when the ego stands or the car drives away as fast."""
    from warp_sp.core.containers import ObstaclePrediction
    ob = ObstaclePrediction.static([[20.0, 0.0, 0.0, 4.5, 1.8]], 10)
    assert time_to_collision(ob, 0, 0.0, 0.0, 0.0, 10.0, 4.569, 1.844) == pytest.approx(1.6)
    assert time_to_collision(ob, 0, 0.0, 0.0, 0.0, 0.2, 4.569, 1.844) == math.inf  # standing
    assert time_to_collision(ob, 0, 0.0, 5.0, 0.0, 10.0, 4.569, 1.844) == math.inf  # another lane
    moving = ObstaclePrediction(np.stack([np.stack([20.0 + np.arange(10.0), np.zeros(10)], -1)], 1),
                                np.zeros((10, 1)), np.ones((10, 1), bool), np.array([4.5]), np.array([1.8]))
    assert time_to_collision(moving, 0, 0.0, 0.0, 0.0, 10.0, 4.569, 1.844) == math.inf  # it drives away at 10 m/s


def test_the_common_set_is_the_goal_set():
    """J̄ is compared over the runs where every planner reached the goal: a run that ended at the
    route's end (a success) is left out of the common set."""
    from eval.sweep import summarize
    base = {"success": True, "J_total": 1.0, "mean_plan_cost": 1.0, "n_cycles": 1, "cycle_times_ms": [1.0]}
    run = {("fop", 125): [{"scenario_id": "a", "reason": "goal_reached", **base},
                          {"scenario_id": "b", "reason": "path_end", **base}],
           ("fop", 1000): [{"scenario_id": "a", "reason": "goal_reached", **base},
                           {"scenario_id": "b", "reason": "goal_reached", **base}]}
    assert summarize(run)["common_ids"] == ["a"]
