"""The closed loop's step checks as Warp kernels (``kernels.episode``, ``warp_sp.sim.step_checks``):
against the cached scene's NumPy methods (the reference), against hand-computed cases, and the
closed-loop records they give against the records of the NumPy checks."""
import math
from types import SimpleNamespace

import numpy as np
import pytest

from warp_sp.core.containers import ObstaclePrediction
from warp_sp.scenes.geometry import LaneletArea
from warp_sp.scenes.goal import GoalArrays
from warp_sp.sim.step_checks import StepChecker, own_checks, scene_tables, supports_tables

from .helpers import assert_checks_match, record_differences, straight_scene

L, W = 4.5, 1.8


def _scene(boxes_per_step=None, rings=(), goal=None, steps=20):
    """A synthetic scene of what the tables read: obstacles (per step a list of [x, y, heading, length,
    width], the same obstacles at every step), a lanelet area of ``rings`` and a goal."""
    boxes = boxes_per_step or []
    M = max((len(b) for b in boxes), default=0)
    S = steps
    center = np.zeros((S, M, 2))
    heading = np.zeros((S, M))
    valid = np.zeros((S, M), bool)
    length = np.ones(M)
    width = np.ones(M)
    for k in range(min(S, len(boxes))):
        for j, (x, y, h, ln, wd) in enumerate(boxes[k]):
            center[k, j] = (x, y)
            heading[k, j] = h
            valid[k, j] = True
            length[j], width[j] = ln, wd
    if goal is None:
        goal = GoalArrays(np.full((1, 6), np.nan), np.zeros((0, 2)), np.zeros(1, np.int64), np.zeros(0, np.int64),
                          np.zeros((0, 4)), np.array([False]))
    return SimpleNamespace(obstacles=ObstaclePrediction(center, heading, valid, length, width),
                           lanelet_area=LaneletArea([np.asarray(r, float) for r in rings]), goal=goal, dt=0.1,
                           dt_source=0.1)


def _one(scene, x, y, h, v=0.0, step=0, row0=None):
    ch = StepChecker("cpu", 1, L, W)
    ch.assign(0, scene)
    return ch.check([0], np.array([[x, y, h, v]]), [step], np.array([row0 if row0 is not None else [x, y]]))[0]


ROAD = [[-50.0, -3.5], [200.0, -3.5], [200.0, 3.5], [-50.0, 3.5]]


def test_hand_computed_rectangles_distances_and_time_to_collision():
    # a car 10 m ahead, same heading: gap 10 - 4.5 = 5.5 m; the centre 10 m away
    sc = _scene([[[10.0, 0.0, 0.0, 4.5, 1.8]]] * 20, [ROAD])
    c = _one(sc, 0.0, 0.0, 0.0, v=10.0, step=3, row0=[0.0, 0.0])
    assert not c.hit and c.min_rect == pytest.approx(5.5, abs=1e-12) and c.center_dist == pytest.approx(10.0)
    # the car stands (same position next step): closing at 10 m/s, contact once 10 tau >= 5.5,
    # the first tau of the 0.1 s grid: 0.6 s
    assert c.ttc == pytest.approx(0.6, abs=1e-12)
    # touching edges count as a contact (distance 0)
    c = _one(sc, 10.0 - 4.5, 0.0, 0.0, step=3)
    assert c.hit and c.min_rect == 0.0
    # just apart: 1 mm
    c = _one(sc, 10.0 - 4.501, 0.0, 0.0, step=3)
    assert not c.hit and c.min_rect == pytest.approx(0.001, abs=1e-9)
    # turned by 90 deg beside it: the ego's long side 1 m from the car's side
    c = _one(sc, 10.0, 0.9 + 2.25 + 1.0, math.pi / 2, step=3)
    assert not c.hit and c.min_rect == pytest.approx(1.0, abs=1e-9)
    # a standing ego has no time to collision; outside the recorded steps there is no obstacle
    assert math.isinf(_one(sc, 0.0, 0.0, 0.0, v=0.4, step=3).ttc)
    c = _one(sc, 10.0, 0.0, 0.0, v=5.0, step=20)
    assert not c.hit and math.isinf(c.min_rect) and math.isinf(c.ttc)
    assert math.isinf(c.center_dist) is False  # row 0 is checked at step 19, where the car is


