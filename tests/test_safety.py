"""The safety layer: previous-plan continuation, stopping candidates, emergency stop, records.

References: the evaluator's own trajectory of the previous plan (the continuation must be the
same curve), the float64 oracle for which stopping horizons are admissible, and hand-built
straight-road problems with a parked car."""
from __future__ import annotations

import math

import numpy as np
import pytest

from warp_sp.sim.closed_loop import Episode
from warp_sp.core.containers import REJECT_COLLISION, TRAJ, EgoState, ObstaclePrediction, PlanningProblem
from warp_sp.core.evaluator import BatchEvaluator
from warp_sp.core.params import EvalConfig
from warp_sp.planners.sampling import make_fop
from warp_sp.planners.base import PlanContext, PlanResult
from warp_sp.core.reference import evaluate_reference
from warp_sp.core.refpath import straight_path
from warp_sp.planners.registry import PlannerOptions, PlannerSpec, get_spec, make_planner, planner_specs, register, unregister
from warp_sp.planners.safety import LAYER_CODE, SafePlanner, SafetyConfig


@pytest.fixture(scope="module")
def ev():
    return BatchEvaluator(EvalConfig(), device="cpu", cpu_threads=1)


def _problem(ego: EgoState, parked_at=None, t0=0, n_steps=200):
    path = straight_path(300.0)
    obs = ObstaclePrediction.empty(n_steps) if parked_at is None else \
        ObstaclePrediction.static([[parked_at, 0.0, 0.0, 4.5, 1.8]], n_steps)
    return PlanningProblem(path, obs, ego, v_target=13.5, t0=t0)


class Switchable:
    """The real FOP-125 planner that can be told to report 'nothing feasible'."""

    def __init__(self, ev):
        self.inner = make_fop(125, ev)
        self.evaluator = ev
        self.name = "switchable"
        self.fail = False

    def reset(self):
        self.inner.reset()

    def plan(self, ctx):
        if self.fail:
            return PlanResult(success=False, n_evaluated=125)
        return self.inner.plan(ctx)


def _ctx(problem):
    return PlanContext(problem=problem, step=problem.t0)


def test_safety_config_is_validated():
    with pytest.raises(ValueError):
        SafetyConfig(stop_t_range=(2.0, 1.0))
    with pytest.raises(ValueError):
        SafetyConfig(stop_t_step=0.0)
    assert np.allclose(SafetyConfig().stop_horizons(5.0)[[0, -1]], [1.0, 5.0])


def test_previous_plan_is_continued_exactly(ev):
    """After executing row 1 of a plan, the rest of that plan is the same curve (uniqueness of the
    quintic / quartic through its boundary conditions)."""
    inner = Switchable(ev)
    sp = SafePlanner(inner)
    sp.reset()
    p0 = _problem(EgoState(s=10, s_d=8, s_dd=0.5, d=0.3, d_d=0.1, d_dd=0))
    first = sp.plan(_ctx(p0))
    assert first.success and first.layer == "planner" and not first.planner_failed
    # execute three steps of that plan without re-planning: the ego is on row 3
    r3 = first.trajectory[3]
    ego3 = EgoState(s=r3[TRAJ["s"]], s_d=r3[TRAJ["s_d"]], s_dd=r3[TRAJ["s_dd"]], d=r3[TRAJ["d"]],
                    d_d=r3[TRAJ["d_d"]], d_dd=r3[TRAJ["d_dd"]])
    inner.fail = True
    res = sp.plan(_ctx(_problem(ego3, t0=3)))
    assert res.success and res.layer == "previous" and res.planner_failed
    assert res.end_state[2] == pytest.approx(first.end_state[2] - 0.3, abs=1e-5)
    k = len(res.trajectory)
    for name in ("x", "y", "s", "s_d", "d", "d_d", "theta", "v"):
        np.testing.assert_allclose(res.trajectory[:, TRAJ[name]], first.trajectory[3:3 + k, TRAJ[name]],
                                   atol=2e-3, err_msg=name)


