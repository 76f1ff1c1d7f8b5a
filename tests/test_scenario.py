"""Scenario loading, Frenet projection, goal and independent collision checks."""
from __future__ import annotations

import dataclasses
import gzip
import math
import re
from pathlib import Path

import numpy as np
import pytest

from warp_sp.containers import ObstaclePrediction
from warp_sp.refpath import frenet_to_cartesian_xy, interpolate, project, reference_path_from_polyline
from warp_sp.scenario import (ScenarioError, build_scene, collides, is_goal_reached, load_scenario,
                              min_obstacle_distance, obstacle_boxes, reached_path_end)

DATA = Path(__file__).resolve().parent.parent / "data" / "scenarios"
FILES = sorted(DATA.glob("*.xml.gz"))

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
        assert 30 <= sc.n_steps - sc.t_start <= 150
        assert sc.path.ds == pytest.approx(0.1)
        # the path extends >= 30 m beyond the route end, and the start is on it
        assert sc.path.s[-1] - sc.s_route_end >= 25.0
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

    from warp_sp.splits import DEFAULT_MANIFEST, SPLITS_CSV, load_split, make_splits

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


def test_usable_csv_covers_bundle():
    import csv

    from warp_sp.splits import USABLE_CSV

    rows = {r["file"]: r for r in csv.DictReader(open(USABLE_CSV))}
    for f in FILES:
        assert rows[f.name]["usable"] == "1" and rows[f.name]["split"] == "test"
    bad = [r for r in rows.values() if r["usable"] == "0"]
    assert bad and all(r["reason"] and r["reason"] != "ok" for r in bad)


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


def test_effective_dt_header_fix():
    from warp_sp.scenario import effective_dt

    for f in FILES:
        scenario, _ = load_scenario(f)
        dt, ratio = effective_dt(scenario)
        if f.name.startswith(("DEU_Flensburg", "DEU_Lohmar", "USA_US101")):
            assert dt == scenario.dt and ratio == 1.0  # SUMO / NGSIM headers are right
        if f.name.startswith("CHN_SIND"):
            assert scenario.dt == pytest.approx(0.1) and dt == pytest.approx(0.5)  # SinD: 0.5 s steps
