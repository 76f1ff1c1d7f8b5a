"""Scenario loading, Frenet projection, goal and independent collision checks."""
from __future__ import annotations

import dataclasses
import gzip
import math
import re
from pathlib import Path

import numpy as np
import pytest

from warp_sp.core.containers import ObstaclePrediction
from warp_sp.core.refpath import frenet_to_cartesian_xy, interpolate, project, reference_path_from_polyline
from warp_sp.scenes.scenario import (ScenarioError, build_scene, collides, is_goal_reached, load_scenario,
                              min_obstacle_distance, obstacle_boxes, reached_path_end)
from warp_sp.scenes.splits import SHARED_SCENARIOS

DATA = Path(__file__).resolve().parent.parent / "data" / "scenarios"
FILES = sorted(DATA.glob("*.xml.gz"))


def _shared(name: str) -> Path:
    p = SHARED_SCENARIOS / name
    if not p.is_file():
        pytest.skip(f"{name} not in the scenario collection")
    return p

pytestmark = pytest.mark.skipif(len(FILES) < 3, reason="bundled scenarios missing")


@pytest.fixture(scope="module")
def scenes():
    return [build_scene(f) for f in FILES[:6]]


def _goal_with_position(scenes):
    for sc in scenes:
        for st in sc.goal.state_list:
            if getattr(st, "position", None) is not None:
                return sc, st
    pytest.skip("no bundled scene with a positional goal")


# --- loading --------------------------------------------------------------------------------

def test_load_gz_and_plain_xml(tmp_path):
    scenario, pps = load_scenario(FILES[0])
    assert len(pps.planning_problem_dict) >= 1
    assert len(scenario.dynamic_obstacles) + len(scenario.static_obstacles) >= 1
    plain = tmp_path / "plain.xml"
    plain.write_bytes(gzip.decompress(FILES[0].read_bytes()))
    s2, p2 = load_scenario(plain)
    assert len(s2.dynamic_obstacles) == len(scenario.dynamic_obstacles)
    assert sorted(p2.planning_problem_dict) == sorted(pps.planning_problem_dict)


