"""Closed-loop recording, executed cost, resume of run_many, failure reasons."""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from warp_sp.sim.closed_loop import executed_cost, run_many, run_scenario
from warp_sp.sim.records import load_records
from warp_sp.core.containers import TRAJ, TRAJ_FIELDS, ObstaclePrediction
from warp_sp.core.params import CostWeights
from warp_sp.planners.base import PlanResult
from warp_sp.core.refpath import frenet_to_cartesian_xy, interpolate
from warp_sp.scenes.scenario import build_scene

DATA = Path(__file__).resolve().parent.parent / "data" / "scenarios"
FILES = sorted(DATA.glob("*.xml.gz"))

pytestmark = pytest.mark.skipif(len(FILES) < 3, reason="bundled scenarios missing")


class ConstantVelocityPlanner:
    """Keeps s_d and d: s_k = s0 + s_d0 t_k, 3 s long (a stub in Frenet)."""

    name = "cv_stub"

    def __init__(self):
        self.calls = 0
        self.resets = 0

    def reset(self):
        self.resets += 1

    def plan(self, ctx):
        self.calls += 1
        p = ctx.problem
        e = p.ego
        assert ctx.step == p.t0 and ctx.ego_poses.shape[1] == 3
        K = 30
        t = np.arange(K) * 0.1
        tr = np.zeros((K, len(TRAJ_FIELDS)))
        s = e.s + e.s_d * t
        tr[:, TRAJ["t"]] = t
        tr[:, TRAJ["s"]] = s
        tr[:, TRAJ["s_d"]] = e.s_d
        tr[:, TRAJ["d"]] = e.d
        tr[:, [TRAJ["x"], TRAJ["y"]]] = frenet_to_cartesian_xy(p.path, s, np.full(K, e.d))
        tr[:, TRAJ["theta"]] = interpolate(p.path, s)["theta"]
        tr[:, TRAJ["v"]] = e.s_d
        return PlanResult(True, tr, end_state=np.array([e.d, e.s_d, 3.0]), cost=2.5, n_evaluated=7,
                          n_validated=3, n_feasible=2, fallback=self.calls % 2 == 0,
                          timings={"eval": 1e-3})


class FailingPlanner:
    name = "fail"

    def reset(self):
        pass

    def plan(self, ctx):
        return PlanResult(False)


@pytest.fixture(scope="module")
def scenes():
    return [build_scene(f) for f in FILES[:3]]


def test_executed_cost_hand_computed():
    w = CostWeights(w_v=0.1, t_tail=0.0)  # the paper's weights
    r = executed_cost(10.0, s_d=[8.0, 9.0], s_dd=[1.0, 0.0], d=[0.5, 0.0], d_dd=[0.0, 2.0],
                      s_ddd=[3.0, 0.0], d_ddd=[0.0, 1.0], min_center_dist=[10.0, math.inf], weights=w, dt=0.1)
    assert r["speed"] == pytest.approx(0.1 * (4 + 1) * 0.1)
    assert r["accel"] == pytest.approx(10 * (1 + 4) * 0.1)
    assert r["jerk"] == pytest.approx(10 * (9 + 1) * 0.1)
    assert r["obstacle"] == pytest.approx(100 * math.exp(-1.0) * 0.1)
    assert r["lateral"] == pytest.approx(10 * 0.25 * 0.1)
    assert r["time"] == pytest.approx(0.2)
    assert r["total"] == pytest.approx(0.05 + 5 + 10 + 10 * math.exp(-1.0) + 0.25 + 0.2)
    w2 = CostWeights(w_d=0.0, w_t=2.0)
    assert executed_cost(10.0, [10.0], [0.0], [0.0], [0.0], [0.0], [0.0], [1.0], w2, 0.1)["total"] == pytest.approx(0.2)
    with pytest.raises(ValueError):
        executed_cost(10.0, [1.0, 2.0], [0.0], [0.0], [0.0], [0.0], [0.0], [1.0])


