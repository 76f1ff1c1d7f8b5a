"""The drivable corridor (warp_sp.scenes.corridor) and the evaluator's road check (REJECT_OFF_ROAD).

* corridor_bounds: hand-built roads (straight, island, separate strips, annulus, oblique map end,
  reference point outside) and a per-sample shapely intersection on a bundled scenario;
* the kernels (both launch shapes, grids and arbitrary samples) against the float64 oracle on
  random curved problems with random corridors, bit for bit;
* hand cases: a straight road with corridor [-2, 2], a circle where the outer corners reach
  past the lateral extent of the straight-road formula;
* a property test on a synthetic curved road of varying width: exact executed footprints
  (shapely rectangles) inside the road by more than the tolerance are never rejected, those
  more than 0.5 m outside always are;
* the closed loop on a bundled scene that used to end "off_road".
"""
import math
from pathlib import Path

import numpy as np
import pytest
import shapely
import warp as wp

from warp_sp.core.containers import (REJECT_NAMES, REJECT_OFF_ROAD, ROAD_COLUMNS, EgoState, ObstaclePrediction,
                                PlanningProblem, ReferencePath)
from warp_sp.scenes.corridor import corridor_bounds, map_open_ends
from warp_sp.core.evaluator import BatchEvaluator, factorize, init_warp
from warp_sp.core.params import EvalConfig, SamplingGrid
from warp_sp.core.reference import evaluate_reference, footprint_lateral_extent
from warp_sp.core.refpath import circle_path, reference_path_from_polyline, straight_path

from .helpers import assert_matches, random_candidates, random_problem, with_random_corridor

init_warp()
CONFIGS = [("cpu", "rows"), ("cpu", "steps")] + ([("cuda:0", "steps")] if wp.get_cuda_device_count() > 0 else [])
DATA = Path(__file__).resolve().parents[1] / "data" / "scenarios"


def _box(x0, x1, y0, y1):
    return shapely.box(x0, y0, x1, y1)


# --- corridor_bounds ------------------------------------------------------------------------------

def test_straight_road_hand_values():
    path = straight_path(100)
    dl, dr = corridor_bounds(path, _box(-5, 105, -2, 3.5))
    np.testing.assert_allclose(dl, 3.5, atol=1e-9)
    np.testing.assert_allclose(dr, -2.0, atol=1e-9)


def test_island_and_the_piece_that_contains_the_reference_point():
    path = straight_path(100)
    road = _box(-5, 105, -2, 3.5).difference(_box(40, 60, 1.5, 2.5))  # a traffic island left of the path
    dl, dr = corridor_bounds(path, road)
    x = path.x
    np.testing.assert_allclose(dl[(x > 40.05) & (x < 59.95)], 1.5, atol=1e-9)
    np.testing.assert_allclose(dl[(x < 39.95) | (x > 60.05)], 3.5, atol=1e-9)
    # two strips: the one the reference line lies in bounds the corridor, not the far one
    dl, dr = corridor_bounds(path, _box(-5, 105, -2, 2).union(_box(-5, 105, 4, 6)))
    np.testing.assert_allclose(dl, 2.0, atol=1e-9)
    # no boundary within reach: the reach
    dl, dr = corridor_bounds(path, _box(-5, 105, -30, 30), reach=7.0)
    np.testing.assert_allclose(dl, 7.0)
    np.testing.assert_allclose(dr, -7.0)


def test_annulus_road_on_a_circle():
    R = 30.0
    path = circle_path(R, 150)  # counter-clockwise: the centre (0, 0) is to the left
    centre = (0.0, 0.0)
    road = shapely.Point(centre).buffer(R + 4.0, quad_segs=512).difference(
        shapely.Point(centre).buffer(R - 3.0, quad_segs=512))
    dl, dr = corridor_bounds(path, road)
    np.testing.assert_allclose(dl, 3.0, atol=1e-3)
    np.testing.assert_allclose(dr, -4.0, atol=1e-3)