def test_stop_layer_stops_before_a_parked_car(ev):
    sp = SafePlanner(Switchable(ev))
    sp.reset()
    sp.inner.fail = True
    p = _problem(EgoState(s=10, s_d=10, s_dd=0, d=0, d_d=0, d_dd=0), parked_at=45.0)
    res = sp.plan(_ctx(p))
    assert res.success and res.layer == "stop" and res.planner_failed
    assert res.end_state[1] == 0.0
    tr = res.trajectory
    assert tr[-1, TRAJ["s_d"]] < 0.5  # (nearly) stopped at the end of the plan
    assert tr[:, TRAJ["x"]].max() + 4.569 / 2 < 45.0 - 4.5 / 2  # stays behind the parked car
    # independent check: the oracle finds the chosen stop feasible
    ref = evaluate_reference(p, res.end_state[None], EvalConfig())
    assert int(ref["reasons"][0]) == 0


def test_emergency_layer_brakes_hardest_when_every_stop_collides(ev):
    sp = SafePlanner(Switchable(ev))
    sp.reset()
    sp.inner.fail = True
    p = _problem(EgoState(s=10, s_d=10, s_dd=0, d=0, d_d=0, d_dd=0), parked_at=19.0)
    res = sp.plan(_ctx(p))
    assert res.success and res.layer == "emergency"
    # oracle: every stopping candidate collides; the chosen horizon is the shortest one whose
    # only violation is the collision
    cfg = SafetyConfig()
    Ts = cfg.stop_horizons(5.0)
    cand = np.stack([np.zeros_like(Ts), np.zeros_like(Ts), Ts], 1)
    ref = evaluate_reference(p, cand, EvalConfig())
    reasons = np.asarray(ref["reasons"])
    assert np.all(reasons != 0)
    admissible = Ts[(reasons & ~REJECT_COLLISION) == 0]
    assert len(admissible) and res.end_state[2] == pytest.approx(admissible.min(), abs=1e-6)


def test_disabled_safety_layer_reports_the_failure(ev):
    sp = SafePlanner(Switchable(ev), SafetyConfig(enabled=False))
    sp.inner.fail = True
    res = sp.plan(_ctx(_problem(EgoState(s=10, s_d=10, s_dd=0, d=0, d_d=0, d_dd=0))))
    assert not res.success and res.planner_failed and res.layer is None


class _FakeScene:
    """The parts of a Scene the Episode needs, on a straight road with no obstacles."""

    def __init__(self, n_steps=40):
        self.scenario_id = "fake"
        self.path = straight_path(400.0)
        self.obstacles = ObstaclePrediction.empty(n_steps + 60)
        self.initial_state = EgoState(s=10, s_d=8, s_dd=0, d=0, d_d=0, d_dd=0)
        self.initial_pose = (10.0, 0.0, 0.0, 8.0)
        self.v_target = 13.5
        self.n_steps = n_steps
        self.t_start = 0
        self.dt = 0.1
        self.capped = False
        self.s_route_end = 1e9
        self.s_map_end = math.inf
        self.goal_reachable = True

        # the checks of the scene protocol (warp_sp.scenes.protocol.SceneLike); a test replaces them
        self.off_road_fn = lambda x, y, th, el, ew: False
        self.goal_fn = lambda x, y, th, v, step: False
        self.path_end_fn = None  # None: within 3 m of s_route_end

    def problem(self, ego, t0):
        return PlanningProblem(self.path, self.obstacles, ego, self.v_target, t0)

    def collides(self, x, y, heading, step, ego_length, ego_width):
        return False

    def min_obstacle_distance(self, x, y, heading, step, ego_length, ego_width):
        return float("inf")

    def min_center_distance(self, x, y, step):
        return float("inf")

    def off_road(self, x, y, heading, ego_length, ego_width):
        return self.off_road_fn(x, y, heading, ego_length, ego_width)

    def is_goal_reached(self, x, y, heading, speed, step):
        return self.goal_fn(x, y, heading, speed, step)

    def reached_path_end(self, s):
        return s >= self.s_route_end - 3.0 if self.path_end_fn is None else self.path_end_fn(s)

    def goal_windows(self):
        return []

    def goal_speeds(self):
        return []