def test_run_scenario_records(scenes):
    sc = dataclasses.replace(scenes[0], obstacles=ObstaclePrediction.empty(scenes[0].obstacles.n_steps))
    pl = ConstantVelocityPlanner()
    rec = run_scenario(sc, pl)
    json.dumps(rec)  # serialisable
    assert pl.resets == 1
    assert rec["success"] and rec["reason"] in ("goal_reached", "path_end", "window_end")
    n = rec["n_cycles"]
    assert n >= 1 and len(rec["cycle_times_ms"]) == n == pl.calls
    assert len(rec["executed"]) == n + 1 and rec["executed"][0][0] == sc.t_start
    assert rec["executed"][-1][0] == sc.t_start + n
    steps = [e[0] for e in rec["executed"]]
    assert steps == list(range(sc.t_start, sc.t_start + n + 1))
    # constant speed and offset: the executed states follow the stub exactly
    s = np.array([e[5] for e in rec["executed"]])
    np.testing.assert_allclose(np.diff(s), sc.initial_state.s_d * 0.1, atol=1e-4)
    assert rec["mean_plan_cost"] == pytest.approx(2.5)
    assert rec["mean_n_evaluated"] == 7 and rec["mean_n_validated"] == 3
    assert rec["n_fallback"] == n // 2
    assert rec["stage_ms"]["eval"] == pytest.approx(1.0)
    assert rec["min_obstacle_distance"] is None  # no obstacles at all
    # executed cost (a planner without an evaluator: the default preset, "ours": w_v = 1; an executed
    # run has no speed cost-to-go): no obstacle term, v, d constant
    v0, d0 = sc.initial_state.s_d, sc.initial_state.d
    exp = 1.0 * (sc.v_target - v0) ** 2 * 0.1 * n + 10 * d0 ** 2 * 0.1 * n + n * 0.1
    assert rec["J_total"] == pytest.approx(exp, rel=1e-6)
    assert rec["J_terms"]["obstacle"] == 0.0


def test_collision_is_detected(scenes):
    sc0 = scenes[0]
    s_box = sc0.initial_state.s + max(sc0.initial_state.s_d, 1.0) * 2.0 + 6.0
    r = interpolate(sc0.path, s_box)
    xy = frenet_to_cartesian_xy(sc0.path, s_box, sc0.initial_state.d)
    box = ObstaclePrediction.static([[xy[0], xy[1], r["theta"], 4.0, 2.0]], sc0.obstacles.n_steps)
    sc = dataclasses.replace(sc0, obstacles=box)
    if sc0.initial_state.s_d < 1.0:
        pytest.skip("ego too slow to reach the box")
    rec = run_scenario(sc, ConstantVelocityPlanner())
    assert not rec["success"] and rec["reason"] == "collision"
    assert rec["min_obstacle_distance"] == 0.0
    assert rec["J_terms"]["obstacle"] > 0
    # driving at constant speed into a standing box: the ego's fault
    assert rec["collision"]["type"] == "stopped_obstacle" and rec["collision"]["at_fault"]
    assert rec["collision"]["obstacle"] == 0 and rec["collision"]["ego_speed"] > 1.0


def test_failing_planner(scenes):
    rec = run_scenario(scenes[0], FailingPlanner())
    assert rec["success"] is False and rec["reason"] == "no_feasible_trajectory"
    assert rec["n_cycles"] == 0 and len(rec["cycle_times_ms"]) == 1
    assert len(rec["executed"]) == 1


def test_timeout_with_max_cycles(scenes):
    rec = run_scenario(scenes[0], ConstantVelocityPlanner(), max_cycles=3)
    if rec["reason"] != "collision":
        assert rec["reason"] == "timeout" and rec["n_cycles"] == 3 and not rec["success"]