def test_oblique_map_end_and_samples_outside():
    path = straight_path(150)
    end = shapely.LineString([(96, 3), (100, -2)])  # the recorded map ends obliquely
    road = shapely.Polygon([(-5, -2), (100, -2), (96, 3), (-5, 3)])
    x = path.x
    dl, dr = corridor_bounds(path, road)
    # without the open ends the corridor collapses where the normal leaves through the end edge
    i98 = np.argmin(np.abs(x - 98))
    assert dl[i98] == pytest.approx(3 - (98 - 96) * 5 / 4, abs=1e-9)
    dl, dr = corridor_bounds(path, road, open_ends=end)
    assert dl[i98] == pytest.approx(10.0) and dr[i98] == pytest.approx(-2.0)
    # beyond the map the last inside sample's bounds are held
    last = np.nonzero(x < 100 - 1e-9)[0][-1]
    np.testing.assert_allclose(dl[x > 100.05], dl[last])
    np.testing.assert_allclose(dr[x > 100.05], dr[last])
    # a gap in the middle (reference point outside): interpolated between its neighbours
    gap = _box(-5, 40, -2, 3).union(_box(42, 105, -1, 4))
    dl, dr = corridor_bounds(path, gap.difference(_box(39.9, 42.1, -0.5, 0.5)))
    inner = (x > 40.0) & (x < 42.0)
    assert np.all((dl[inner] >= 3.0 - 1e-9) & (dl[inner] <= 4.0 + 1e-9))
    assert np.all(np.diff(dl[inner]) >= -1e-12)
    # nothing inside: no constraint
    dl, dr = corridor_bounds(path, _box(-5, 105, 50, 60))
    assert np.all(np.isposinf(dl)) and np.all(np.isneginf(dr))
    dl, dr = corridor_bounds(path, shapely.Polygon())
    assert np.all(np.isposinf(dl)) and np.all(np.isneginf(dr))
    with pytest.raises(ValueError, match="reach"):
        corridor_bounds(path, road, reach=0.0)


def test_map_open_ends_are_the_free_lanelet_ends():
    from commonroad.scenario.lanelet import Lanelet, LaneletNetwork

    def lanelet(i, x0, x1, pred=None, succ=None):
        xs = np.array([x0, x1], float)
        return Lanelet(np.stack([xs, [2.0, 2.0]], -1), np.stack([xs, [0.0, 0.0]], -1), np.stack([xs, [-2.0, -2.0]], -1),
                       i, predecessor=pred or [], successor=succ or [])

    net = LaneletNetwork.create_from_lanelet_list([lanelet(1, 0, 10, succ=[2]), lanelet(2, 10, 20, pred=[1])])
    ends = map_open_ends(net)
    assert len(ends.geoms) == 2
    got = sorted(tuple(map(tuple, np.round(np.asarray(g.coords), 6))) for g in ends.geoms)
    assert got == [((0.0, 2.0), (0.0, -2.0)), ((20.0, 2.0), (20.0, -2.0))]


def _slow_bounds(path, road, i, reach):
    """One sample by shapely: the piece of the normal segment ∩ road that contains the point."""
    R = np.array([path.x[i], path.y[i]])
    n = np.array([-math.sin(path.theta[i]), math.cos(path.theta[i])])
    seg = shapely.LineString([R - reach * n, R + reach * n])
    for part in shapely.get_parts(seg.intersection(road)):
        if part.geom_type == "LineString" and part.distance(shapely.Point(R)) < 1e-9:
            t = (np.asarray(part.coords) - R) @ n
            return t.max(), t.min()
    raise AssertionError("reference point not on any piece")


@pytest.mark.skipif(not (DATA / "DEU_Flensburg-15_1_T-1.xml.gz").exists(), reason="bundled scenarios missing")
def test_scene_corridor_matches_per_sample_shapely():
    from warp_sp.scenes.scenario import build_scene, drivable_area

    sc = build_scene(DATA / "DEU_Flensburg-15_1_T-1.xml.gz")
    assert sc.path.has_corridor
    road = drivable_area(sc)
    dl, dr = corridor_bounds(sc.path, road)  # without open ends, as the slow version
    inside = shapely.contains_xy(road, sc.path.x, sc.path.y)
    idx = np.nonzero(inside)[0][::7]
    assert len(idx) > 50
    slow = np.array([_slow_bounds(sc.path, road, i, 10.0) for i in idx])
    np.testing.assert_allclose(dl[idx], slow[:, 0], atol=1e-7)
    np.testing.assert_allclose(dr[idx], slow[:, 1], atol=1e-7)
    assert np.all(sc.path.d_right[inside] <= 0) and np.all(sc.path.d_left[inside] >= 0)


# --- containers -------------------------------------------------------------------------------------