def test_episode_records_layers_and_the_papers_failure(ev, monkeypatch):
    import warp_sp.sim.closed_loop as cl
    for enabled in (True, False):
        inner = Switchable(ev)
        planner = SafePlanner(inner, SafetyConfig(enabled=enabled))
        planner.reset()
        ep = Episode(_FakeScene(), "x")
        while not ep.done:
            inner.fail = ep.n_cycles >= 5
            ep.advance(planner.plan(ep.context()), 1.0)
        rec = ep.record()
        assert rec["planner_failed"] and rec["first_fail_cycle"] == 5
        if enabled:
            assert rec["reason"] == "timeout" and rec["n_cycles"] == 40
            assert rec["layers"].startswith("PPPPP" + LAYER_CODE["previous"])
            assert rec["n_layers"]["planner"] == 5 and sum(rec["n_layers"].values()) == 40
            assert rec["safety_share"] == pytest.approx(35 / 40)
        else:
            assert rec["reason"] == "no_feasible_trajectory" and rec["n_cycles"] == 5


def test_a_start_outside_the_drivable_area_arms_the_off_road_check_later(ev, monkeypatch):
    """An ego placed at the very end of the map (its rear overhangs the road's start, as in
    DEU_test_overtaking_right_broad_lane_marking) has not left the road: the check is armed at the
    first executed pose inside the area, and leaving after that still ends the run "off_road"."""
    import warp_sp.sim.closed_loop as cl
    from warp_sp.scenes.scenario import EGO_LENGTH
    road = [8.0, 30.0]  # [m] the road's x extent; the start pose x = 10 has its rear at 7.7 m

    def scene(n_steps):
        sc = _FakeScene(n_steps=n_steps)
        sc.off_road_fn = lambda x, y, th, el, ew: not (road[0] <= x - 0.5 * el and x + 0.5 * el <= road[1])
        return sc

    planner = SafePlanner(make_fop(125, ev), SafetyConfig())
    planner.reset()
    rec = cl.run_scenario(scene(60), planner)
    assert rec["start_off_road"] and rec["reason"] == "off_road"
    assert 2.0 < rec["n_cycles"] * 0.1 < 4.0  # left at x + 2.3 m > 30 m, about 17 m from the start at 8 m/s
    # never inside: never armed, the run goes on to its time budget
    road[:] = [50.0, 60.0]
    planner.reset()
    rec = cl.run_scenario(scene(20), planner)
    assert rec["start_off_road"] and rec["reason"] == "timeout" and rec["n_cycles"] == 20
    # a start inside is armed from the first step: the same road end, the same failure
    road[:] = [0.0, 30.0]
    planner.reset()
    rec = cl.run_scenario(scene(60), planner)
    assert not rec["start_off_road"] and rec["reason"] == "off_road"


def test_the_route_end_inside_a_goal_that_opens_later_waits_for_the_goal(ev):
    """Where the route ends inside the arc range of a goal whose window opens later (as in
    DEU_Flensburg-64_1_T-1), reaching the route end does not end the run before the goal can be
    met.  Passing the range before it opens, or reaching the route's end with the goal on the route
    unmet, is "goal_missed" (a failure); "path_end" (a success) is left for a route that does not
    meet the goal at all."""
    from warp_sp.sim.goal_timing import GoalOnRoute

    def run(goal, met):
        sc = _FakeScene(n_steps=60)
        sc.path_end_fn = lambda s: s >= 12.0  # the ego starts at s = 10
        sc.goal_fn = lambda x, y, th, v, step: met(x, step)
        planner = SafePlanner(make_fop(125, ev), SafetyConfig())
        planner.reset()
        ep = Episode(sc, "x", goal_timing=False)
        ep.goal = goal  # what goal_on_route finds for a real goal
        while not ep.done:
            ep.advance(planner.plan(ep.context()), 1.0)
        return ep.record()

    # the goal [11, 60] m opens at step 8; the route end (12 m) comes at about step 3
    rec = run(GoalOnRoute(11.0, 60.0, 8, 20), lambda x, step: step >= 8 and 11.0 <= x <= 60.0)
    assert rec["reason"] == "goal_reached" and rec["success"] and rec["n_cycles"] == 8
    # a route that does not meet the goal: its end is a success
    rec = run(None, lambda x, step: False)
    assert rec["reason"] == "path_end" and rec["success"] and rec["n_cycles"] < 8
    # the goal on the route, open, but never met by the run: its end is a failure
    rec = run(GoalOnRoute(11.0, 60.0, 1, 100, timed=False), lambda x, step: False)
    assert rec["reason"] == "goal_missed" and not rec["success"] and rec["path_end_reached"]
    # past the goal's range (and 1 m more) before it opens: missed, at once
    rec = run(GoalOnRoute(9.0, 11.0, 40, 50), lambda x, step: step >= 40 and 9.0 <= x <= 11.0)
    assert rec["reason"] == "goal_missed" and not rec["success"] and rec["n_cycles"] < 10
    assert rec["executed"][-1][5] > 12.0  # the ego's s: past 11 + 1 m