def test_hand_computed_road_test_and_its_tolerance():
    sc = _scene(rings=[ROAD])
    assert not _one(sc, 0.0, 0.0, 0.0).off_road
    edge = 3.5 - 0.9  # the footprint's side on the road's edge
    assert not _one(sc, 0.0, edge + 0.29, 0.0).off_road  # 0.29 m over: within the 0.3 m tolerance
    assert _one(sc, 0.0, edge + 0.31, 0.0).off_road
    assert _one(sc, 500.0, 0.0, 0.0).off_road  # no polygon near
    # two lanelets with a 1 mm gap across the footprint: on the road
    two = _scene(rings=[[[-50, -3.5], [0.0, -3.5], [0.0, 3.5], [-50, 3.5]],
                        [[0.001, -3.5], [200, -3.5], [200, 3.5], [0.001, 3.5]]])
    assert not _one(two, 0.0, 0.0, 0.0).off_road
    # and a 1 m gap: off it
    gap = _scene(rings=[[[-50, -3.5], [-0.5, -3.5], [-0.5, 3.5], [-50, 3.5]],
                        [[0.5, -3.5], [200, -3.5], [200, 3.5], [0.5, 3.5]]])
    assert _one(gap, 0.0, 0.0, 0.0).off_road


def test_many_crossings_grow_the_scratch_row_and_agree_with_numpy():
    """200 lanelet strips 2 cm wide under the footprint: more crossings per footprint edge than the
    checker's first scratch row holds; it grows it and gives NumPy's answer."""
    strips = [[[x, -3.5], [x + 0.02, -3.5], [x + 0.02, 3.5], [x, 3.5]] for x in np.arange(-2.5, 2.5, 0.025)]
    sc = _scene(rings=strips + [ROAD])
    ch = StepChecker("cpu", 1, L, W)
    ch.assign(0, sc)
    first = ch._scratch.shape[1]
    from warp_sp.scenes.geometry import rect_corners
    for y in (0.0, 2.0, 2.9):
        got = ch.check([0], np.array([[0.0, y, 0.1, 0.0]]), [0], np.zeros((1, 2)))[0].off_road
        assert got == sc.lanelet_area.off_road(rect_corners(0.0, y, 0.1, L, W)), y
    assert ch._scratch.shape[1] > first


def test_hand_computed_goal_position_heading_speed_and_window():
    ring = np.array([[50.0, -2.0], [60.0, -2.0], [60.0, 2.0], [50.0, 2.0], [50.0, -2.0]])
    # window steps 30..40, speed 5..10 m/s, heading -0.2..0.2 rad; a second state: a circle, any time
    iv = np.array([[30.0, 40.0, 5.0, 10.0, -0.2, 0.2], [np.nan] * 6])
    goal = GoalArrays(iv, ring, np.array([0, 5]), np.array([0]), np.array([[1.0, 100.0, 0.0, 1.5]]),
                      np.array([True, True]))
    sc = _scene(rings=[ROAD], goal=goal)
    assert _one(sc, 55.0, 0.0, 0.0, v=7.0, step=35).goal
    assert _one(sc, 50.0, 2.0, 0.1, v=5.0, step=30).goal  # the boundary counts
    assert _one(sc, 55.0, 0.0, 2 * math.pi + 0.1, v=7.0, step=40).goal  # heading shifted by 2 pi
    for x, h, v, k in ((49.9, 0.0, 7.0, 35), (55.0, 0.3, 7.0, 35), (55.0, 0.0, 4.9, 35), (55.0, 0.0, 7.0, 29),
                       (55.0, 0.0, 7.0, 41)):
        assert not _one(sc, x, 0.0, h, v=v, step=k).goal, (x, h, v, k)
    assert _one(sc, 101.0, 0.5, 3.0, v=0.0, step=3).goal  # the circle state: no time, speed, heading
    assert not _one(sc, 101.2, 1.0, 3.0, v=0.0, step=3).goal
    # an orientation interval wider than pi: CommonRoad asserts, so does the checker
    bad = GoalArrays(np.array([[np.nan, np.nan, np.nan, np.nan, 0.0, 4.0]]), ring, np.array([0, 5]), np.array([0]),
                     np.zeros((0, 4)), np.array([True]))
    assert _one(_scene(rings=[ROAD], goal=bad), 55.0, 0.0, 0.0).goal_error
    ch = StepChecker("cpu", 1, L, W)
    ch.assign(0, _scene(rings=[ROAD], goal=bad))
    with pytest.raises(AssertionError, match="wider than pi"):
        ch.goal_points(0, [55.0], [0.0], [0.0], [0.0], [0])