def test_run_many_resume(tmp_path):
    out = tmp_path / "res.jsonl"
    paths = [str(f) for f in FILES[:3]]
    bad = tmp_path / "broken.xml"
    bad.write_text("<commonRoad><oops")
    items = paths + [str(bad)]
    made = []

    def make():
        made.append(ConstantVelocityPlanner())
        return made[-1]

    recs = run_many(items, make, out, progress=False)
    assert len(recs) == 4
    lines = out.read_text().splitlines()
    assert len(lines) == 4
    skipped = [json.loads(x) for x in lines if json.loads(x).get("skipped")]
    assert len(skipped) == 1 and skipped[0]["scenario_id"] == "broken" and "broken.xml" in skipped[0]["reason"]
    full = {json.loads(x)["scenario_id"]: json.loads(x) for x in lines}

    # "kill": keep the first line and half of the second (a cut write)
    out.write_text(lines[0] + "\n" + lines[1][: len(lines[1]) // 2])
    recs2 = run_many(items, make, out, progress=False)
    assert len(recs2) == 3  # the cut line is redone
    got = load_records(out)
    ids = [r["scenario_id"] for r in got]
    assert sorted(ids) == sorted(full) and len(ids) == len(set(ids))
    for r in got:
        if not r.get("skipped"):
            assert r["reason"] == full[r["scenario_id"]]["reason"]
            assert r["n_cycles"] == full[r["scenario_id"]]["n_cycles"]
    # a complete file: nothing to do
    assert run_many(items, make, out, progress=False) == []
    assert len(load_records(out)) == 4
    # resume=False starts over
    assert len(run_many(items[:1], make, out, resume=False, progress=False)) == 1
    assert len(load_records(out)) == 1


def test_cruise_speed_hand_computed():
    """The cruise speed reached at 1 m/s^2 that still covers e in t:
    e = v_c t - (v_c - v) |v_c - v| / (2 a); where out of reach, the ramp's end speed 2 e / t - v."""
    from warp_sp.sim.goal_timing import GOAL_SCHEDULE_ACCEL, cruise_speed
    assert GOAL_SCHEDULE_ACCEL == 1.0
    # standing, 37.5 m in 10 s: 5 s to 5 m/s (12.5 m), then 5 s at 5 m/s (25 m); the average is 3.75
    assert cruise_speed(37.5, 10.0, 0.0) == pytest.approx(5.0)
    assert cruise_speed(37.5, 10.0, None) == pytest.approx(3.75)
    assert cruise_speed(37.5, 10.0, 3.75) == pytest.approx(3.75)  # at the average already: hold it
    v_c = cruise_speed(37.5, 10.0, 5.0)  # too fast: brake to v_c, e = v_c t + (v - v_c)^2 / 2
    assert v_c == pytest.approx(5.0 - (10.0 - 75.0 ** 0.5)) and v_c * 10 + (5 - v_c) ** 2 / 2 == pytest.approx(37.5)
    assert cruise_speed(60.0, 10.0, 0.0) == pytest.approx(12.0)  # out of reach at 1 m/s^2: the ramp
    assert cruise_speed(60.0, 10.0, 11.5) == pytest.approx(0.5)
    assert cruise_speed(60.0, 10.0, 14.0) == 0.0
    assert cruise_speed(60.0, 10.0, 1.0) == pytest.approx(11.0)  # continuous where it just fits
    assert cruise_speed(60.0 + 1e-6, 10.0, 1.0) == pytest.approx(11.0, abs=1e-5)
    assert cruise_speed(37.5, 10.0, 0.0, accel=2.0) == pytest.approx(20.0 - 250.0 ** 0.5)
    assert cruise_speed(0.0, 10.0, 3.0) == 0.0


def test_timed_v_target_enters_and_waits_hand_computed():
    """A goal that may be met standing: aim at the range's middle 1 s before the window opens,
    slow enough to stop there at 1.5 m/s^2; from 2 m past the entry (at most the middle) wait (0);
    the nominal speed once open, past the range, or for a goal that is open from the start."""
    from warp_sp.sim.goal_timing import GOAL_BRAKE, GOAL_DWELL_S, GOAL_ENTRY_M, GoalOnRoute, timed_v_target
    assert (GOAL_ENTRY_M, GOAL_DWELL_S, GOAL_BRAKE) == (2.0, 1.0, 1.5)
    g = GoalOnRoute(100.0, 110.0, 60, 70)  # the range 100-110 m, open at steps 60-70
    assert g.may_stand and g.s_mid == 105.0 and g.s_dwell == 102.0
    # 55 m from 50 m at step 0, standing, to arrive at step 50: out of reach at 1 m/s^2 (the ramp:
    # 22 m/s), capped by the stop at 105 m, sqrt(2 * 1.5 * 55) = 12.85 m/s, and by the box's top
    assert timed_v_target(14.0, 50.0, 0, g, 0.1, v=0.0) == pytest.approx(165.0 ** 0.5)
    assert timed_v_target(10.0, 50.0, 0, g, 0.1, v=0.0) == pytest.approx(10.0)  # nominal is the cap ...
    assert timed_v_target(10.0, 50.0, 0, g, 0.1, v=0.0, v_cap=17.0) == pytest.approx(165.0 ** 0.5)  # ... unless raised
    # far: 75 m in 8 s from 9 m/s: cruise 9 + 8 - sqrt(58) (holding 9 m/s falls 3 m short)
    assert timed_v_target(14.0, 30.0, 0, GoalOnRoute(100.0, 110.0, 90, 95), 0.1, v=9.0) == pytest.approx(17 - 58 ** 0.5)
    # 0.5 m before the dwell point: 3.5 m to the middle; 5 s from standing: 5 - sqrt(18)
    assert timed_v_target(14.0, 101.5, 0, g, 0.1, v=0.0) == pytest.approx(5.0 - 18.0 ** 0.5)
    # 1 s left at 3 m/s: cruise 4 m/s, capped by the stop: sqrt(2 * 1.5 * 3.5)
    assert timed_v_target(14.0, 101.5, 40, g, 0.1, v=3.0) == pytest.approx(10.5 ** 0.5)
    assert timed_v_target(14.0, 102.0, 40, g, 0.1, v=3.0) == 0.0  # at the dwell point: wait
    assert timed_v_target(14.0, 109.0, 40, g, 0.1, v=0.0) == 0.0  # inside: wait
    assert timed_v_target(14.0, 109.0, 60, g, 0.1, v=0.0) == 14.0  # open: nominal
    assert timed_v_target(14.0, 111.0, 40, g, 0.1, v=5.0) == 14.0  # past the range: nominal
    assert timed_v_target(14.0, 50.0, 0, None, 0.1, v=0.0) == 14.0
    assert timed_v_target(14.0, 50.0, 0, GoalOnRoute(100.0, 110.0, 1, 70, timed=False), 0.1, v=0.0) == 14.0
    assert GoalOnRoute(100.0, 103.0, 60, 70).s_dwell == 101.5  # a short range: wait from its middle
    # the stop line: the ego's centre 0.5 m inside the range's end, plus half the ego's length
    assert g.stop_line(4.0) == pytest.approx(109.5 + 2.0)


def test_timed_v_target_passes_a_moving_goal_mid_window_hand_computed():
    """A goal with a speed interval is passed moving: its range's middle is aimed at the middle of
    its window, without the dwell and the stop cap; the target may rise above the nominal speed up
    to the box's top."""
    from warp_sp.sim.goal_timing import GoalOnRoute, timed_v_target
    g = GoalOnRoute(200.0, 260.0, 150, 160, v_lo=13.0, v_hi=15.0)  # 230 m at step 155
    assert not g.may_stand and g.s_mid == 230.0 and g.k_aim == 155.0
    # 230 m in 15.5 s from 13.5 m/s: holding it falls 20.75 m short; cruise above the nominal 13.5
    v_c = timed_v_target(13.5, 0.0, 0, g, 0.1, v=13.5, v_cap=17.0)
    assert v_c == pytest.approx(13.5 + 15.5 - (15.5 ** 2 - 2 * 20.75) ** 0.5)
    assert v_c * 15.5 - (v_c - 13.5) ** 2 / 2 == pytest.approx(230.0)
    assert timed_v_target(13.5, 0.0, 0, g, 0.1, v=13.5) == 13.5  # without a cap above the nominal speed
    # an open-ended window is aimed 50 steps (GOAL_AIM_MAX_STEPS / 2) after it opens
    assert GoalOnRoute(200.0, 260.0, 150, 10 ** 9, v_lo=5.0).k_aim == 200.0


def test_goal_speed_cap_is_goal_reachables():
    """One speed cap for the goal timing and goal_reachable: the box's top speed, or v0 above it."""
    from warp_sp.core.params import adaptive_top_speed
    from warp_sp.scenes.scenario import goal_speed_cap
    assert goal_speed_cap(5.0) == adaptive_top_speed(5.0) == 14.0
    assert goal_speed_cap(20.0) == adaptive_top_speed(20.0) == 25.0
    assert goal_speed_cap(20.0, v_max=14.0) == 20.0


@pytest.mark.slow
def test_the_goal_on_the_route_meets_the_goal(scenes):
    """For every bundled scene whose route meets its goal, the probed range meets the goal at the
    window's first step, and a late window's first target speed stays within the box's top."""
    from warp_sp.scenes.scenario import goal_speed_cap
    from warp_sp.sim.closed_loop import Episode
    from warp_sp.sim.goal_timing import goal_on_route
    seen = late = 0
    for sc in [build_scene(f) for f in FILES]:
        g = goal_on_route(sc)
        if g is None:
            continue
        seen += 1
        assert g.s_lo <= g.s_hi and g.k_lo <= g.k_hi and g.k_lo > sc.t_start
        hits = []
        for s in (g.s_lo, g.s_hi):
            x, y, th = (float(np.interp(s, sc.path.s, getattr(sc.path, k))) for k in ("x", "y", "theta"))
            hits.append(sc.is_goal_reached(x, y, th, min(max(sc.v_target, g.v_lo), g.v_hi), g.k_lo))
        assert all(hits)
        ep = Episode(sc, "probe")
        if g.timed:
            late += 1
            assert ep.timing == g and ep.context().problem.v_target <= goal_speed_cap(sc.initial_pose[3])
            assert ep.context().problem.s_max == (min(sc.s_map_end, g.stop_line(ep.ego_length)) if g.may_stand else sc.s_map_end)
        else:
            assert ep.timing is None and ep.context().problem.v_target == sc.v_target
    assert seen >= 5 and late >= 1, (seen, late)


def _moving(boxes_v, n_steps=10, dt=0.1):
    """A scene stand-in with obstacles (x, y, heading, length, width, v) moving along their
    heading at v [m/s], positioned so that they are at (x, y) at step 5."""
    from types import SimpleNamespace
    b = np.asarray(boxes_v, dtype=np.float64).reshape(-1, 6)
    k = np.arange(n_steps, dtype=np.float64)[:, None] - 5.0
    cx = b[None, :, 0] + b[None, :, 5] * np.cos(b[None, :, 2]) * k * dt
    cy = b[None, :, 1] + b[None, :, 5] * np.sin(b[None, :, 2]) * k * dt
    obs = ObstaclePrediction(np.stack([cx, cy], -1), np.broadcast_to(b[None, :, 2], (n_steps, len(b))).copy(),
                             np.ones((n_steps, len(b)), bool), b[:, 3], b[:, 4])
    return SimpleNamespace(obstacles=obs, dt=dt)


def test_collisions_are_classified_by_who_hit_whom():
    """nuPlan's at-fault rule on hand-placed rectangles (ego 4.569 x 1.844 at the origin, heading
    0): a standing ego hit from behind and a faster car from behind are not the ego's fault; a
    standing car ahead, a car the ego's front touches and a side contact are."""
    from warp_sp.sim.closed_loop import classify_collision
    L, W = 4.569, 1.844
    cases = [  # (obstacle x, y, heading, length, width, v), ego speed, type, at fault
        ((-4.5, 0.0, 0.0, 4.8, 2.0, 2.0), 0.0, "stopped_ego", False),
        ((4.5, 0.0, 0.0, 4.8, 2.0, 0.0), 5.0, "stopped_obstacle", True),
        ((-4.5, 0.0, 0.0, 4.8, 2.0, 8.0), 5.0, "active_rear", False),
        ((4.5, 0.0, 0.0, 4.8, 2.0, 2.0), 5.0, "active_front", True),
        ((-0.5, 1.8, 0.0, 3.0, 2.0, 5.0), 5.0, "active_lateral", True),
        # behind-left: 152 deg off the heading seen from the centre, 130 deg from the rear axle
        # (1.42 m back), where nuPlan measures: a lateral contact, not a rear one
        ((-2.5, 1.3, 0.0, 4.8, 2.0, 8.0), 5.0, "active_lateral", True),
    ]
    for box, v, kind, fault in cases:
        c = classify_collision(_moving([box]), 0.0, 0.0, 0.0, v, 5, L, W)
        assert c is not None and c["type"] == kind and c["at_fault"] is fault, (box, c)
        assert c["obstacle"] == 0 and c["ego_speed"] == v
        assert c["obstacle_speed"] == pytest.approx(box[5], abs=1e-9)
    # 10 cm behind the ego's rear: no contact; told there is one (the caller's test rounded
    # otherwise), the nearest obstacle is classified
    near = _moving([(-(0.5 * L + 2.4 + 0.1), 0.0, 0.0, 4.8, 2.0, 8.0), (30.0, 0.0, 0.0, 4.8, 2.0, 0.0)])
    assert classify_collision(near, 0, 0, 0, 5.0, 5, L, W) is None
    c = classify_collision(near, 0, 0, 0, 5.0, 5, L, W, assume_contact=True)
    assert c["obstacle"] == 0 and c["type"] == "active_rear"
    # hit from behind and touching the car ahead at once: the ego is at fault
    both = _moving([(-4.5, 0.0, 0.0, 4.8, 2.0, 8.0), (4.5, 0.0, 0.0, 4.8, 2.0, 2.0)])
    c = classify_collision(both, 0.0, 0.0, 0.0, 5.0, 5, L, W)
    assert c["type"] == "active_front" and c["at_fault"] and c["obstacle"] == 1
    # the rule turns with the ego: heading pi/2, the car behind sits at -y
    c = classify_collision(_moving([(0.0, -4.5, 0.5 * math.pi, 4.8, 2.0, 8.0)]), 0.0, 0.0, 0.5 * math.pi, 5.0, 5, L, W)
    assert c["type"] == "active_rear" and not c["at_fault"]