def test_malformed_xml_raises_scenario_error(tmp_path):
    bad = tmp_path / "broken.xml"
    raw = gzip.decompress(FILES[0].read_bytes())
    bad.write_bytes(raw[: len(raw) // 2])  # cut in the middle: not well-formed
    with pytest.raises(ScenarioError, match="broken.xml"):
        load_scenario(bad)
    with pytest.raises(ScenarioError, match="broken.xml"):
        build_scene(bad)


def test_missing_file_raises_scenario_error(tmp_path):
    with pytest.raises(ScenarioError, match="not found"):
        load_scenario(tmp_path / "nope.xml.gz")


def test_no_planning_problem_raises(tmp_path):
    raw = gzip.decompress(FILES[0].read_bytes()).decode("utf-8")
    stripped = re.sub(r"<planningProblem\b.*?</planningProblem>", "", raw, flags=re.S)
    assert "<planningProblem" not in stripped and len(stripped) < len(raw)
    f = tmp_path / "nopp.xml.gz"
    f.write_bytes(gzip.compress(stripped.encode("utf-8")))
    with pytest.raises(ScenarioError, match="no planning problem"):
        load_scenario(f)


def test_scene_fields(scenes):
    for sc in scenes:
        S = sc.obstacles.n_steps
        assert sc.dt == 0.1
        assert S >= sc.n_steps + 50  # every plan's 5 s horizon stays inside the table
        assert 30 <= sc.n_steps - sc.t_start <= 300
        assert sc.capped == (sc.n_steps - sc.t_start == 150) or sc.n_steps - sc.t_start <= 150
        assert sc.path.ds == pytest.approx(0.1)
        # the path extends beyond the route end by the longest plan (>= 14 m/s * 5 s + 20 m), and
        # the start is on it
        assert sc.path.s[-1] - sc.s_route_end >= max(sc.initial_pose[3], 14.0) * 5.0 + 20.0
        x, y, th, v = sc.initial_pose
        xy = frenet_to_cartesian_xy(sc.path, sc.initial_state.s, sc.initial_state.d)
        assert np.hypot(xy[0] - x, xy[1] - y) < 0.02
        assert sc.initial_state.s_d == pytest.approx(v * math.cos(th - interpolate(sc.path, sc.initial_state.s)["theta"]), rel=0.05, abs=0.05)
        boxes, valid = obstacle_boxes(sc)
        assert boxes.shape == (S, sc.n_obstacles, 5) and valid.shape == (S, sc.n_obstacles)
        assert valid[sc.t_start].any()
        assert np.all(boxes[..., 3][valid] > 0) and np.all(boxes[..., 4][valid] > 0)
        assert not collides(sc, x, y, th, sc.t_start)  # ego itself is not among the obstacles


def _moving_obstacle(sc):
    for o in sc.scenario.dynamic_obstacles:
        if o.obstacle_id in sc.ego_duplicate_ids or o.prediction is None:
            continue
        sl = o.prediction.trajectory.state_list
        if len(sl) > 30 and np.linalg.norm(sl[25].position - sl[0].position) > 2.0:
            return o
    return None


@pytest.mark.parametrize("want_resampled", [False, True])
def test_dynamic_obstacles_follow_recorded_states(scenes, want_resampled):
    cands = [sc for sc in scenes if (abs(sc.dt_source - 0.1) > 1e-9) == want_resampled and _moving_obstacle(sc)]
    if not cands:
        pytest.skip("no bundled scene of that kind")
    sc = cands[0]
    ob = _moving_obstacle(sc)
    m = int(np.nonzero(sc.obstacles.ids == ob.obstacle_id)[0][0])
    r = sc.dt_source / sc.dt  # source step -> 0.1 s step
    sl = ob.prediction.trajectory.state_list
    by_step = {st.time_step: st for st in [ob.initial_state] + list(sl)}
    checked = 0
    for st in sl[:30]:
        u = st.time_step * r
        j = int(round(u))
        if abs(u - j) > 1e-9:
            continue
        assert sc.obstacles.valid[j, m]
        np.testing.assert_allclose(sc.obstacles.center[j, m], st.position, atol=1e-6)
        assert math.cos(sc.obstacles.heading[j, m] - st.orientation) > 0.9999
        checked += 1
    assert checked >= 3
    if want_resampled:  # a 0.1 s step between two source steps is their linear interpolation
        j = next(j for j in range(1, sc.obstacles.n_steps) if abs(j / r - round(j / r)) > 1e-6
                 and int(j / r) + 1 in by_step and int(j / r) in by_step)
        k = int(j / r)
        f = j / r - k
        exp = (1 - f) * by_step[k].position + f * by_step[k + 1].position
        np.testing.assert_allclose(sc.obstacles.center[j, m], exp, atol=1e-6)
    # absent after the recording ends
    last = int(math.floor(sl[-1].time_step * r + 1e-9))
    if last + 1 < sc.obstacles.n_steps:
        assert not sc.obstacles.valid[last + 1, m]


# --- Frenet round trip ----------------------------------------------------------------------

def test_frenet_round_trip_curved_path():
    phi = np.linspace(0.0, 1.6, 60)
    poly = np.stack([40.0 * np.sin(phi), 40.0 * (1 - np.cos(phi))], -1)  # left curve, R = 40 m
    path = reference_path_from_polyline(poly, ds=0.1)
    assert np.ptp(path.kappa[50:-50]) < 0.01 and abs(np.mean(path.kappa[50:-50]) - 1 / 40) < 2e-3
    rng = np.random.default_rng(0)
    s = rng.uniform(5.0, path.length - 5.0, 200)
    d = rng.uniform(-3.0, 3.0, 200)
    xy = frenet_to_cartesian_xy(path, s, d)
    for k in range(len(s)):
        s2, d2 = project(path, *xy[k])
        back = frenet_to_cartesian_xy(path, s2, d2)
        assert np.hypot(*(back - xy[k])) < 0.01
        assert abs(s2 - s[k]) < 0.01 and abs(d2 - d[k]) < 0.01  # d positive to the left


def test_frenet_round_trip_real_path(scenes):
    sc = max(scenes, key=lambda q: float(np.max(np.abs(q.path.kappa))))
    rng = np.random.default_rng(1)
    s = rng.uniform(sc.path.s[0] + 5, sc.path.s[-1] - 5, 100)
    d = rng.uniform(-1.7, 1.7, 100)
    xy = frenet_to_cartesian_xy(sc.path, s, d)
    for k in range(len(s)):
        s2, d2 = project(sc.path, *xy[k])
        assert np.hypot(*(frenet_to_cartesian_xy(sc.path, s2, d2) - xy[k])) < 0.01


# --- goal -----------------------------------------------------------------------------------

def _mid(iv, default):
    if iv is None:
        return default
    return 0.5 * (float(iv.start) + float(iv.end))


def _point_in(shape):
    sh = shape.shapes[0] if hasattr(shape, "shapes") else shape
    c = np.asarray(sh.center, dtype=float)
    assert shape.contains_point(c)
    return c


def test_goal_check(scenes):
    sc, st = _goal_with_position(scenes)
    c = _point_in(st.position)
    heading = _mid(getattr(st, "orientation", None), 0.0)
    v = _mid(getattr(st, "velocity", None), 10.0)
    ts = st.time_step
    step_in = int(math.ceil(ts.start * sc.dt_source / sc.dt))
    assert is_goal_reached(sc, c[0], c[1], heading, v, step_in)
    assert not is_goal_reached(sc, c[0] + 500.0, c[1] + 500.0, heading, v, step_in)
    if math.isfinite(ts.end):
        assert not is_goal_reached(sc, c[0], c[1], heading, v, int(ts.end * sc.dt_source / sc.dt) + 5)


def test_path_end(scenes):
    sc = scenes[0]
    assert not reached_path_end(sc, sc.initial_state.s)
    assert reached_path_end(sc, sc.s_route_end - 2.0)
    assert not reached_path_end(sc, sc.s_route_end - 4.0)


# --- independent collision check ------------------------------------------------------------

def test_collision_on_recorded_obstacle(scenes):
    sc = scenes[0]
    j = sc.t_start + 10
    m = int(np.nonzero(sc.obstacles.valid[j])[0][0])
    x, y = sc.obstacles.center[j, m]
    h = sc.obstacles.heading[j, m]
    assert collides(sc, x, y, h, j)
    assert min_obstacle_distance(sc, x, y, h, j) == 0.0
    # 50 m away from every obstacle present at that step
    pts = sc.obstacles.center[j, sc.obstacles.valid[j]]
    far = pts.max(0) + np.array([50.0 + 10.0, 50.0 + 10.0])
    assert not collides(sc, far[0], far[1], h, j)
    assert min_obstacle_distance(sc, far[0], far[1], h, j) > 50.0


def test_collision_is_exact_rectangles(scenes):
    """Side by side with a 10 cm gap: no collision (a disc cover would report one); 10 cm of
    overlap: collision; the distance is the rectangle gap."""
    sc0 = scenes[0]
    S = sc0.obstacles.n_steps
    obst = ObstaclePrediction.static([[10.0, 5.0, 0.3, 4.8, 2.0]], S)
    sc = dataclasses.replace(sc0, obstacles=obst)
    c, s = math.cos(0.3), math.sin(0.3)
    normal = np.array([-s, c])
    half = 0.5 * 2.0 + 0.5 * 1.844
    for gap, hit in ((0.1, False), (-0.1, True)):
        p = np.array([10.0, 5.0]) + (half + gap) * normal
        assert collides(sc, p[0], p[1], 0.3, 5) is hit
        if not hit:
            assert min_obstacle_distance(sc, p[0], p[1], 0.3, 5) == pytest.approx(gap, abs=1e-6)
    # nose to tail along the heading, 0.2 m apart / 0.2 m overlap
    ahead = np.array([c, s])
    for gap, hit in ((0.2, False), (-0.2, True)):
        p = np.array([10.0, 5.0]) + (0.5 * 4.8 + 0.5 * 4.569 + gap) * ahead
        assert collides(sc, p[0], p[1], 0.3, 5) is hit
    # an empty step: nothing to hit
    empty = dataclasses.replace(sc0, obstacles=ObstaclePrediction.empty(S))
    assert not collides(empty, 10.0, 5.0, 0.0, 5)
    assert min_obstacle_distance(empty, 10.0, 5.0, 0.0, 5) == math.inf


# --- splits and the usable list -------------------------------------------------------------

def test_splits_by_map():
    import csv

    from warp_sp.scenes.splits import DEFAULT_MANIFEST, SPLITS_CSV, load_split, make_splits

    rows = list(csv.DictReader(open(SPLITS_CSV)))
    assert {r["split"] for r in rows} == {"train", "val", "test"}
    maps: dict = {}
    for r in rows:
        maps.setdefault(r["map"], set()).add(r["split"])
    assert all(len(s) == 1 for s in maps.values())  # no map in two splits
    n = len(rows)
    frac = {s: sum(r["split"] == s for r in rows) / n for s in ("train", "val", "test")}
    assert abs(frac["train"] - 0.7) < 0.03 and abs(frac["val"] - 0.2) < 0.03 and abs(frac["test"] - 0.1) < 0.03
    test = load_split("test")
    assert all(f.name in set(test) for f in FILES)  # bundled files are test-split files
    assert set(load_split("test", usable_only=True)) <= set(test)
    with pytest.raises(ValueError):
        load_split("nope")
    if DEFAULT_MANIFEST.exists():  # the committed CSV is what make_splits computes
        again = make_splits(DEFAULT_MANIFEST)
        assert [(r["file"], r["split"]) for r in again["rows"]] == [(r["file"], r["split"]) for r in rows]


def test_usable_csv_covers_bundle(scenes):
    """data/usable.csv marks the bundled files usable (test split) and was written by the current
    scene code: its time step, start speed and route length agree with build_scene."""
    import csv

    from warp_sp.scenes.splits import USABLE_CSV

    rows = {r["file"]: r for r in csv.DictReader(open(USABLE_CSV))}
    for f in FILES:
        assert rows[f.name]["usable"] == "1" and rows[f.name]["split"] == "test"
    for sc in scenes:
        r = rows[sc.scenario_id + ".xml.gz"]
        assert float(r["dt_used"]) == pytest.approx(sc.dt_source) and float(r["dt_header"]) == pytest.approx(sc.dt_header)
        assert int(r["n_planning_problems"]) == sc.n_planning_problems and r["start_on_road"] == "1"
        assert float(r["v0"]) == pytest.approx(sc.initial_pose[3], abs=0.01)
        assert float(r["path_length_m"]) == pytest.approx(sc.path_length_m, abs=0.1)
    bad = [r for r in rows.values() if r["usable"] == "0"]
    assert bad and all(r["reason"] and r["reason"] != "ok" for r in bad)
    assert all(r["goal_reachable"] in ("0", "1") for r in rows.values() if r["usable"] == "1")


def test_population_names():
    from warp_sp.scenes.splits import load_split, population_files, scenario_paths

    usable = load_split("test", usable_only=True)
    assert population_files("test") == usable == population_files("test-usable")
    reach, inbox = population_files("test-reachable"), population_files("test-inbox")
    assert set(reach) <= set(usable) and set(inbox) <= set(usable)
    assert 0 < len(reach) < len(usable) and 0 < len(inbox) < len(usable)
    assert [Path(p).name for p in scenario_paths("test-usable")] == usable == [Path(p).name for p in scenario_paths("test")]
    assert len(scenario_paths("test", usable_only=False)) == len(load_split("test")) > len(usable)
    with pytest.raises(ValueError, match="unknown population"):
        population_files("test-nope")


def test_population_counts(tmp_path):
    import csv

    from warp_sp.scenes.splits import population_counts, reason_category

    assert reason_category("route end only 12.5 m ahead of the ego (< 20 m: trivial)") == "route end only # m ahead of the ego"
    splits = tmp_path / "splits.csv"
    usable = tmp_path / "usable.csv"
    with open(splits, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["file", "benchmark_id", "map", "split"])
        for i in range(6):
            w.writerow([f"f{i}.xml.gz", f"f{i}", f"m{i}", "test" if i < 5 else "train"])
    cols = ["file", "split", "usable", "reason", "v0", "start_clearance_m", "goal_reachable", "start_on_road",
            "n_planning_problems"]
    data = [("f0", 1, "ok", 10.0, 2.0, 1, 1, 1), ("f1", 1, "ok", 20.0, 2.0, 1, 0, 2), ("f2", 1, "ok", 5.0, 0.5, 0, 1, 1),
            ("f3", 0, "route end only 3.1 m ahead of the ego (< 20 m)", "", "", "", "", 1),
            ("f4", 0, "cannot parse CommonRoad XML (XMLSyntaxError)", "", "", "", "", ""),
            ("f5", 1, "ok", 1.0, 9.0, 1, 1, 1)]
    with open(usable, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for name, ok, reason, v0, clear, reach, road, npp in data:
            w.writerow([name + ".xml.gz", "", ok, reason, v0, clear, reach, road, npp])
    c = population_counts(usable, splits)
    t = c["test"]
    assert (t["files"], t["loaded"], t["usable"], t["skipped"]) == (5, 4, 3, 2)
    assert t["skip_reasons"] == {"route end only # m ahead of the ego": 1, "cannot parse CommonRoad XML": 1}
    assert t["in_box"] == 1  # f1 too fast, f2 too close
    assert t["goal_reachable"] == 2 and t["start_off_road"] == 1 and t["multi_problem"] == 1
    assert c["train"]["usable"] == 1 and c["val"]["files"] == 0


def test_build_usable_row(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("build_usable", Path(__file__).resolve().parents[1] / "tools" / "build_usable.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    ok = mod.check_one((str(_road_file(tmp_path, goals=[_goal(t=(40, 80), rect=(10.0, 3.0, (120.0, 0.0)))])), 30))
    assert set(ok) == set(mod.FIELDS) and ok["usable"] == 1 and ok["reason"] == "ok"
    assert ok["goal_reachable"] == 1 and ok["n_planning_problems"] == 1 and ok["start_on_road"] == 1
    assert ok["dt_header"] == pytest.approx(0.1) and ok["dt_used"] == pytest.approx(0.1) and ok["v0"] == 10.0
    # the ego 5 m before the road's end: skipped, and what is known about the file is still filled in
    bad = mod.check_one((str(_road_file(tmp_path, "short.xml", length=25.0)), 30))
    assert bad["usable"] == 0 and bad["reason"].startswith("route end only")
    assert bad["n_planning_problems"] == 1 and bad["dt_header"] == pytest.approx(0.1) and bad["v0"] == ""


def test_obstacle_speeds_match_recorded_velocity(scenes):
    """After fixing wrong header time steps (``effective_dt``), the per-0.1 s displacement of the
    obstacle table agrees with the states' own velocity attribute."""
    for sc in scenes:
        ratios = []
        for o in sc.scenario.dynamic_obstacles:
            if o.obstacle_id in sc.ego_duplicate_ids or o.prediction is None:
                continue
            m = int(np.nonzero(sc.obstacles.ids == o.obstacle_id)[0][0])
            for st in o.prediction.trajectory.state_list[::7]:
                j = int(round(st.time_step * sc.dt_source / sc.dt))
                if st.velocity > 3.0 and j + 1 < sc.obstacles.n_steps and sc.obstacles.valid[j:j + 2, m].all():
                    v = np.linalg.norm(sc.obstacles.center[j + 1, m] - sc.obstacles.center[j, m]) / sc.dt
                    ratios.append(v / st.velocity)
        if len(ratios) >= 10:
            assert abs(np.median(ratios) - 1.0) < 0.1, (sc.scenario_id, sc.dt_header, sc.dt_source)


@pytest.mark.slow
def test_effective_dt_header_fix():
    from warp_sp.scenes.scenario import effective_dt

    for f in FILES:
        scenario, _ = load_scenario(f)
        dt, ratio = effective_dt(scenario)
        if f.name.startswith(("DEU_Flensburg", "DEU_Lohmar", "USA_US101")):
            assert dt == scenario.dt and ratio == 1.0  # SUMO / NGSIM headers are right
        if f.name.startswith("CHN_SIND"):
            assert scenario.dt == pytest.approx(0.1) and dt == pytest.approx(0.5)  # SinD: 0.5 s steps


# =============================================================================================
# synthetic CommonRoad scenarios (hand-built objects written as XML)
# =============================================================================================

LANE_W = 3.5


def _lanelet(lid, center, **kw):
    from commonroad.scenario.lanelet import Lanelet

    c = np.asarray(center, dtype=float)
    t = np.gradient(c, axis=0)
    n = np.stack([-t[:, 1], t[:, 0]], -1) / np.linalg.norm(t, axis=1)[:, None]
    return Lanelet(c + 0.5 * LANE_W * n, c, c - 0.5 * LANE_W * n, lid, **kw)


def _straight_lanes(n_lanes, length, start_id=100):
    """n parallel lanes along +x from x = 0 to ``length``, lane i centred at y = 3.5 i."""
    out = []
    for i in range(n_lanes):
        xs = np.linspace(0.0, length, int(length // 5) + 2)
        kw = {}
        if i + 1 < n_lanes:
            kw.update(adjacent_left=start_id + i + 1, adjacent_left_same_direction=True)
        if i > 0:
            kw.update(adjacent_right=start_id + i - 1, adjacent_right_same_direction=True)
        out.append(_lanelet(start_id + i, np.stack([xs, np.full_like(xs, LANE_W * i)], -1), **kw))
    return out


def _vehicle(oid, xs, ys, vs, t0=0, length=4.5, width=1.8):
    """A car with recorded states k = 0.. at (xs[k], ys[k]), heading +x, velocity attribute vs[k]."""
    from commonroad.geometry.shape import Rectangle
    from commonroad.prediction.prediction import TrajectoryPrediction
    from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType
    from commonroad.scenario.state import InitialState, KSState
    from commonroad.scenario.trajectory import Trajectory

    sts = [KSState(position=np.array([xs[k], ys[k]], dtype=float), orientation=0.0, velocity=float(vs[k]),
                   steering_angle=0.0, time_step=t0 + k) for k in range(len(xs))]
    init = InitialState(position=sts[0].position, orientation=0.0, velocity=sts[0].velocity, time_step=t0,
                        yaw_rate=0.0, slip_angle=0.0, acceleration=0.0)
    shape = Rectangle(length, width)
    return DynamicObstacle(oid, ObstacleType.CAR, shape, init, TrajectoryPrediction(Trajectory(t0 + 1, sts[1:]), shape))


def _moving(oid, x0, lane, v_true, dt_true, v_attr=None, n=60):
    """A car moving at v_true [m/s] with states every dt_true [s], velocity attribute v_attr."""
    k = np.arange(n)
    return _vehicle(oid, x0 + v_true * dt_true * k, np.full(n, LANE_W * lane), np.full(n, v_attr or v_true))


def _scenario(lanelets, obstacles, dt=0.1):
    from commonroad.scenario.lanelet import LaneletNetwork
    from commonroad.scenario.scenario import Scenario, ScenarioID

    sc = Scenario(dt, ScenarioID(country_id="DEU", map_name="Synth", map_id=1))
    sc.add_objects(LaneletNetwork.create_from_lanelet_list(lanelets))
    for o in obstacles:
        sc.add_objects(o)
    return sc


def _problem(pid, xy, heading, v0, goal_states):
    from commonroad.planning.goal import GoalRegion
    from commonroad.planning.planning_problem import PlanningProblem
    from commonroad.scenario.state import InitialState

    init = InitialState(position=np.array(xy, dtype=float), orientation=float(heading), velocity=float(v0),
                        time_step=0, yaw_rate=0.0, slip_angle=0.0, acceleration=0.0)
    return PlanningProblem(pid, init, GoalRegion(goal_states))


def _goal(t=(40, 60), rect=None, velocity=None, orientation=None):
    """A goal state: time interval (source steps), optional Rectangle (length, width, (cx, cy)),
    velocity interval and orientation interval."""
    from commonroad.common.util import AngleInterval, Interval
    from commonroad.geometry.shape import Rectangle
    from commonroad.scenario.state import CustomState

    kw = {"time_step": Interval(*t)}
    if rect is not None:
        kw["position"] = Rectangle(rect[0], rect[1], np.asarray(rect[2], dtype=float))
    if velocity is not None:
        kw["velocity"] = Interval(*velocity)
    if orientation is not None:
        kw["orientation"] = AngleInterval(*orientation)
    return CustomState(**kw)


def _write(path, scenario, problems):
    import warnings

    from commonroad.common.file_writer import CommonRoadFileWriter
    from commonroad.common.writer.file_writer_interface import OverwriteExistingFile
    from commonroad.planning.planning_problem import PlanningProblemSet

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        CommonRoadFileWriter(scenario, PlanningProblemSet(problems), author="test", affiliation="test",
                             source="test", tags=set()).write_to_file(str(path), OverwriteExistingFile.ALWAYS)
    return path


def _road_file(tmp_path, name="road.xml", n_lanes=2, length=300.0, v0=10.0, start=(20.0, 0.0), goals=None,
               obstacles=(), dt=0.1, extra_problems=()):
    lanes = _straight_lanes(n_lanes, length)
    sc = _scenario(lanes, list(obstacles), dt)
    pps = [_problem(1, start, 0.0, v0, goals or [_goal()])] + list(extra_problems)
    return _write(tmp_path / name, sc, pps)


# --- 1. dt repair ---------------------------------------------------------------------------

def test_dt_repaired_when_data_move_in_0p2_s_steps(tmp_path):
    """Header 0.1 s, trajectories sampled every 0.2 s (highD-like): repaired to 0.2 s, the
    obstacles are resampled to 0.1 s and the goal window is rescaled."""
    from warp_sp.scenes.scenario import estimate_dt

    obs = [_moving(10 + i, 60.0 + 25 * i, i % 2, v, 0.2) for i, v in enumerate((8.0, 10.0, 12.0, 14.0))]
    est = estimate_dt(_scenario(_straight_lanes(2, 300.0), obs))
    assert est.repaired and est.dt == 0.2 and est.dt_header == pytest.approx(0.1)
    assert est.ratio == pytest.approx(2.0, rel=1e-6) and est.agree == 1.0 and est.n_vehicles == 4
    assert "repaired to 0.2 s" in est.note
    f = _road_file(tmp_path, obstacles=obs, goals=[_goal(t=(20, 40))])
    sc = build_scene(f)
    assert sc.dt_source == 0.2 and sc.dt_header == pytest.approx(0.1) and "repaired" in sc.dt_note
    assert sc.n_steps == 80  # goal end 40 source steps = 8 s
    m = int(np.nonzero(sc.obstacles.ids == 10)[0][0])
    for j in (0, 4, 10):  # source step j is 0.1 s step 2 j; odd steps are the midpoints
        np.testing.assert_allclose(sc.obstacles.center[2 * j, m], [60.0 + 8.0 * 0.2 * j, 0.0], atol=1e-9)
        np.testing.assert_allclose(sc.obstacles.center[2 * j + 1, m], [60.0 + 8.0 * 0.2 * (j + 0.5), 0.0], atol=1e-9)


def test_dt_kept_for_sumo_like_slow_vehicles_with_inconsistent_velocities():
    """Header 0.1 s and data at 0.1 s, but the slow vehicles' velocity attributes are too small by
    the factors 1.1 - 1.47 seen in SUMO files: the median ratio 1.17 would give 0.117 s, which is no
    recording step, so the header is kept (the old heuristic set 0.117 s)."""
    from warp_sp.scenes.scenario import effective_dt, estimate_dt

    ratios = (1.10, 1.14, 1.17, 1.25, 1.47)
    speeds = (3.5, 4.0, 4.5, 5.0, 6.0)
    obs = [_moving(10 + i, 40.0 + 20 * i, i % 2, v, 0.1, v_attr=v / r) for i, (v, r) in enumerate(zip(speeds, ratios))]
    est = estimate_dt(_scenario(_straight_lanes(2, 300.0), obs))
    assert est.ratio == pytest.approx(1.17, rel=1e-6)
    assert not est.repaired and est.dt == pytest.approx(0.1)
    assert "no plausible step" in est.note and "0.117" in est.note
    assert effective_dt(_scenario(_straight_lanes(2, 300.0), obs)) == (pytest.approx(0.1), 1.0)
    # slower than 3 m/s: no evidence at all, header kept for that reason
    slow = [_moving(10 + i, 40.0 + 20 * i, 0, 2.5, 0.1, v_attr=2.5 / 1.3) for i in range(4)]
    est = estimate_dt(_scenario(_straight_lanes(2, 300.0), slow))
    assert not est.repaired and "too little evidence" in est.note


def test_dt_kept_when_vehicles_disagree_or_evidence_is_thin():
    from warp_sp.scenes.scenario import estimate_dt

    lanes = _straight_lanes(2, 300.0)
    # 3 vehicles move in 0.2 s steps, 2 in 0.1 s steps: median 2.0 snaps to 0.2 s, but only 60 % agree
    obs = [_moving(10 + i, 40.0 + 20 * i, 0, 10.0, 0.2 if i < 3 else 0.1) for i in range(5)]
    est = estimate_dt(_scenario(lanes, obs))
    assert not est.repaired and est.dt == pytest.approx(0.1)
    assert est.agree == pytest.approx(0.6) and "agree" in est.note
    # one vehicle alone proves nothing
    est = estimate_dt(_scenario(lanes, [_moving(10, 40.0, 0, 10.0, 0.2)]))
    assert not est.repaired and "too little evidence" in est.note
    # the same 0.2 s data, all vehicles agreeing: repaired (the tests above are what blocks it)
    est = estimate_dt(_scenario(lanes, [_moving(10 + i, 40.0 + 20 * i, 0, 10.0, 0.2) for i in range(5)]))
    assert est.repaired and est.dt == 0.2


def test_dt_real_files():
    """DEU_Flensburg-36_1_T-1 (SUMO, 0.1 s): its vehicles split between ratios 1.0 and 0.85, the
    median gives 0.085 s: kept at 0.1 s.  The bundled SinD file (header 0.1 s, data 0.5 s): repaired."""
    from warp_sp.scenes.scenario import estimate_dt

    scenario, _ = load_scenario(_shared("DEU_Flensburg-36_1_T-1.xml.gz"))
    est = estimate_dt(scenario)
    assert not est.repaired and est.dt == pytest.approx(0.1) and "no plausible step" in est.note
    sind = [f for f in FILES if f.name.startswith("CHN_SIND")]
    if sind:
        est = estimate_dt(load_scenario(sind[0])[0])
        assert est.repaired and est.dt == 0.5 and est.agree >= 0.75


# --- 2. reference path extension ------------------------------------------------------------

def test_extension_needed_formula():
    from warp_sp.scenes.scenario import EXTENSION_M, extension_needed

    from warp_sp.core.params import adaptive_top_speed

    # the last plan dominates: max(v0, top speed of the scene's box) * 5 + 20
    assert extension_needed(10.0, 5.0, 20.0, route_ahead_m=200.0) == pytest.approx(14.0 * 5 + 20)
    assert adaptive_top_speed(30.0) == 38.0
    assert extension_needed(30.0, 5.0, 20.0, route_ahead_m=200.0) == pytest.approx(38.0 * 5 + 20)
    # a short route ahead of a fast ego: v0 * 5 + 20 - route_ahead
    assert extension_needed(30.0, 5.0, 20.0, route_ahead_m=-100.0) == pytest.approx(270.0)
    assert extension_needed(0.0, 5.0, 0.0, route_ahead_m=100.0, v_plan_max=0.0) == EXTENSION_M


def test_short_route_fast_ego_is_usable(tmp_path):
    """A 90 m road, ego at x = 20 with v0 = 20 m/s: 70 m of route ahead, v0 * 5 s + 20 m = 120 m
    needed.  The old fixed 30 m extension gave 100 m ("reference path too short"); now the path
    reaches v0 * 5 + 20 m ahead of the ego and the longest plan beyond the route end, straight."""
    from warp_sp.scenes.scenario import extension_needed

    f = _road_file(tmp_path, n_lanes=1, length=90.0, v0=20.0, goals=[_goal(t=(30, 40))])
    sc = build_scene(f)
    ahead = sc.path.s[-1] - sc.initial_state.s
    assert ahead >= 20.0 * 5 + 20.0
    assert sc.path.s[-1] - sc.s_route_end >= 20.0 * 5 + 20.0
    assert sc.s_route_end - sc.initial_state.s == pytest.approx(70.0, abs=0.5)
    assert sc.s_route_end - sc.initial_state.s + 30.0 < 120.0  # what the old extension gave
    assert extension_needed(20.0, 5.0, 20.0, 70.0) > 30.0
    beyond = sc.path.s > sc.s_route_end + 5.0
    assert np.max(np.abs(sc.path.kappa[beyond])) < 1e-6 and np.ptp(sc.path.y[beyond]) < 1e-6


# --- 3. planning problems, goal speeds ------------------------------------------------------

def test_several_planning_problems(tmp_path):
    from warp_sp.scenes.scenario import planning_problem_ids

    other = _problem(7, (40.0, LANE_W), 0.0, 6.0, [_goal()])
    f = _road_file(tmp_path, extra_problems=[other])
    assert planning_problem_ids(f) == [1, 7]
    a = build_scene(f)
    assert a.planning_problem_id == 1 and a.n_planning_problems == 2
    assert a.initial_pose[:2] == pytest.approx((20.0, 0.0)) and a.initial_pose[3] == pytest.approx(10.0)
    b = build_scene(f, planning_problem_id=7)
    assert b.planning_problem_id == 7 and b.planning_problem is not a.planning_problem
    assert b.initial_pose[:2] == pytest.approx((40.0, LANE_W)) and b.initial_pose[3] == pytest.approx(6.0)
    assert b.route_lanelet_ids[0] == 101  # its own lane
    with pytest.raises(ScenarioError, match=r"no planning problem with id 3 \(ids: \[1, 7\]\)"):
        build_scene(f, planning_problem_id=3)


def test_goal_speed_above_the_box(tmp_path):
    """Goal speed interval [20, 30] m/s: v_target is clipped to the box's 14 m/s (unclipped value
    kept in v_target_goal; v_target_max=None keeps it), and the goal counts as unreachable."""
    from warp_sp.scenes.scenario import V_BOX_MAX

    f = _road_file(tmp_path, goals=[_goal(t=(40, 60), rect=(10.0, 3.0, (100.0, 0.0)), velocity=(20.0, 30.0))])
    sc = build_scene(f)
    assert V_BOX_MAX == 14.0
    assert sc.v_target == 14.0 and sc.v_target_goal == pytest.approx(30.0)
    assert sc.goal_reachable is False and "speed interval [20.0, 30.0]" in sc.goal_reason
    assert build_scene(f, v_target_max=None).v_target == pytest.approx(30.0)
    # an interval that reaches into the box: clipped target, reachable
    f2 = _road_file(tmp_path, "road2.xml", goals=[_goal(t=(40, 60), rect=(10.0, 3.0, (100.0, 0.0)), velocity=(5.0, 30.0))])
    sc2 = build_scene(f2)
    assert sc2.v_target == 14.0 and sc2.goal_reachable is True
    # below the box: kept as it is
    f3 = _road_file(tmp_path, "road3.xml", goals=[_goal(t=(40, 60), rect=(10.0, 3.0, (100.0, 0.0)), velocity=(5.0, 9.0))])
    assert build_scene(f3).v_target == pytest.approx(9.0)


# --- 4. route start direction (ESP_Ceuta-11_1_T-1) ------------------------------------------

def _crossing_file(tmp_path):
    """Main lane 100 along +x (x 0 .. 200) and a short lanelet 200 that crosses it at 60 deg
    through the ego position (30, 0), ending 15 m further; time-only goal.  The route planner's
    shortest (survival) route starts on the crossing lanelet."""
    main = _straight_lanes(1, 200.0)
    a = math.radians(60.0)
    u = np.linspace(-15.0, 15.0, 7)
    cross = _lanelet(200, np.stack([30.0 + u * math.cos(a), u * math.sin(a)], -1))
    sc = _scenario(main + [cross], [])
    return _write(tmp_path / "cross.xml", sc, [_problem(1, (30.0, 0.0), 0.0, 8.0, [_goal(t=(40, 60))])])


def test_route_starts_on_a_lanelet_along_the_ego_heading(tmp_path):
    import logging

    from commonroad_route_planner.reference_path_planner import ReferencePathPlanner
    from commonroad_route_planner.route_planner import RoutePlanner

    f = _crossing_file(tmp_path)
    scenario, pps = load_scenario(f)
    pp = pps.planning_problem_dict[1]
    routes = RoutePlanner(scenario.lanelet_network, pp, scenario=scenario, logging_level=logging.CRITICAL).plan_routes()
    raw = ReferencePathPlanner(scenario.lanelet_network, pp, routes, logging_level=logging.CRITICAL) \
        .plan_shortest_reference_path(retrieve_shortest=True, consider_least_lance_changes=True)
    assert list(raw.lanelet_ids) == [200]  # what the route planner alone picks: the crossing lanelet
    sc = build_scene(f)
    assert sc.route_lanelet_ids == [100] and "[200] dropped" in sc.route_note
    assert sc.start_heading_error < 0.01
    assert sc.initial_state.s_d == pytest.approx(8.0, rel=0.01) and abs(sc.initial_state.d_d) < 0.1


def test_esp_ceuta_reference_path_follows_the_ego():
    """ESP_Ceuta-11_1_T-1: three lanelets overlap at the start; the route used to begin on 71070
    (1.04 rad, the ego heads 2.49 rad), so the ego's Frenet speed was s_d = -0.8, d_d = 8.5 m/s
    and all 1000 FOP candidates broke the speed and curvature limits at cycle 0."""
    from warp_sp.core.evaluator import BatchEvaluator
    from warp_sp.core.params import EvalConfig, SamplingGrid

    sc = build_scene(_shared("ESP_Ceuta-11_1_T-1.xml.gz"))
    assert sc.route_lanelet_ids[0] == 69620 and 71070 not in sc.route_lanelet_ids
    assert sc.start_heading_error < 0.1
    v0 = sc.initial_pose[3]
    assert sc.initial_state.s_d == pytest.approx(v0, rel=0.1) and abs(sc.initial_state.d_d) < 0.5
    near = (sc.path.s > sc.initial_state.s - 5) & (sc.path.s < sc.initial_state.s + 60)
    # the real left turn: lanelet 69620's centre line reaches 0.19 1/m, the vehicle allows 0.345
    assert np.max(np.abs(sc.path.kappa[near])) < min(0.2, EvalConfig().vehicle.kappa_max)
    ev = BatchEvaluator(EvalConfig(), device="cpu")
    ev.set_problem(sc.problem(sc.initial_state, sc.t_start))
    res = ev.evaluate(SamplingGrid.for_n(1000).candidates().astype(np.float32))
    reasons = np.asarray(res.reasons)
    assert np.sum(reasons == 0) >= 500  # most of the FOP-1000 grid is feasible at cycle 0
    assert np.sum(reasons & 1) == 0  # no speed-limit violation


@pytest.mark.parametrize("sid", ["USA_US101-26_1_T-1", "USA_US101-29_1_T-1"])
def test_lane_change_into_the_goal_lane_holds_the_goal_heading(sid):
    """The route changes into the goal's lane in the section that holds the goal.  The route
    planner's default ends that lane change at the goal's centre, so the path crossed the goal
    region 0.1-0.3 rad off the lane (outside the goal's orientation interval; up to 0.09 1/m on a
    straight freeway).  Now the lane change spans the section: on the path, some point of the goal
    region has the goal's heading, and the path stays almost straight."""
    from warp_sp.scenes.scenario import GOAL_POSE_MIN_M, goal_pose_length
    from warp_sp.scenes.goal import GoalArrays

    sc = build_scene(_shared(sid + ".xml.gz"))
    g = GoalArrays.from_commonroad(sc.goal)
    p = sc.path
    ahead = p.s >= sc.initial_state.s
    assert np.max(np.abs(p.kappa[ahead])) < 0.02
    # every probe of the path (0.5 m apart) inside the goal's position also has the goal's heading,
    # and they span more than the re-planning threshold
    pts = [(x, y, th) for x, y, th in zip(p.x[ahead][::5], p.y[ahead][::5], p.theta[ahead][::5])
           if g._position_in(0, x, y)]
    assert len(pts) * 0.5 >= GOAL_POSE_MIN_M
    assert all(g.pose_in(0, x, y, th) for x, y, th in pts)
    xy = np.stack([p.x[ahead], p.y[ahead]], axis=1)
    assert goal_pose_length(xy, sc.goal) >= GOAL_POSE_MIN_M


def test_goal_pose_length_hand_computed(tmp_path):
    """A straight 20 m polyline heading +x through a 4 m x 2 m goal rectangle centred at x = 10:
    4 m of it meet the goal when the orientation interval holds 0, none when it does not; a goal
    state without orientation, or a goal without position, is not measured (None)."""
    from commonroad.common.util import AngleInterval, Interval
    from commonroad.geometry.shape import Rectangle
    from commonroad.planning.goal import GoalRegion
    from commonroad.scenario.state import CustomState

    from warp_sp.scenes.scenario import goal_pose_length

    poly = np.array([[0.0, 0.0], [20.0, 0.0]])
    rect = Rectangle(4.0, 2.0, center=np.array([10.0, 0.0]))

    def goal(**kw):
        return GoalRegion([CustomState(time_step=Interval(0, 10), **kw)])

    assert goal_pose_length(poly, goal(position=rect, orientation=AngleInterval(-0.2, 0.2))) == pytest.approx(4.0, abs=0.3)
    assert goal_pose_length(poly, goal(position=rect, orientation=AngleInterval(0.5, 0.9))) == 0.0
    assert goal_pose_length(poly, goal(position=rect)) is None
    assert goal_pose_length(poly, goal(orientation=AngleInterval(-0.2, 0.2))) is None


# --- 5. road boundary -----------------------------------------------------------------------

def test_off_road_synthetic(tmp_path):
    from warp_sp.scenes.scenario import EGO_WIDTH, drivable_area, off_road, off_road_distance

    sc = build_scene(_road_file(tmp_path, n_lanes=2, length=300.0))
    top = LANE_W * 1 + 0.5 * LANE_W  # left edge of the outermost lane, y = 5.25
    assert not off_road(sc, 100.0, 0.0, 0.0) and not off_road(sc, 100.0, LANE_W, 0.0)
    assert off_road_distance(sc, 100.0, 0.0, 0.0) == 0.0
    assert off_road(sc, 100.0, top + 10.0, 0.0)  # 10 m beside the outermost lane
    assert off_road_distance(sc, 100.0, top + 10.0, 0.0) == pytest.approx(10.0 + 0.5 * EGO_WIDTH, abs=1e-6)
    # the footprint overhangs the edge by 0.2 m: within the 0.3 m tolerance; by 0.5 m: off road
    y02 = top - 0.5 * EGO_WIDTH + 0.2
    y05 = top - 0.5 * EGO_WIDTH + 0.5
    assert not off_road(sc, 100.0, y02, 0.0) and off_road(sc, 100.0, y02, 0.0, tol=0.1)
    assert off_road(sc, 100.0, y05, 0.0)
    assert off_road_distance(sc, 100.0, y05, 0.0) == pytest.approx(0.5, abs=0.02)
    # turned across the road (90 deg) on the lane border y = 1.75: 4.57 m long, fits in the 7 m
    # road (y -1.75 .. 5.25); at y = 4 it sticks out by 1 m
    assert not off_road(sc, 100.0, 1.75, math.pi / 2)
    assert off_road(sc, 100.0, 4.0, math.pi / 2)
    # beyond the road's end
    assert off_road(sc, 305.0, 0.0, 0.0)
    # the union is built once and cached on the scene
    g = drivable_area(sc)
    assert drivable_area(sc) is g and sc.drivable is g
    assert g.area == pytest.approx(2 * LANE_W * 300.0, rel=1e-3)


@pytest.mark.slow
def test_initial_pose_of_every_bundled_file_is_on_road():
    """The initial pose of every bundled scenario lies on the lanelet network; 60 m beside the
    path (to the left or right, whichever is outside the network) it does not."""
    from warp_sp.core.refpath import frenet_to_cartesian_xy, interpolate
    from warp_sp.scenes.scenario import off_road

    for f in FILES:
        sc = build_scene(f)
        x, y, th, _ = sc.initial_pose
        assert not off_road(sc, x, y, th), f.name
        s = sc.initial_state.s + 10.0
        th_s = float(interpolate(sc.path, s)["theta"])
        far = [frenet_to_cartesian_xy(sc.path, s, d) for d in (60.0, -60.0)]
        assert any(off_road(sc, float(p[0]), float(p[1]), th_s) for p in far), f.name


# --- 6. exact rectangle overlap -------------------------------------------------------------

@pytest.mark.slow
def test_rect_overlap_agrees_with_shapely():
    import shapely

    from warp_sp.scenes.geometry import rect_corners, rect_overlap

    rng = np.random.default_rng(7)
    n = 20000
    L1, W1 = rng.uniform(0.5, 12.0, n), rng.uniform(0.5, 3.0, n)
    L2, W2 = rng.uniform(0.5, 12.0, n), rng.uniform(0.5, 3.0, n)
    h1, h2 = rng.uniform(-math.pi, math.pi, n), rng.uniform(-math.pi, math.pi, n)
    x1, y1 = rng.uniform(-5, 5, n), rng.uniform(-5, 5, n)
    # a third of the pairs uniform, two thirds near contact: rectangle 2 moved along a random
    # direction until it just touches rectangle 1 (bisection on shapely's distance), then
    # pushed in / out by 1e-6 .. 1e-2 m
    x2, y2 = x1 + rng.uniform(-15, 15, n), y1 + rng.uniform(-15, 15, n)
    near = np.arange(n) >= n // 3
    phi = rng.uniform(-math.pi, math.pi, n)
    u = np.stack([np.cos(phi), np.sin(phi)], -1)
    lo, hi = np.zeros(n), np.full(n, 20.0)
    P1 = shapely.polygons(rect_corners(x1, y1, h1, L1, W1))
    for _ in range(45):
        mid = 0.5 * (lo + hi)
        P2 = shapely.polygons(rect_corners(x1 + mid * u[:, 0], y1 + mid * u[:, 1], h2, L2, W2))
        hit = shapely.intersects(P1, P2)
        lo, hi = np.where(hit, mid, lo), np.where(hit, hi, mid)
    push = rng.choice([-1.0, 1.0], n) * 10 ** rng.uniform(-6, -2, n)
    r = hi + push
    x2 = np.where(near, x1 + r * u[:, 0], x2)
    y2 = np.where(near, y1 + r * u[:, 1], y2)
    P2 = shapely.polygons(rect_corners(x2, y2, h2, L2, W2))
    ref = shapely.intersects(P1, P2)
    got = rect_overlap(x1, y1, h1, L1, W1, x2, y2, h2, L2, W2)
    assert got.shape == (n,) and got.dtype == bool
    assert np.array_equal(got, ref), np.nonzero(got != ref)[0][:10]
    assert 0.3 < ref[near].mean() < 0.7 and ref[~near].mean() > 0.05  # both outcomes well represented
    # exactly touching, axis-aligned (exact arithmetic): overlap, like shapely
    assert rect_overlap(0.0, 0.0, 0.0, 4.0, 2.0, 4.0, 0.0, 0.0, 4.0, 2.0)
    assert rect_overlap(0.0, 0.0, 0.0, 4.0, 2.0, 4.0, 2.0, 0.0, 4.0, 2.0)  # corner to corner
    assert not rect_overlap(0.0, 0.0, 0.0, 4.0, 2.0, 4.0 + 1e-9, 0.0, 0.0, 4.0, 2.0)
    # broadcasting: one ego against many obstacles
    out = rect_overlap(0.0, 0.0, 0.0, 4.0, 2.0, np.array([0.0, 10.0, 3.9]), 0.0, 0.0, 4.0, 2.0)
    assert out.tolist() == [True, False, True]


def test_collides_agrees_with_shapely_on_a_real_scene(scenes):
    from warp_sp.scenes.scenario import collides_shapely

    sc = max(scenes, key=lambda q: q.n_obstacles)
    rng = np.random.default_rng(3)
    x0, y0 = sc.initial_pose[:2]
    got, ref = [], []
    for _ in range(1500):
        x, y, h = x0 + rng.uniform(-25, 25), y0 + rng.uniform(-25, 25), rng.uniform(-math.pi, math.pi)
        k = int(rng.integers(sc.t_start, sc.n_steps))
        got.append(collides(sc, x, y, h, k))
        ref.append(collides_shapely(sc, x, y, h, k))
    assert got == ref and 10 < sum(ref) < 1490
    assert not collides(sc, x0, y0, 0.0, -1) and not collides(sc, x0, y0, 0.0, sc.obstacles.n_steps)


# --- 7. goal reachability -------------------------------------------------------------------

def _far(v0, a, vcap, tau):
    """Hand formula: distance accelerating at a from v0 up to vcap."""
    t1 = (vcap - v0) / a
    return v0 * tau + 0.5 * a * tau ** 2 if tau <= t1 else v0 * t1 + 0.5 * a * t1 ** 2 + vcap * (tau - t1)


def test_goal_reachable_distance_rule(tmp_path):
    """v0 = 10 m/s, goal window ends 8 s after the start: at most 10 t1 + 1.5 t1^2 + 14 (8 - t1)
    = 109.3 m (t1 = 4/3 s) can be covered.  A goal rectangle entered 95 m ahead is reachable,
    one entered 115 m ahead is not."""
    from warp_sp.scenes.scenario import goal_reachable

    reach = _far(10.0, 3.0, 14.0, 8.0)
    assert reach == pytest.approx(109.33, abs=0.01)
    # ego at x = 20; rectangle of length 10 centred at 20 + entry + 5
    ok = build_scene(_road_file(tmp_path, "a.xml", goals=[_goal(t=(40, 80), rect=(10.0, 3.0, (20.0 + 95 + 5, 0.0)))]))
    no = build_scene(_road_file(tmp_path, "b.xml", goals=[_goal(t=(40, 80), rect=(10.0, 3.0, (20.0 + 115 + 5, 0.0)))]))
    assert ok.n_steps == 80 and no.n_steps == 80
    assert ok.goal_reachable is True and goal_reachable(ok)[0] is True
    assert no.goal_reachable is False and "at most 109.3 m coverable by 8.0 s" in no.goal_reason
    # the reachable one is really reached: accelerate at 3 m/s^2 up to 14 m/s, check CommonRoad's goal test
    hit = [k for k in range(1, 81) if is_goal_reached(ok, 20.0 + _far(10.0, 3.0, 14.0, 0.1 * k), 0.0, 0.0,
                                                      min(10.0 + 0.3 * k, 14.0), k)]
    assert hit
    # a stricter vehicle (1 m/s^2, 11 m/s) cannot
    assert goal_reachable(ok, a_max=1.0, v_max=11.0)[0] is False


def test_goal_reachable_braking_time_and_orientation(tmp_path):
    from warp_sp.scenes.scenario import goal_reachable

    # region 5 .. 12 m ahead, window opens at 9 s: braking at 3 m/s^2 from 10 m/s needs 16.7 m, so
    # the ego is past the region when the window opens ...
    passed = build_scene(_road_file(tmp_path, "c.xml", goals=[_goal(t=(90, 100), rect=(7.0, 3.0, (20.0 + 8.5, 0.0)))]),
                         check_start=False)
    assert passed.goal_reachable is False and "passed before its time window" in passed.goal_reason
    # ... but a region 14 .. 20 m ahead holds the stopped ego
    stop = build_scene(_road_file(tmp_path, "d.xml", goals=[_goal(t=(90, 100), rect=(6.0, 3.0, (20.0 + 17.0, 0.0)))]))
    assert stop.goal_reachable is True
    assert goal_reachable(stop, a_max=2.0)[0] is False  # 25 m to stop at 2 m/s^2
    # the goal orientation points against the road
    back = build_scene(_road_file(tmp_path, "e.xml", goals=[_goal(t=(40, 80), rect=(10.0, 3.0, (80.0, 0.0)),
                                                               orientation=(3.0, 3.3))]))
    assert back.goal_reachable is False and "orientation" in back.goal_reason
    along = build_scene(_road_file(tmp_path, "f.xml", goals=[_goal(t=(40, 80), rect=(10.0, 3.0, (80.0, 0.0)),
                                                                orientation=(-0.2, 0.2))]))
    assert along.goal_reachable is True
    # a region 12 m to the left of the route, beyond the box's lateral range (1.7 m): never entered
    off = build_scene(_road_file(tmp_path, "g.xml", goals=[_goal(t=(40, 80), rect=(10.0, 1.0, (80.0, 12.0)))]))
    assert off.goal_reachable is False and "does not pass the goal region" in off.goal_reason


def test_goal_reachable_time_only(tmp_path):
    # window 4 .. 6 s inside the scene: reachable
    sc = build_scene(_road_file(tmp_path, "h.xml", goals=[_goal(t=(40, 60))]))
    assert sc.goal_reachable is True and "time-only" in sc.goal_reason
    # window 35 .. 36 s: the scene is capped at 15 s, the goal is not within the scene's window
    f = _road_file(tmp_path, "i.xml", length=600.0, goals=[_goal(t=(350, 360))])
    capped = build_scene(f)
    assert capped.capped and capped.n_steps == 150
    assert capped.goal_reachable is False and "misses" in capped.goal_reason
    assert build_scene(f, max_window_steps=None).goal_reachable is True
    # window 15.5 .. 16.5 s (CHN_Sha-*): a finite goal ending within 30 s is not cut by the cap
    f = _road_file(tmp_path, "i2.xml", length=600.0, goals=[_goal(t=(155, 165))])
    sha = build_scene(f)
    assert not sha.capped and sha.n_steps == 165 and sha.goal_reachable is True
    cut = build_scene(f, max_goal_window_steps=None)
    assert cut.capped and cut.n_steps == 150 and cut.goal_reachable is False
    # 40 m of road ahead, window opens at 9 s, v0 = 14 m/s: braking stops after 32.7 m, before the
    # path end (37 m): reachable; at 18 m/s (54 m) the path end comes first
    ok = build_scene(_road_file(tmp_path, "j.xml", length=60.0, v0=14.0, goals=[_goal(t=(90, 100))]))
    assert ok.goal_reachable is True
    no = build_scene(_road_file(tmp_path, "k.xml", length=60.0, v0=18.0, goals=[_goal(t=(90, 100))]))
    assert no.goal_reachable is False and "path end" in no.goal_reason


def test_bundled_scenes_have_goal_reachability(scenes):
    for sc in scenes:
        assert isinstance(sc.goal_reachable, bool) and sc.goal_reason