def test_reference_path_corridor_fields():
    p = straight_path(10)
    assert np.all(np.isposinf(p.d_left)) and np.all(np.isneginf(p.d_right)) and not p.has_corridor
    t = p.table()
    assert t.shape == (len(p.s), ROAD_COLUMNS) and np.all(t[:, 5] == 1e6) and np.all(t[:, 6] == -1e6)
    M = len(p.s)
    dl = np.full(M, 3.0)
    dl[50] = 1.0
    q = p.with_corridor(dl, np.full(M, -2.0))
    assert q.has_corridor and q.table()[50, 5] == 1.0
    w = q.table(window=0.25)  # 3 samples either side take the narrow one
    np.testing.assert_array_equal(np.nonzero(w[:, 5] == 1.0)[0], np.arange(47, 54))
    for bad, msg in (((np.zeros(M - 1), np.zeros(M)), "shape"), ((np.full(M, np.nan), np.zeros(M)), "NaN"),
                     ((np.full(M, -1.0), np.zeros(M)), "empty corridor")):
        with pytest.raises(ValueError, match=msg):
            p.with_corridor(*bad)
    with pytest.raises(ValueError, match="road_tolerance"):
        EvalConfig(road_tolerance=-0.1)
    assert REJECT_NAMES[REJECT_OFF_ROAD] == "off_road" and REJECT_OFF_ROAD == 64


# --- the evaluator: hand cases --------------------------------------------------------------------

def _straight_problem(dl=2.0, dr=-2.0, d0=0.0):
    p = straight_path(200)
    M = len(p.s)
    return PlanningProblem(p.with_corridor(np.full(M, dl), np.full(M, dr)), ObstaclePrediction.empty(),
                           EgoState(10, 10, 0, d0, 0, 0), 10.0)


@pytest.mark.parametrize("device,shape", CONFIGS)
@pytest.mark.parametrize("grid", [False, True])
def test_straight_road_hand_case(device, shape, grid):
    # W = 1.844: a plan ending at d = 1.5 reaches 1.5 + 0.922 > 2 (rejected with tol 0); d = 0.5 does not.
    cand = np.array([[1.5, 10, 4], [0.5, 10, 4], [-1.5, 10, 4], [-0.5, 10, 4]], np.float32)
    factors = factorize(cand) if grid else None
    prob = _straight_problem()
    for cfg, want in ((EvalConfig(road_tolerance=0.0), [REJECT_OFF_ROAD, 0, REJECT_OFF_ROAD, 0]),
                      (EvalConfig(road_tolerance=0.6), [0, 0, 0, 0]),  # 2.42 < 2 + 0.6
                      (EvalConfig(road_tolerance=0.0, check_road=False), [0, 0, 0, 0])):
        ev = BatchEvaluator(cfg, device=device, shape=shape)
        ev.set_problem(prob)
        np.testing.assert_array_equal(ev.evaluate(cand, factors=factors, output="numpy").reasons, want)
        np.testing.assert_array_equal(evaluate_reference(prob, cand, cfg)["reasons"], want)
    # a plan that keeps its offset (no heading change): the limit is d = 2 - W/2 exactly
    ev = BatchEvaluator(EvalConfig(road_tolerance=0.0), device=device, shape=shape)
    half = 0.5 * EvalConfig().vehicle.width
    for d, want in ((2 - half - 1e-3, 0), (2 - half + 1e-3, REJECT_OFF_ROAD)):
        ev.set_problem(_straight_problem(d0=d))
        assert ev.evaluate(np.array([[d, 10, 4]], np.float32), output="numpy").reasons[0] == want


@pytest.mark.parametrize("device,shape", CONFIGS)
def test_outer_corners_in_a_curve(device, shape):
    # On a left circle of radius R the outer (right) corners of an ego that follows it at d = 0 lie
    # R - sqrt((L/2)^2 + (R + W/2)^2) from the line, beyond the W/2 of the straight-road formula.
    R = 20.0
    veh = EvalConfig().vehicle
    corner = R - math.hypot(veh.length / 2, R + veh.width / 2)  # -1.0464
    assert corner < -veh.width / 2 - 0.1
    hi, lo = footprint_lateral_extent([0.0], [-R], [0.0], [0.0], [-R], [0.0], [1 / R], veh.length, veh.width)
    assert lo[0] == pytest.approx(corner, abs=1e-12) and hi[0] == pytest.approx(veh.width / 2, abs=1e-12)
    path = circle_path(R, 120)
    M = len(path.s)
    ev = BatchEvaluator(EvalConfig(road_tolerance=0.0, check_curvature=False), device=device, shape=shape)
    cand = np.array([[0.0, 5.0, 3.0]], np.float32)
    for d_right, want in ((corner + 0.02, REJECT_OFF_ROAD), (corner - 0.02, 0)):
        prob = PlanningProblem(path.with_corridor(np.full(M, 3.0), np.full(M, d_right)), ObstaclePrediction.empty(),
                               EgoState(10, 5, 0, 0, 0, 0), 5.0)
        ev.set_problem(prob)
        assert ev.evaluate(cand, output="numpy").reasons[0] == want
        assert evaluate_reference(prob, cand, ev.config)["reasons"][0] == want


