"""Tests of the BEV rasteriser (warp_sp.scenes.bev)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from warp_sp.scenes.bev import BevConfig, BevRenderer, BevScene, box_corners, ego_pose_stack, load_commonroad

CFG = BevConfig()
RES = CFG.res  # 0.390625 m/px
C = CFG.center_px  # 128
from warp_sp.scenes.splits import SHARED_SCENARIOS as SCEN_DIR


def straight_scene(boxes_per_step, heading=0.0):
    """One 400 m x 3.5 m straight lanelet through (0, 0) along ``heading`` (its centre line is the
    reference path), one obstacle box per step (boxes_per_step: (S, 5) world
    [x, y, heading, length, width], NaN row = absent)."""
    b = np.asarray(boxes_per_step, dtype=np.float64).reshape(-1, 5)
    c, s = math.cos(heading), math.sin(heading)
    L, W = 200.0, 1.75
    local = np.array([[-L, W], [L, W], [L, -W], [-L, -W]])
    poly = np.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1]], 1)
    ref = np.array([[-L * c, -L * s], [L * c, L * s]])
    valid = np.isfinite(b).all(1)
    return BevScene([poly], [], ref, np.where(valid[:, None], b, 0.0)[:, None, :], valid[:, None])


def pose_ahead(pose, fwd, left=0.0):
    x, y, th = pose
    return (x + fwd * math.cos(th) - left * math.sin(th), y + fwd * math.sin(th) + left * math.cos(th))


def centroid(img, value):
    rr, cc = np.nonzero(img == value)
    assert len(rr) > 0, f"no pixels with value {value}"
    return rr.mean(), cc.mean()


# --------------------------------------------------------------------------------------------
def test_config_validation():
    assert math.isclose(CFG.res, 0.390625) and CFG.center_px == 128 and CFG.shape == (3, 256, 256)
    assert (CFG.v_offroad, CFG.v_lanelet, CFG.v_route, CFG.v_refpath, CFG.v_ego, CFG.v_obstacle) == (0, 51, 102, 153, 204, 255)
    for bad in (dict(size_px=0), dict(extent_m=-1.0), dict(n_frames=0), dict(v_route=300), dict(ego_width=0.0),
                dict(extent_m=float("nan")), dict(refpath_px=0)):
        with pytest.raises(ValueError):
            BevConfig(**bad)


def test_box_corners():
    c = box_corners(np.array([1.0, 2.0, math.pi / 2, 4.0, 2.0]))
    np.testing.assert_allclose(c.mean(0), [1.0, 2.0], atol=1e-12)
    # heading +90 deg: the length runs along y
    np.testing.assert_allclose(np.ptp(c, axis=0), [2.0, 4.0], atol=1e-12)


@pytest.mark.parametrize("heading_deg", [0.0, 90.0, 37.0, -140.0])
def test_obstacle_straight_ahead(heading_deg):
    th = math.radians(heading_deg)
    ego = (12.0 * math.cos(th), 12.0 * math.sin(th), th)  # on the lanelet's centre line
    ox, oy = pose_ahead(ego, 20.0)
    S = 5
    scene = straight_scene([[ox, oy, th, 4.0, 2.0]] * S, heading=th)
    r = BevRenderer(scene)
    img = r.render(3, np.array([ego] * 3))
    assert img.shape == (3, 256, 256) and img.dtype == np.uint8
    for k in range(3):
        row, col = centroid(img[k], CFG.v_obstacle)
        assert abs(row - (C - 20.0 / RES)) < 0.75, (k, row)  # 76.8
        assert abs(col - C) < 0.75, (k, col)
        # obstacle extent: 4 m tall (along the heading = up), 2 m wide
        rr, cc = np.nonzero(img[k] == CFG.v_obstacle)
        assert abs(np.ptp(rr) + 1 - 4.0 / RES) <= 1.5 and abs(np.ptp(cc) + 1 - 2.0 / RES) <= 1.5
        # ego footprint centred on the image centre, pointing up (taller than wide)
        er, ec = centroid(img[k], CFG.v_ego)
        assert abs(er - C) < 0.75 and abs(ec - C) < 0.75
        rr, cc = np.nonzero(img[k] == CFG.v_ego)
        assert np.ptp(rr) > np.ptp(cc)
        # the lanelet runs along the heading, i.e. vertically through the centre column
        assert img[k, 10, 128] >= CFG.v_lanelet and img[k, 245, 128] >= CFG.v_lanelet
        assert img[k, 128, 10] == CFG.v_offroad and img[k, 128, 245] == CFG.v_offroad
        # reference path: a thin vertical line at the centre column
        assert img[k, 20, 127:130].max() == CFG.v_refpath
        assert 1 <= (img[k, 20] == CFG.v_refpath).sum() <= 3


def test_left_is_image_left_and_right_is_image_right():
    th = math.radians(37.0)
    ego = (0.0, 0.0, th)
    lx, ly = pose_ahead(ego, 0.0, left=10.0)
    scene = straight_scene([[lx, ly, th, 4.0, 2.0]] * 3, heading=th)
    img = BevRenderer(scene).render(0, np.array([ego] * 3))
    row, col = centroid(img[2], CFG.v_obstacle)
    assert col < C and abs(col - (C - 10.0 / RES)) < 0.75 and abs(row - C) < 0.75
    rx, ry = pose_ahead(ego, -15.0, left=-8.0)  # behind-right
    scene = straight_scene([[rx, ry, th, 4.0, 2.0]] * 3, heading=th)
    img = BevRenderer(scene).render(0, np.array([ego] * 3))
    row, col = centroid(img[2], CFG.v_obstacle)
    assert abs(col - (C + 8.0 / RES)) < 0.75 and abs(row - (C + 15.0 / RES)) < 0.75


def test_out_of_window_is_clipped():
    ego = (0.0, 0.0, 0.0)
    # 1 km away: nothing drawn, no error
    scene = straight_scene([[1000.0, 3.0, 0.3, 4.0, 2.0]] * 3)
    img = BevRenderer(scene).render(1, np.array([ego] * 3))
    assert not (img == CFG.v_obstacle).any()
    # huge coordinates (beyond int32 fixed point if not culled)
    scene = straight_scene([[3e8, -2e8, 0.3, 4.0, 2.0]] * 3)
    img = BevRenderer(scene).render(1, np.array([ego] * 3))
    assert not (img == CFG.v_obstacle).any()
    # straddling the top edge (window half-size 50 m): a 10 m long box centred 50 m ahead
    scene = straight_scene([[50.0, 0.0, 0.0, 10.0, 2.0]] * 3)
    img = BevRenderer(scene).render(1, np.array([ego] * 3))
    rr, cc = np.nonzero(img[2] == CFG.v_obstacle)
    assert len(rr) > 0 and rr.min() == 0
    full = (10.0 / RES) * (2.0 / RES)
    assert 0.3 * full < len(rr) < 0.7 * full  # about half of it is visible
    # straddling the left edge
    scene = straight_scene([[0.0, 50.0, 0.0, 4.0, 6.0]] * 3)
    img = BevRenderer(scene).render(1, np.array([ego] * 3))
    rr, cc = np.nonzero(img[2] == CFG.v_obstacle)
    assert len(rr) > 0 and cc.min() == 0 and cc.max() < 10


def test_frame_history_and_clamping():
    ego = (0.0, 0.0, 0.0)
    S = 10
    x0 = -10.0  # obstacle at x0 + 5 t metres ahead of the (fixed) ego
    boxes = [[x0 + 5.0 * t, 0.0, 0.0, 4.0, 2.0] for t in range(S)]
    r = BevRenderer(straight_scene(boxes))
    img = r.render(5, np.array([ego] * 3))
    rows = [centroid(img[k], CFG.v_obstacle)[0] for k in range(3)]
    for k, t in enumerate((3, 4, 5)):
        assert abs(rows[k] - (C - (x0 + 5.0 * t) / RES)) < 0.75, (k, rows)
    # step 0 and 1: steps < 0 repeat step 0
    img = r.render(0, np.array([ego] * 3))
    rows = [centroid(img[k], CFG.v_obstacle)[0] for k in range(3)]
    np.testing.assert_allclose(rows, C - x0 / RES, atol=0.75)
    assert (img[0] == img[1]).all() and (img[1] == img[2]).all()
    img = r.render(1, np.array([ego] * 3))
    rows = [centroid(img[k], CFG.v_obstacle)[0] for k in range(3)]
    np.testing.assert_allclose(rows, [C - x0 / RES, C - x0 / RES, C - (x0 + 5) / RES], atol=0.75)
    # beyond the last step the obstacle is absent
    img = r.render(S, np.array([ego] * 3))
    assert (img[2] != CFG.v_obstacle).all() and (img[1] == CFG.v_obstacle).any()
    # absent (invalid) steps draw nothing
    boxes[4] = [np.nan] * 5
    img = BevRenderer(straight_scene(boxes)).render(5, np.array([ego] * 3))
    assert (img[0] == CFG.v_obstacle).any() and not (img[1] == CFG.v_obstacle).any()


def test_ego_history_in_current_frame():
    """Past ego poses are drawn in the current ego frame: the ego moving 3 m/step forward shows
    at 6 m and 3 m behind the centre in channels 0 and 1."""
    hist = np.array([[0.0, 0.0, 0.5], [3.0 * math.cos(0.5), 3.0 * math.sin(0.5), 0.5],
                     [6.0 * math.cos(0.5), 6.0 * math.sin(0.5), 0.5]])
    r = BevRenderer(straight_scene([[500.0, 0.0, 0.0, 1.0, 1.0]] * 3, heading=0.5))
    img = r.render(2, ego_pose_stack(hist, 2))
    for k, back in enumerate((6.0, 3.0, 0.0)):
        row, col = centroid(img[k], CFG.v_ego)
        assert abs(row - (C + back / RES)) < 0.75 and abs(col - C) < 0.75
    # the map layers are identical in all channels (ignoring moving objects)
    m = [np.where(img[k] >= CFG.v_ego, -1, img[k].astype(int)) for k in range(3)]
    both = (m[0] >= 0) & (m[2] >= 0)
    assert (m[0][both] == m[2][both]).all()


def test_ego_pose_stack():
    h = np.arange(12, dtype=float).reshape(4, 3)
    np.testing.assert_array_equal(ego_pose_stack(h[:1], 0), h[[0, 0, 0]])
    np.testing.assert_array_equal(ego_pose_stack(h, 1), h[[0, 0, 1]])
    np.testing.assert_array_equal(ego_pose_stack(h), h[[1, 2, 3]])
    with pytest.raises(ValueError):
        ego_pose_stack(h, 4)


def test_layer_order_route_over_lanelet():
    poly = np.array([[-30.0, -2.0], [30.0, -2.0], [30.0, 2.0], [-30.0, 2.0]])
    route = np.array([[-30.0, -2.0], [0.0, -2.0], [0.0, 2.0], [-30.0, 2.0]])  # the rear half (x < 0)
    scene = BevScene([poly], [route], np.zeros((0, 2)), np.zeros((1, 0, 5)), np.zeros((1, 0), bool))
    img = BevRenderer(scene).render(0, np.zeros((3, 3)))
    assert img[2, 128 - 20, 128] == CFG.v_lanelet  # 7.8 m ahead: lanelet only
    assert img[2, 128 + 40, 128] == CFG.v_route  # 15.6 m behind: route
    assert img[2, 128 + 40, 100] == CFG.v_offroad  # 10.9 m to the right: off-road


def test_origin_precision_utm():
    """Scenes far from the world origin (UTM, ~5e6 m) keep sub-pixel accuracy."""
    o = np.array([686443.0, 5334962.0])
    ego = (o[0] + 3.3, o[1] - 2.1, 0.7)
    ox, oy = pose_ahead(ego, 20.0)
    pred_boxes = np.array([[ox, oy, 0.7, 4.0, 2.0]] * 3)
    from warp_sp.core.containers import ObstaclePrediction
    pred = ObstaclePrediction(pred_boxes[:, None, :2], pred_boxes[:, None, 2], np.ones((3, 1), bool),
                              np.array([4.0]), np.array([2.0]))
    poly = np.array([[-50, -2], [50, -2], [50, 2], [-50, 2]], float) + o
    scene = BevScene.from_prediction([poly], [], np.zeros((0, 2)), pred, origin=o)
    img = BevRenderer(scene).render(2, np.array([ego] * 3))
    row, col = centroid(img[2], CFG.v_obstacle)
    assert abs(row - (C - 20.0 / RES)) < 0.75 and abs(col - C) < 0.75
    # without the origin the same data, stored as float32 world coordinates, is ~0.5 m coarse
    assert np.abs(np.float32(o[1] + 0.3) - (o[1] + 0.3)) > 0.05


def test_round_trip_arrays(tmp_path):
    S = 6
    boxes = [[20.0 + 5.0 * t, 1.0, 0.2, 4.0, 2.0] if t != 2 else [np.nan] * 5 for t in range(S)]
    scene = straight_scene(boxes, heading=0.3)
    scene.route_polys = [scene.lanelet_polys[0][:3] + 1.0]
    scene.origin = np.array([10.0, -5.0])
    path = tmp_path / "scene.npz"
    np.savez_compressed(path, **scene.to_arrays())
    with np.load(path) as d:
        back = BevScene.from_arrays(d)
    assert back.n_steps == S and back.n_obstacles == 1 and len(back.route_polys) == 1
    np.testing.assert_array_equal(back.origin, scene.origin)
    r0, r1 = BevRenderer(scene), BevRenderer(back)
    for t in range(S + 2):
        pose = np.array([[1.0 * t, 0.5, 0.3 + 0.01 * k] for k in range(3)])
        np.testing.assert_array_equal(r0.render(t, pose), r1.render(t, pose))
    # prefixed arrays for a shared .npz
    d = scene.to_arrays(prefix="bev_")
    assert all(k.startswith("bev_") for k in d)
    back2 = BevScene.from_arrays(d, prefix="bev_")
    np.testing.assert_array_equal(BevRenderer(back2).render(3, pose), r0.render(3, pose))
    # render_batch == render
    batch = r0.render_batch([1, 4], np.stack([pose, pose]))
    np.testing.assert_array_equal(batch[1], r0.render(4, pose))


def test_chunked_map_matches_full():
    """A map too big for max_map_px is rasterised in ego-centred chunks; same images."""
    scene = straight_scene([[20.0, 0.0, 0.0, 4.0, 2.0]] * 3, heading=0.2)
    full = BevRenderer(scene)
    small = BevRenderer(scene, BevConfig(max_map_px=600 * 600))
    assert not full.chunked and small.chunked
    for x in (-150.0, -20.0, 0.0, 95.0, 160.0):
        pose = np.array([[x * math.cos(0.2), x * math.sin(0.2), 0.2 + 0.3 * k] for k in range(3)])
        np.testing.assert_array_equal(full.render(1, pose), small.render(1, pose))


def test_validation_errors():
    with pytest.raises(ValueError):
        BevScene([np.zeros((3, 3))], [], np.zeros((0, 2)), np.zeros((1, 0, 5)), np.zeros((1, 0), bool))
    with pytest.raises(ValueError):
        BevScene([], [], np.zeros((0, 2)), np.zeros((2, 1, 5)), np.zeros((3, 1), bool))
    with pytest.raises(ValueError):
        BevScene([], [], np.zeros((0, 2)), np.full((1, 1, 5), np.nan), np.ones((1, 1), bool))
    r = BevRenderer(BevScene([], [], np.zeros((0, 2)), np.zeros((1, 0, 5)), np.zeros((1, 0), bool)))
    with pytest.raises(ValueError):
        r.render(0, np.zeros((2, 3)))
    img = r.render(0, np.zeros((3, 3)))  # no map at all: off-road + ego
    assert set(np.unique(img)) == {CFG.v_offroad, CFG.v_ego}


# --------------------------------------------------------------------------------------------
def _real_scenario_file():
    f = SCEN_DIR / "DEU_Flensburg-1_1_T-1.xml.gz"
    if f.exists():
        return f
    fs = sorted(SCEN_DIR.glob("*.xml*"))
    if not fs:
        pytest.skip("no scenario collection ($WARP_SP_SCENARIOS or ../shared/scenarios beside the checkout)")
    return fs[0]


def test_from_commonroad_real_scenario(tmp_path):
    sc, pps = load_commonroad(_real_scenario_file())
    pp = next(iter(pps.planning_problem_dict.values()))
    s0 = pp.initial_state
    ids = sc.lanelet_network.find_lanelet_by_position([np.asarray(s0.position)])[0]
    assert ids, "initial position not on a lanelet"
    lan = sc.lanelet_network.find_lanelet_by_id(ids[0])
    n_steps = 60
    scene = BevScene.from_commonroad(sc, ids, lan.center_vertices, n_steps=n_steps)
    assert scene.n_steps == n_steps and scene.n_obstacles == len(sc.dynamic_obstacles) + len(sc.static_obstacles)
    assert len(scene.lanelet_polys) == len(sc.lanelet_network.lanelets) and len(scene.route_polys) == len(ids)
    assert scene.obstacle_boxes.dtype == np.float32 and scene.obstacle_valid.any()
    # stored boxes match the commonroad states (world = stored + origin)
    ob = sc.dynamic_obstacles[0]
    st = ob.state_at_time(ob.initial_state.time_step)
    m, t = 0, ob.initial_state.time_step
    assert scene.obstacle_valid[t, m]
    np.testing.assert_allclose(scene.obstacle_boxes[t, m, :2] + scene.origin, st.position, atol=1e-3)
    np.testing.assert_allclose(scene.obstacle_boxes[t, m, 3:], [ob.obstacle_shape.length, ob.obstacle_shape.width], atol=1e-4)

    r = BevRenderer(scene)
    pose = np.array([s0.position[0], s0.position[1], s0.orientation])
    img = r.render(0, np.repeat(pose[None], 3, 0))
    win = img[2, 128 - 15:128 + 16, 128 - 15:128 + 16]  # +-5.9 m around the ego
    assert (win >= CFG.v_lanelet).mean() > 0.5, "little road around the ego's start"
    assert (img[2] == CFG.v_route).any() and (img[2] == CFG.v_refpath).any() and (img[2] == CFG.v_ego).any()
    # the road ahead of the ego (its lane's centre line, 10 m ahead) is drawn
    assert img[2, 128 - 26, 124:133].max() >= CFG.v_lanelet
    # every obstacle of step 0 within 40 m is drawn at its position
    for m in np.nonzero(scene.obstacle_valid[0])[0]:
        xy = scene.obstacle_boxes[0, m, :2].astype(np.float64) + scene.origin
        if np.hypot(*(xy - pose[:2])) < 40.0:
            col, row = np.rint(r.world_to_pixel(xy, pose)).astype(int)
            assert img[0, row, col] == CFG.v_obstacle
    # the compressed .npz stays small
    path = tmp_path / "scene.npz"
    scene.save(path)
    assert path.stat().st_size < 200_000
    np.testing.assert_array_equal(BevRenderer(BevScene.load(path)).render(5, np.repeat(pose[None], 3, 0)),
                                  r.render(5, np.repeat(pose[None], 3, 0)))


def test_from_commonroad_synthetic_shapes():
    """Static obstacles at every step; circle / polygon / offset rectangle -> oriented boxes;
    dynamic obstacles from their initial state plus trajectory."""
    from commonroad.geometry.shape import Circle, Polygon, Rectangle
    from commonroad.prediction.prediction import TrajectoryPrediction
    from commonroad.scenario.lanelet import Lanelet
    from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType, StaticObstacle
    from commonroad.scenario.scenario import Scenario
    from commonroad.scenario.state import InitialState, KSState
    from commonroad.scenario.trajectory import Trajectory

    sc = Scenario(0.1)
    xs = np.linspace(-100.0, 100.0, 21)
    sc.lanelet_network.add_lanelet(Lanelet(np.c_[xs, np.full(21, 1.75)], np.c_[xs, np.zeros(21)],
                                           np.c_[xs, np.full(21, -1.75)], 1))
    sc.add_objects(StaticObstacle(10, ObstacleType.PARKED_VEHICLE, Circle(1.0),
                                  InitialState(position=np.array([5.0, 3.0]), orientation=0.0, time_step=0)))
    sc.add_objects(StaticObstacle(11, ObstacleType.PARKED_VEHICLE,
                                  Polygon(np.array([[-2.0, -1.0], [2.0, -1.0], [2.0, 1.0], [-2.0, 1.0]])),
                                  InitialState(position=np.array([-10.0, 0.0]), orientation=math.pi / 2, time_step=0)))
    states = [KSState(time_step=t, position=np.array([1.0 * t, -1.0]), orientation=0.1, velocity=10.0,
                      steering_angle=0.0) for t in range(3, 8)]
    shape = Rectangle(4.0, 2.0, center=np.array([1.0, 0.0]), orientation=0.0)
    sc.add_objects(DynamicObstacle(12, ObstacleType.CAR, shape,
                                   InitialState(position=np.array([2.0, -1.0]), orientation=0.1, velocity=10.0, time_step=2),
                                   TrajectoryPrediction(Trajectory(3, states), shape)))
    scene = BevScene.from_commonroad(sc, [1], np.c_[xs, np.zeros(21)], n_steps=6)
    assert scene.n_steps == 6 and scene.n_obstacles == 3
    o = scene.origin
    m_dyn, m_circ, m_poly = 0, 1, 2  # dynamic obstacles first, then static ones
    np.testing.assert_array_equal(scene.obstacle_valid[:, m_dyn], [0, 0, 1, 1, 1, 1])  # steps >= 6 dropped
    assert scene.obstacle_valid[:, 1:].all()
    b = scene.obstacle_boxes.astype(np.float64)
    # rectangle with a 1 m shape offset along the heading 0.1
    np.testing.assert_allclose(b[4, m_dyn, :2] + o, [4.0 + math.cos(0.1), -1.0 + math.sin(0.1)], atol=1e-4)
    np.testing.assert_allclose(b[4, m_dyn, 2:], [0.1, 4.0, 2.0], atol=1e-5)
    np.testing.assert_allclose(b[2, m_dyn, :2] + o, [2.0 + math.cos(0.1), -1.0 + math.sin(0.1)], atol=1e-4)
    # circle of radius 1 -> 2 x 2 square at its centre
    np.testing.assert_allclose(b[5, m_circ, :2] + o, [5.0, 3.0], atol=1e-4)
    np.testing.assert_allclose(b[5, m_circ, 3:], [2.0, 2.0], atol=1e-4)
    # 4 x 2 polygon rotated by 90 deg: its corners are reproduced (any equivalent box)
    got = box_corners(b[0, m_poly]) + o
    want = np.array([[-9.0, -2.0], [-9.0, 2.0], [-11.0, 2.0], [-11.0, -2.0]])
    d = np.linalg.norm(got[:, None] - want[None], axis=-1).min(1)
    assert d.max() < 1e-3
    img = BevRenderer(scene).render(5, np.array([[-30.0, 0.0, 0.0]] * 3))
    row, col = centroid(img[2, 60:100], CFG.v_obstacle)  # the polygon obstacle, 20 m ahead (others: >= 35 m)
    assert abs(row + 60 - (C - 20.0 / RES)) < 0.75 and abs(col - C) < 0.75
    rr, cc = np.nonzero(img[2, 60:100] == CFG.v_obstacle)  # 2 m along the ego's heading, 4 m across
    assert abs(np.ptp(rr) + 1 - 2.0 / RES) <= 1.5 and abs(np.ptp(cc) + 1 - 4.0 / RES) <= 1.5


def test_from_commonroad_with_prediction():
    """The planner's ObstaclePrediction can replace the scenario's obstacles (same map)."""
    sc, pps = load_commonroad(_real_scenario_file())
    pp = next(iter(pps.planning_problem_dict.values()))
    s0 = pp.initial_state
    ids = sc.lanelet_network.find_lanelet_by_position([np.asarray(s0.position)])[0]
    lan = sc.lanelet_network.find_lanelet_by_id(ids[0])
    from warp_sp.core.containers import ObstaclePrediction
    ox, oy = pose_ahead((s0.position[0], s0.position[1], s0.orientation), 20.0)
    pred = ObstaclePrediction.static(np.array([[ox, oy, s0.orientation, 4.0, 2.0]]), 7)
    scene = BevScene.from_commonroad(sc, ids, lan.center_vertices, prediction=pred)
    ref = BevScene.from_commonroad(sc, ids, lan.center_vertices, n_steps=7)
    assert scene.n_steps == 7 and scene.n_obstacles == 1
    np.testing.assert_array_equal(scene.origin, ref.origin)
    assert len(scene.lanelet_polys) == len(ref.lanelet_polys)
    np.testing.assert_allclose(scene.obstacle_boxes[3, 0, :2] + scene.origin, [ox, oy], atol=1e-3)
    pose = np.array([s0.position[0], s0.position[1], s0.orientation])
    img = BevRenderer(scene).render(6, np.repeat(pose[None], 3, 0))
    row, col = centroid(img[2], CFG.v_obstacle)
    assert abs(row - (C - 20.0 / RES)) < 0.75 and abs(col - C) < 0.75


# --------------------------------------------------------------------------------------------
def test_bev_config_dict_roundtrip_versions_and_contract_fields():
    from warp_sp.scenes.bev import BEV_CONFIG_VERSION
    c = BevConfig(size_px=64, extent_m=80.0, v_route=90)
    d = c.to_dict()
    assert d["version"] == BEV_CONFIG_VERSION and d["size_px"] == 64 and d["v_route"] == 90
    assert BevConfig.from_dict(d) == c
    import json
    assert BevConfig.from_dict(json.loads(json.dumps(d))) == c  # JSON-able (dataset manifests)
    # an older dict without the later fields (and without a version) reads with defaults
    assert BevConfig.from_dict({"size_px": 128}) == BevConfig(size_px=128)
    with pytest.raises(ValueError, match="unknown fields"):
        BevConfig.from_dict({**d, "colour": 3})
    with pytest.raises(ValueError, match="version"):
        BevConfig.from_dict({**d, "version": BEV_CONFIG_VERSION + 1})
    with pytest.raises(ValueError):
        BevConfig.from_dict({"size_px": 4})  # still validated
    # the memory cap does not change the image: not part of the contract
    assert "max_map_px" not in c.image_fields()
    assert BevConfig(max_map_px=600 * 600).image_fields() == CFG.image_fields()
    assert BevConfig(v_route=90).image_fields() != CFG.image_fields()
    assert c.describe() == "64 px, 80 m, 3 frames, v_route=90"


def test_renderer_leaves_opencv_threads_alone():
    """Building or using a renderer must not change OpenCV's process-wide thread count: that call,
    made in forked DataLoader workers, deadlocked them (OpenCV's pool inherited mid-state)."""
    import cv2
    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(2)
        r = BevRenderer(straight_scene([[10.0, 0.0, 0.0, 4.0, 2.0]]), CFG)
        r.render(0, np.zeros((3, 3)))
        assert cv2.getNumThreads() == 2
    finally:
        cv2.setNumThreads(before)
    import inspect
    assert "single_thread" not in inspect.signature(BevRenderer).parameters