def test_a_front_bumper_past_the_route_end_where_the_map_ends_is_not_off_road(monkeypatch):
    """SinD's maps end about where the route does: in the step that reaches the route's end, the
    front of the footprint can cross the map's open end.  Only the part past the route's end being
    off the map is not "off_road"; a footprint that also leaves the road sideways is, and so is one
    whose route end does not end the run (a goal still to come)."""
    import warp_sp.sim.closed_loop as cl
    from warp_sp.scenes.scenario import EGO_LENGTH, EGO_WIDTH, PATH_END_TOL
    road_end, half_width = 30.0, 1.75  # the map: x in [0, 30], |y| <= 1.75 (the path is the x axis)
    sc = _FakeScene()
    sc.off_road_fn = lambda x, y, th, el, ew: not (
        x + 0.5 * el <= road_end + 1e-9 and x - 0.5 * el >= 0.0 and abs(y) + 0.5 * ew <= half_width + 1e-9)
    sc.s_route_end = road_end
    ep = Episode(sc, "x", goal_timing=False)

    def at(s, y=0.0):
        ep.ego = EgoState(s=s, s_d=10.0, s_dd=0.0, d=y, d_d=0.0, d_dd=0.0)
        ep.road_armed = True
        return ep._left_road(s, y, 0.0)

    s_front = road_end - 0.5 * EGO_LENGTH  # the front bumper reaches the map's end here
    assert s_front > road_end - PATH_END_TOL  # so the route end is always reached by then
    assert not at(s_front - 0.5)  # on the road
    assert not at(s_front + 0.3)  # only the front is past the route's (and the map's) end
    assert not at(road_end + 1.0)  # the centre past the end as well
    assert at(s_front + 0.3, y=1.2)  # past the end and off the side: off road
    assert at(10.0, y=1.2)  # off the side, far from the end
    from warp_sp.sim.goal_timing import GoalOnRoute
    ep.goal = GoalOnRoute(0.0, 400.0, 200, 210)  # inside a goal that opens later: the route end does not end the run
    assert at(s_front + 0.3)


def test_registry_builds_every_planner_with_the_horizon_box(ev):
    from warp_sp.core.params import sampling_box
    opts = PlannerOptions(box=sampling_box(t_range=(1.0, 5.0)), adaptive_speed=False)
    fop = make_planner("fop", 125, ev, opts)
    assert isinstance(fop, SafePlanner)
    assert fop.inner.sampler.grid.t_range == (1.0, 5.0)
    assert fop.inner.sampler.candidates[:, 2].min() == pytest.approx(1.0)
    assert make_planner("fiss", 125, ev, opts).inner.grid.t_range == (1.0, 5.0)


def test_speed_box_adapts_to_fast_scenes_only(ev):
    opts = PlannerOptions()
    assert opts.box_for(5.0) is opts.box and opts.box_for(11.2).v_range == (0.0, 14.0)
    assert opts.box_for(24.0).v_range == (0.0, 30.0)
    assert opts.box_for(80.0).v_range == (0.0, opts.speed_cap)
    fop = make_planner("fop", 125, ev, opts)

    class S:  # a scene stand-in: only the initial speed matters
        def __init__(self, v0):
            self.initial_pose = (0.0, 0.0, 0.0, v0)

    fast = PlanContext(problem=_problem(EgoState(s=10, s_d=24, s_dd=0, d=0, d_d=0, d_dd=0)), step=0, scene=S(24.0))
    res = fop.plan(fast)
    assert res.success and res.end_state[1] > 14.0  # keeps up instead of braking to the paper's 14 m/s
    slow = PlanContext(problem=_problem(EgoState(s=10, s_d=5, s_dd=0, d=0, d_d=0, d_dd=0)), step=0, scene=S(5.0))
    assert fop.plan(slow).end_state[1] <= 14.0
    assert sorted(fop.inner._by_top) == [14.0, 30.0]
    with pytest.raises(ValueError, match="130 is not a grid size of fop"):
        make_planner("fop", 130, ev)
    with pytest.raises(ValueError, match="unknown planner"):
        get_spec("nope")