# --- the evaluator against the oracle ------------------------------------------------------------

@pytest.mark.parametrize("device,shape", CONFIGS)
@pytest.mark.parametrize("seed", [0, 3, 4])
def test_random_corridors_match_oracle(device, shape, seed):
    rng = np.random.default_rng(seed)
    prob = with_random_corridor(rng, random_problem(rng, t0=int(rng.integers(0, 20))))
    cand = random_candidates(rng, 200)
    ev = BatchEvaluator(EvalConfig(), device=device, shape=shape)
    ev.set_problem(prob)
    ref = evaluate_reference(prob, cand)
    assert_matches(ev.evaluate(cand, output="numpy"), ref)
    # the road check decides some candidates on its own, and some stay feasible
    assert np.sum(ref["reasons"] == REJECT_OFF_ROAD) >= 5 and np.sum(ref["reasons"] == 0) >= 5
    grid = SamplingGrid.uniform(6).candidates()
    assert_matches(ev.evaluate(grid, factors=factorize(grid), output="numpy"), evaluate_reference(prob, grid))


@pytest.mark.parametrize("device,shape", CONFIGS)
def test_tight_curve_and_batches_match_oracle(device, shape):
    rng = np.random.default_rng(11)
    base = PlanningProblem(circle_path(15.0, 150), ObstaclePrediction.empty(), EgoState(5, 6, 0, 0.3, 0.2, 0), 6.0)
    probs = [with_random_corridor(rng, base, half_width=2.0, wobble=0.5) for _ in range(2)]
    probs.append(with_random_corridor(rng, random_problem(rng)))
    probs.append(random_problem(rng))  # no corridor
    cfg = EvalConfig(check_curvature=False)
    cand = np.stack([random_candidates(rng, 120) for _ in probs])
    cand[:2, :, 1] = np.clip(cand[:2, :, 1], 0, 9)
    ev = BatchEvaluator(cfg, device=device, shape=shape)
    ev.set_problems(probs)
    res = ev.evaluate(cand, output="numpy")
    reasons = np.asarray(res.reasons)
    n_road = 0
    for p, prob in enumerate(probs):
        ref = evaluate_reference(prob, cand[p], cfg)
        np.testing.assert_array_equal(reasons[p], ref["reasons"])
        n_road += np.sum(ref["reasons"] & REJECT_OFF_ROAD > 0)
    assert n_road >= 20 and not np.any(reasons[3] & REJECT_OFF_ROAD)


# --- property: exact footprints on a synthetic curved road -------------------------------------

def _curved_road():
    pts, h = [np.zeros(2)], 0.0
    for kind, a, b in (("s", 30, 0), ("a", 18.0, math.pi / 2), ("s", 25, 0), ("a", 25.0, -math.pi / 3), ("s", 60, 0)):
        if kind == "s":
            pts += [pts[-1] + (i + 1) * np.array([math.cos(h), math.sin(h)]) for i in range(a)]
        else:
            n = int(abs(b) * a)
            for _ in range(n):
                h += b / n
                pts.append(pts[-1] + abs(b / n) * a * np.array([math.cos(h), math.sin(h)]))
    path = reference_path_from_polyline(np.array(pts))
    wl = 2.4 + 0.4 * np.sin(path.s / 14.0)  # lane widths that vary along the road
    wr = 2.3 + 0.4 * np.cos(path.s / 9.0)
    n = np.stack([-np.sin(path.theta), np.cos(path.theta)], -1)
    v = np.r_[np.arange(0, len(path.s) - 1, 5), len(path.s) - 1]  # boundary vertices every 0.5 m
    road = shapely.Polygon(np.concatenate([(path.xy + wl[:, None] * n)[v], (path.xy - wr[:, None] * n)[v][::-1]]))
    return path, road, wl, wr