def test_goal_points_equal_the_scalar_goal_test(bundled_cached):
    rng = np.random.default_rng(5)
    for sc in bundled_cached:
        ch = own_checks(sc)
        g = sc.goal
        lo = g.ring_xy.min(0) - 2.0 if len(g.ring_xy) else np.array(sc.initial_pose[:2]) - 20
        hi = g.ring_xy.max(0) + 2.0 if len(g.ring_xy) else np.array(sc.initial_pose[:2]) + 20
        n = 200
        x, y = rng.uniform(lo[0], hi[0], n), rng.uniform(lo[1], hi[1], n)
        h = rng.uniform(-4.0, 4.0, n)
        v = rng.uniform(0.0, 20.0, n)
        k = rng.integers(0, sc.n_steps + 5, n)
        got = ch.goal_points(x, y, h, v, k)
        want = np.array([sc.is_goal_reached(*a) for a in zip(x, y, h, v, k)])
        np.testing.assert_array_equal(got, want, err_msg=sc.scenario_id)


def test_kernels_equal_the_numpy_checks_on_the_bundled_scenes(bundled_cached):
    """Every check, for 300 probing states per scene (near obstacles down to contact, across the
    road's edges, in and around the goal), several scenes in one checker: identical flags,
    distances within 1e-9 m."""
    held = assert_checks_match(bundled_cached, "cpu", seed=0, n=300)
    # the probes exercise both answers of every flag
    assert held["hit"] > 50 and held["off_road"] > 100 and held["goal"] > 5, held
    assert held["states"] - held["off_road"] > 100


def test_only_cached_scenes_have_tables(bundled_scenes, bundled_cached):
    assert not supports_tables(bundled_scenes[0]) and supports_tables(bundled_cached[0])
    with pytest.raises(TypeError, match="no check tables"):
        StepChecker("cpu", 1).assign(0, bundled_scenes[0])
    t = scene_tables(bundled_cached[0])
    assert t is scene_tables(bundled_cached[0])  # packed once
    with pytest.raises(IndexError):
        StepChecker("cpu", 2).assign(2, bundled_cached[0])


def test_kernel_checks_give_the_numpy_checks_records(bundled_cached, cpu_ev):
    """The closed loop with the kernels (per scenario, and lockstep P = 5 with one checker for all
    slots) gives the records of the loop with the scenes' NumPy checks, on the 13 bundled scenes."""
    from warp_sp.planners.registry import PlannerOptions, make_planner
    from warp_sp.sim.closed_loop import run_scenario
    from warp_sp.sim.lockstep import Lockstep, SceneItem

    pl = make_planner("fop", 125, cpu_ev, PlannerOptions())
    ref = {s.scenario_id: run_scenario(s, pl, checks="scene") for s in bundled_cached}
    per = {s.scenario_id: run_scenario(s, pl) for s in bundled_cached}
    got = {}
    items = [SceneItem(s.scenario_id, (lambda s=s: s)) for s in bundled_cached]
    ls = Lockstep(pl, 5, progress=False, refill_fraction=0.0)
    st = ls.run(items, lambda r, s: got.__setitem__(r["scenario_id"], r))
    # the tables go up once per refill (not once per filled slot: the goal probes of a refill's
    # new episodes use their own scene's tables)
    assert ls.checker is not None and 3 <= ls.checker.uploads <= st["refills"]
    reasons = {r["reason"] for r in ref.values()}
    assert "goal_reached" in reasons
    for sid, r in ref.items():
        assert not record_differences(r, per[sid]), (sid, record_differences(r, per[sid]))
        assert not record_differences(r, got[sid]), (sid, record_differences(r, got[sid]))


def test_the_road_end_and_start_rules_with_the_kernels():
    """The hand-built straight road (``straight_scene``): a route that ends at the map's end ends the
    run as "path_end" with the footprint's front past the open map end (not "off_road"); an ego that
    starts partly off the road is checked from its first pose on it."""
    from warp_sp.planners.registry import PlannerOptions, make_planner
    from warp_sp.core.evaluator import BatchEvaluator
    from warp_sp.core.params import EvalConfig
    from warp_sp.sim.closed_loop import run_scenario

    ev = BatchEvaluator(EvalConfig(), device="cpu")
    pl = make_planner("fop", 125, ev, PlannerOptions())
    sc = straight_scene(map_end=181.0, route_end=180.0, goal_x=(400.0, 410.0), n_steps=250)
    a, b = run_scenario(sc, pl), run_scenario(straight_scene(map_end=181.0, route_end=180.0, goal_x=(400.0, 410.0),
                                                             n_steps=250), pl, checks="scene")
    assert a["reason"] == b["reason"] and a["executed"] == b["executed"], (a["reason"], b["reason"])