def test_a_registered_planner_is_built_by_name(ev):
    spec = register(PlannerSpec("cvfop", "CV-FOP", lambda n, e, o: make_fop(125, e), default_n=(125,),
                                paper_n=(125,)))
    try:
        assert spec in planner_specs()
        p = make_planner("cvfop", 125, ev)
        res = p.plan(_ctx(_problem(EgoState(s=10, s_d=8, s_dd=0, d=0, d_d=0, d_dd=0))))
        assert res.success and res.layer == "planner"
    finally:
        unregister("cvfop")


def test_the_planners_weights_price_the_executed_run(monkeypatch):
    """run_scenario prices the executed run with the planner's own EvalConfig weights."""
    import warp_sp.sim.closed_loop as cl
    from warp_sp.core.params import CostWeights
    recs = {}
    for w_t in (1.0, 5.0):
        ev = BatchEvaluator(EvalConfig(weights=CostWeights(w_t=w_t)), device="cpu", cpu_threads=1)
        recs[w_t] = cl.run_scenario(_FakeScene(n_steps=10), make_fop(125, ev))
    assert recs[1.0]["J_terms"]["time"] == pytest.approx(1.0 * 10 * 0.1)
    assert recs[5.0]["J_terms"]["time"] == pytest.approx(5.0 * 10 * 0.1)


def test_a_registered_planner_reaches_the_table_and_the_figures(tmp_path):
    """A planner added through the registry appears in table.md (its label, its own p_B row when it
    has a fallback) and gets a colour in the figures, with no change to eval/."""
    import json

    from eval.figures import color_of, planner_labels
    from eval.sweep import markdown_table, write_outputs
    register(PlannerSpec("dummy", "DUMMY", lambda n, e, o: make_fop(125, e), default_n=(7,), paper_n=(7,),
                         has_fallback=True))
    try:
        (tmp_path / "records").mkdir()
        rec = {"scenario_id": "s1", "success": True, "reason": "goal_reached", "J_total": 10.0, "mean_plan_cost": 2.0,
               "cycle_times_ms": [1.0, 2.0], "n_fallback": 1, "n_cycles": 2, "n_layers": {"planner": 2},
               "planner_failed": False, "goal_reachable": True}
        for kind in ("fop", "dummy"):
            (tmp_path / "records" / f"{kind}-7.jsonl").write_text(json.dumps(rec) + "\n")
        summary = write_outputs(tmp_path)
        md = (tmp_path / "table.md").read_text()
        assert "| J̄ | DUMMY | 10.00 |" in md and "| p_B (%) | DUMMY | 50.0 |" in md
        assert planner_labels(summary)["dummy"] == "DUMMY" and color_of("DUMMY") != color_of("FOP")
        assert markdown_table(summary) == md
    finally:
        unregister("dummy")


def test_a_new_sampling_box_is_set_up_before_the_timed_cycles():
    """A scene whose speed-adaptive box is new to the process: prepare_scene builds and warms its
    planner before the scene's first timed cycle (no planner is built inside run_scenario), and the
    run's records are those without the preparation."""
    from warp_sp.app.cli import prepare_scene
    from warp_sp.sim.closed_loop import run_scenario

    from .helpers import straight_scene
    slow = straight_scene(goal_x=(150.0, 160.0), v0=5.0, n_steps=30)
    fast = straight_scene(goal_x=(150.0, 160.0), v0=20.0, n_steps=30, path_length=400.0)
    recs = {}
    for prepared in (False, True):
        ev = BatchEvaluator(EvalConfig(), device="cpu", cpu_threads=1)
        p = make_planner("fiss", 125, ev)
        run_scenario(slow, p)
        boxes = sorted(p.inner._by_top)
        if prepared:
            assert prepare_scene(p, fast) > 0.0 and sorted(p.inner._by_top) == sorted(boxes + [25.0])
            built = dict(p.inner._by_top)
        rec = run_scenario(fast, p)
        if prepared:
            assert p.inner._by_top == built  # nothing built inside the timed run
        recs[prepared] = rec
    a, b = recs[False], recs[True]
    assert a["executed"] == b["executed"] and a["J_total"] == b["J_total"] and a["reason"] == b["reason"]