def _footprints(traj, length, width):
    x, y, th = traj[:, 1], traj[:, 2], traj[:, 3]
    c, s = np.cos(th)[:, None], np.sin(th)[:, None]
    sx = np.array([1, -1, -1, 1]) * 0.5 * length
    sy = np.array([1, 1, -1, -1]) * 0.5 * width
    return x[:, None] + sx * c - sy * s, y[:, None] + sx * s + sy * c


def test_exact_footprints_inside_are_kept_and_outside_are_rejected():
    path, road, wl, wr = _curved_road()
    assert road.is_valid and np.abs(path.kappa).max() > 0.05
    dl, dr = corridor_bounds(path, road)
    np.testing.assert_allclose(dl, wl, atol=5e-3)
    np.testing.assert_allclose(dr, -wr, atol=5e-3)
    path = path.with_corridor(dl, dr)
    cfg = EvalConfig()
    tol = cfg.road_tolerance
    ev = BatchEvaluator(cfg)
    rng = np.random.default_rng(0)
    shapely.prepare(road)
    f = np.linspace(0, 1, 12, endpoint=False)
    kept_in = rejected_out = 0
    for _ in range(4):
        ego = EgoState(rng.uniform(5, path.length - 60), rng.uniform(3, 9), 0, rng.uniform(-0.8, 0.8),
                       rng.uniform(-0.5, 0.5), 0)
        ev.set_problem(PlanningProblem(path, ObstaclePrediction.empty(), ego, 8.0))
        cand = np.stack([rng.uniform(-2.8, 2.8, 150), rng.uniform(0, 10, 150), rng.uniform(3, 5, 150)], -1)
        res = ev.evaluate(cand.astype(np.float32), traj=True)
        n = np.asarray(res.n_steps)
        traj = np.concatenate([np.asarray(res.traj[i, : n[i]], np.float64) for i in range(len(cand))])
        cx, cy = _footprints(traj, cfg.vehicle.length, cfg.vehicle.width)
        rects = shapely.polygons(np.stack([cx, cy], -1))
        margin = np.full(len(rects), -1.0)  # distance to the road edge of footprints inside the road
        within = shapely.within(rects, road)
        margin[within] = shapely.distance(rects[within], road.exterior)
        px = (cx[:, :, None] + (np.roll(cx, -1, 1) - cx)[:, :, None] * f).reshape(len(rects), -1)
        py = (cy[:, :, None] + (np.roll(cy, -1, 1) - cy)[:, :, None] * f).reshape(len(rects), -1)
        out = np.zeros(px.shape)  # how far each boundary point of each footprint is off the road
        off_pts = ~shapely.contains_xy(road, px, py)
        out[off_pts] = shapely.distance(road, shapely.points(px[off_pts], py[off_pts]))
        first = np.r_[0, np.cumsum(n)[:-1]]  # each candidate's first footprint
        inside = np.minimum.reduceat(margin, first) > tol
        outside = np.maximum.reduceat(out.max(1), first) > 0.5
        off = (np.asarray(res.reasons) & REJECT_OFF_ROAD) > 0
        assert not np.any(inside & off), f"inside by > {tol} m but rejected: {cand[inside & off]}"
        assert not np.any(outside & ~off), f"> 0.5 m outside but kept: {cand[outside & ~off]}"
        kept_in += int(inside.sum())
        rejected_out += int(outside.sum())
    assert kept_in >= 50 and rejected_out >= 50  # both populations are well represented


# --- the closed loop ------------------------------------------------------------------------------

@pytest.mark.skipif(not (DATA / "DEU_Lohmar-56_1_T-1.xml.gz").exists(), reason="bundled scenarios missing")
def test_closed_loop_stays_on_the_road():
    # FOP-1000 left the road here (cycle 87) before the evaluator knew the corridor.
    from warp_sp.sim.closed_loop import run_scenario
    from warp_sp.planners.registry import make_planner
    from warp_sp.scenes.scenario import build_scene

    sc = build_scene(DATA / "DEU_Lohmar-56_1_T-1.xml.gz")
    reasons = {}
    for check in (True, False):
        ev = BatchEvaluator(EvalConfig(check_road=check), cpu_threads=1)
        reasons[check] = run_scenario(sc, make_planner("fop", 1000, ev))["reason"]
    assert reasons[False] == "off_road"
    assert reasons[True] == "goal_reached"
