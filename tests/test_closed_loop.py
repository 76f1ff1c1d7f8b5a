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
    w = CostWeights()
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
    # executed cost: no obstacle term, v, d constant
    v0, d0 = sc.initial_state.s_d, sc.initial_state.d
    exp = 0.1 * (sc.v_target - v0) ** 2 * 0.1 * n + 10 * d0 ** 2 * 0.1 * n + n * 0.1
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


def test_timed_v_target_hand_computed():
    from warp_sp.sim.closed_loop import timed_v_target
    timing = (100.0, 110.0, 50, 60)  # goal range 100-110 m along the path, open at steps 50-60
    # 105 m to go by step 55 from step 5: 5 s -> 21 m/s, capped at the nominal 14
    assert timed_v_target(14.0, 0.0, 5, timing, 0.1) == 14.0
    # 45 m to go in 3.5 s: 12.857 m/s
    assert timed_v_target(14.0, 60.0, 20, timing, 0.1) == pytest.approx(45.0 / 3.5)
    # inside the range before the window opens: wait (0 beyond the middle)
    assert timed_v_target(14.0, 106.0, 30, timing, 0.1) == 0.0
    # once the window is open, past the range, or without a timed goal: nominal
    assert timed_v_target(14.0, 60.0, 50, timing, 0.1) == 14.0
    assert timed_v_target(14.0, 111.0, 30, timing, 0.1) == 14.0
    assert timed_v_target(14.0, 60.0, 20, None, 0.1) == 14.0


def test_timed_v_target_with_the_ego_speed_hand_computed():
    """With the ego's speed the target is the cruise speed reached at 1 m/s^2 that still arrives:
    e = v_c t - (v_c - v) |v_c - v| / (2 a)."""
    from warp_sp.sim.closed_loop import GOAL_SCHEDULE_ACCEL, timed_v_target
    assert GOAL_SCHEDULE_ACCEL == 1.0
    timing = (30.0, 45.0, 100, 100)  # the middle, 37.5 m, at step 100: 10 s from step 0
    # standing: 5 s to 5 m/s (12.5 m), then 5 s at 5 m/s (25 m); the average would be 3.75
    assert timed_v_target(14.0, 0.0, 0, timing, 0.1, v=0.0) == pytest.approx(5.0)
    assert timed_v_target(14.0, 0.0, 0, timing, 0.1) == pytest.approx(3.75)
    # at the average speed already: hold it
    assert timed_v_target(14.0, 0.0, 0, timing, 0.1, v=3.75) == pytest.approx(3.75)
    # too fast: brake to v_c, e = v_c t + (v - v_c)^2 / 2 (10 - sqrt(75) = 1.3397 m/s less)
    v_c = timed_v_target(14.0, 0.0, 0, timing, 0.1, v=5.0)
    assert v_c == pytest.approx(5.0 - (10.0 - 75.0 ** 0.5))
    assert v_c * 10.0 + (5.0 - v_c) ** 2 / 2.0 == pytest.approx(37.5)
    # out of reach at 1 m/s^2 (60 m from standstill in 10 s): the ramp's end speed 2 e / t - v
    assert timed_v_target(14.0, -22.5, 0, timing, 0.1, v=0.0) == pytest.approx(12.0)
    assert timed_v_target(14.0, -22.5, 0, timing, 0.1, v=11.5) == pytest.approx(0.5)  # brake harder
    assert timed_v_target(14.0, -22.5, 0, timing, 0.1, v=14.0) == 0.0
    # continuous where the schedule just fits: |e - v t| = accel t^2 / 2 (v = 1: v + accel t = 11)
    assert timed_v_target(14.0, -22.5, 0, timing, 0.1, v=1.0) == pytest.approx(11.0)
    assert timed_v_target(14.0, -22.5 - 1e-6, 0, timing, 0.1, v=1.0) == pytest.approx(11.0, abs=1e-5)
    assert timed_v_target(4.0, 0.0, 0, timing, 0.1, v=0.0) == pytest.approx(4.0)
    assert timed_v_target(14.0, 0.0, 0, timing, 0.1, v=0.0, accel=2.0) == pytest.approx(20.0 - 250.0 ** 0.5)
    # past the middle of the range before the window: wait; once open: nominal
    assert timed_v_target(14.0, 40.0, 50, timing, 0.1, v=3.0) == 0.0
    assert timed_v_target(14.0, 0.0, 100, timing, 0.1, v=0.0) == 14.0


@pytest.mark.slow
def test_goal_timing_of_a_late_window_holds_the_goal(scenes):
    """For every bundled scene whose goal opens later, the probed range meets the goal at the
    window's first step and the ego's first target speed does not exceed the nominal one."""
    from warp_sp.sim.closed_loop import Episode, timed_goal
    from warp_sp.scenes.scenario import is_goal_reached
    seen = 0
    for sc in [build_scene(f) for f in FILES]:
        t = timed_goal(sc)
        if t is None:
            continue
        assert any(w is not None and w[0] == t[2] for w in sc.goal_windows())
        seen += 1
        s_lo, s_hi, k_lo, k_hi = t
        assert s_lo <= s_hi and k_lo <= k_hi and k_lo > sc.t_start
        s = 0.5 * (s_lo + s_hi)
        x, y, th = (float(np.interp(s, sc.path.s, getattr(sc.path, k))) for k in ("x", "y", "theta"))
        assert is_goal_reached(sc, x, y, th, sc.v_target, k_lo) or is_goal_reached(sc, *(
            float(np.interp(s_lo, sc.path.s, getattr(sc.path, k))) for k in ("x", "y", "theta")), sc.v_target, k_lo)
        ep = Episode(sc, "probe")
        assert ep.context().problem.v_target <= sc.v_target
    assert seen >= 1, "no bundled scene with a late goal window: the test would check nothing"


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
