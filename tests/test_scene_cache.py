"""The scene cache: lossless / bounded round trips, the numpy checks against the CommonRoad and shapely
references, freshness of cache entries, chunks, and the closed loop without CommonRoad or shapely."""
from __future__ import annotations

import gzip
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from warp_sp.scenes import scenario as scenario_mod
from warp_sp.sim.closed_loop import run_scenario
from warp_sp.core.evaluator import BatchEvaluator
from warp_sp.sim.lockstep import TIMING_KEYS
from warp_sp.core.params import EvalConfig
from warp_sp.planners.sampling import make_fop
from warp_sp.scenes.scenario import EGO_LENGTH, EGO_WIDTH, build_scene, collides, is_goal_reached, min_obstacle_distance
from warp_sp.scenes.geometry import OFFROAD_TOL_M, rect_corners
from warp_sp.scenes.goal import GoalArrays
from warp_sp.scenes.scene_cache import (_QUANTA, CacheConfig, CacheError, SceneCache, build_cache, cache_scene,
                                        load_scene, pack_chunks, save_scene)
from warp_sp.planners.sparse import bev_scene_of

REPO = Path(__file__).resolve().parents[1]
BUNDLED = sorted((REPO / "data" / "scenarios").glob("*.xml.gz"))


@pytest.fixture(scope="module")
def scenes():
    return {p.name: build_scene(p) for p in BUNDLED}


@pytest.fixture(scope="module")
def exact(scenes):
    return {k: cache_scene(s, CacheConfig(precision="exact")) for k, s in scenes.items()}


def test_exact_round_trip_is_bit_identical(scenes, tmp_path):
    for name, sc in scenes.items():
        n = save_scene(sc, tmp_path / f"{sc.scenario_id}.npz", CacheConfig(precision="exact"))
        cs = load_scene(tmp_path / f"{sc.scenario_id}.npz")
        assert n == (tmp_path / f"{sc.scenario_id}.npz").stat().st_size
        for k in ("s", "x", "y", "theta", "kappa", "dkappa"):
            assert np.array_equal(getattr(cs.path, k), getattr(sc.path, k)), (name, k)
        assert cs.path.ds == sc.path.ds
        for k in ("center", "heading", "valid", "length", "width", "ids"):
            assert np.array_equal(getattr(cs.obstacles, k), getattr(sc.obstacles, k)), (name, k)
        assert np.array_equal(cs.initial_state.as_array(), sc.initial_state.as_array())
        assert cs.initial_pose == tuple(float(v) for v in sc.initial_pose)
        for k in ("scenario_id", "v_target", "n_steps", "t_start", "dt", "dt_source", "dt_header", "capped",
                  "s_route_end", "path_length_m", "route_lanelet_ids", "goal_lanelet_ids", "ego_duplicate_ids"):
            assert getattr(cs, k) == getattr(sc, k), (name, k)
        a, b = cs.bev_scene.to_arrays(), bev_scene_of(sc).to_arrays()
        assert a.keys() == b.keys()
        for k in a:
            assert np.array_equal(a[k], b[k]), (name, k)


def test_compact_round_trip_within_quantum(scenes, tmp_path):
    sizes = []
    for sc in list(scenes.values())[:6]:
        cs = cache_scene(sc, CacheConfig(precision="compact"))
        for k in ("x", "y", "theta", "kappa", "dkappa"):
            q = _QUANTA[f"path_{k}"][0]
            assert np.max(np.abs(getattr(cs.path, k) - getattr(sc.path, k))) <= 0.5 * q * (1 + 1e-6) + 1e-9, k
        ob, oc = sc.obstacles, cs.obstacles
        assert np.array_equal(ob.valid, oc.valid)
        v = ob.valid
        assert np.max(np.abs(oc.center[v] - ob.center[v]), initial=0) <= 0.5 * _QUANTA["obs_center"][0] + 1e-9
        assert np.max(np.abs(oc.heading[v] - ob.heading[v]), initial=0) <= 0.5 * _QUANTA["obs_heading"][0] + 1e-9
        assert not oc.center[~v].any() and not oc.heading[~v].any()
        assert np.array_equal(cs.initial_state.as_array(), sc.initial_state.as_array())  # kept exact
        n_c = save_scene(sc, tmp_path / "c.npz", CacheConfig(precision="compact"))
        n_e = save_scene(sc, tmp_path / "e.npz", CacheConfig(precision="exact"))
        sizes.append((n_c, n_e))
        # a compact entry reloads to the same arrays (the quantiser is idempotent)
        again = cache_scene(cs, CacheConfig(precision="compact"))
        assert np.array_equal(again.obstacles.center, oc.center) and np.array_equal(again.path.x, cs.path.x)
    assert sum(c for c, _ in sizes) < 0.4 * sum(e for _, e in sizes)


def test_collision_and_distance_agree_with_shapely(scenes, exact):
    rng = np.random.default_rng(1)
    hits = n = 0
    for name, sc in scenes.items():
        cs, ob = exact[name], sc.obstacles
        for _ in range(120):
            step = int(rng.integers(sc.t_start, sc.n_steps))
            idx = np.nonzero(ob.valid[step])[0]
            if len(idx) == 0:
                continue
            m = rng.choice(idx)
            x, y = ob.center[step, m] + rng.uniform(-6, 6, 2)
            th = float(rng.uniform(-math.pi, math.pi))
            a = collides(sc, x, y, th, step)
            assert a == cs.collides(x, y, th, step, EGO_LENGTH, EGO_WIDTH), (name, step, x, y, th)
            d_ref = min_obstacle_distance(sc, x, y, th, step)
            assert abs(d_ref - cs.min_obstacle_distance(x, y, th, step, EGO_LENGTH, EGO_WIDTH)) < 1e-9
            hits += a
            n += 1
    assert 0.2 * n < hits < 0.8 * n  # both outcomes well represented


def _goal_samples(sc, rng, k: int):
    """States around the goal: inside its shapes (or along the path), with velocity / orientation
    inside their intervals half of the time, at steps around the goal's time interval."""
    goal = sc.goal
    out = []
    for _ in range(k):
        st = goal.state_list[rng.integers(len(goal.state_list))]
        if st.has_value("position"):
            shp = st.position
            shapes = getattr(shp, "shapes", [shp])
            s = shapes[rng.integers(len(shapes))]
            c = np.asarray(getattr(s, "center", None) if hasattr(s, "radius") else np.asarray(s.vertices).mean(0))
            x, y = c + rng.normal(0, 3.0, 2)
        else:
            x, y = sc.path.xy[rng.integers(len(sc.path.s))] + rng.normal(0, 1.0, 2)
        if st.has_value("orientation") and rng.random() < 0.6:
            th = rng.uniform(st.orientation.start, st.orientation.end) + rng.choice([0, 2 * math.pi, -2 * math.pi])
        else:
            th = rng.uniform(-4, 4)
        v = rng.uniform(st.velocity.start, st.velocity.end) if (st.has_value("velocity") and rng.random() < 0.6) \
            else rng.uniform(0, 30)
        ts = st.time_step
        t_src = rng.uniform(ts.start - 5, ts.end + 5) if math.isfinite(ts.end) and ts.end - ts.start < 500 else \
            rng.uniform(ts.start, ts.start + 300)
        step = max(int(round(t_src * sc.dt_source / sc.dt)) + int(rng.integers(-1, 2)), 0)
        out.append((float(x), float(y), float(th), float(v), step))
    return out


def test_goal_check_agrees_with_commonroad(scenes, exact):
    rng = np.random.default_rng(2)
    n_pos = n = 0
    for name, sc in scenes.items():
        cs = exact[name]
        for x, y, th, v, step in _goal_samples(sc, rng, 150):
            ref = is_goal_reached(sc, x, y, th, v, step)
            assert cs.is_goal_reached(x, y, th, v, step) == ref, (name, x, y, th, v, step)
            n_pos += ref
            n += 1
    assert n_pos > 0.1 * n  # the samples do reach goals


def test_goal_arrays_on_every_shape_kind():
    """Circles, rectangles, polygons, shape groups, wrapped orientation intervals, non-integer time
    steps: GoalArrays.is_reached against GoalRegion.is_reached."""
    from commonroad.common.util import AngleInterval, Interval
    from commonroad.geometry.shape import Circle, Polygon, Rectangle, ShapeGroup
    from commonroad.planning.goal import GoalRegion
    from commonroad.scenario.state import CustomState

    rect = Rectangle(4.0, 2.0, center=np.array([10.0, 1.0]), orientation=0.3)
    circ = Circle(3.0, center=np.array([-5.0, 4.0]))
    poly = Polygon(np.array([[0.0, 0.0], [6.0, -1.0], [8.0, 5.0], [3.0, 2.0], [-1.0, 6.0]]))
    states = [
        CustomState(time_step=Interval(10, 40), position=ShapeGroup([rect, circ]), velocity=Interval(2.0, 9.0)),
        CustomState(time_step=Interval(0, 100), position=poly, orientation=AngleInterval(2.9, 3.6)),
        CustomState(time_step=Interval(50, 60), orientation=AngleInterval(-0.4, 0.4)),
        CustomState(time_step=Interval(5, 95), position=Rectangle(2.0, 6.0, center=np.array([3.0, -6.0]))),
    ]
    goal = GoalRegion(states)
    ga = GoalArrays.from_commonroad(goal)
    rng = np.random.default_rng(3)
    n_pos = 0
    for _ in range(3000):
        x, y = rng.uniform(-10, 15, 2)
        th = float(rng.uniform(-2 * math.pi, 2 * math.pi))
        v = float(rng.uniform(0, 12))
        ts = float(rng.uniform(0, 110)) if rng.random() < 0.5 else int(rng.integers(0, 110))
        ref = bool(goal.is_reached(CustomState(position=np.array([x, y]), orientation=th, velocity=v, time_step=ts)))
        assert ga.is_reached(x, y, th, v, ts) == ref, (x, y, th, v, ts)
        n_pos += ref
    assert n_pos > 60  # 116 with this seed: every goal state is hit


def _lanelet_union(sc):
    import shapely
    from shapely.ops import unary_union

    return unary_union([shapely.Polygon(np.vstack([ll.left_vertices, ll.right_vertices[::-1]])).buffer(0)
                        for ll in sc.scenario.lanelet_network.lanelets])


def test_off_road_agrees_with_shapely_reference(scenes, exact):
    import shapely

    rng = np.random.default_rng(4)
    counts = {True: 0, False: 0}
    engineer = getattr(scenario_mod, "off_road", None)
    for name in list(scenes)[::2]:
        sc, cs = scenes[name], exact[name]
        union_tol = _lanelet_union(sc).buffer(OFFROAD_TOL_M)
        p = sc.path
        for _ in range(80):
            i = int(rng.integers(0, len(p.s)))
            if p.s[i] > sc.s_route_end:
                continue
            d = rng.uniform(-6, 6)
            th = p.theta[i] + rng.uniform(-0.6, 0.6)
            x, y = p.x[i] - math.sin(p.theta[i]) * d, p.y[i] + math.cos(p.theta[i]) * d
            # off road: a part of the footprint farther than OFFROAD_TOL_M from every lanelet
            area = shapely.Polygon(rect_corners(x, y, th, EGO_LENGTH, EGO_WIDTH)).difference(union_tol).area
            if 1e-12 < area < 1e-4:
                continue  # excursions below a square centimetre: either answer is right
            ref = area >= 1e-4
            got = cs.off_road(x, y, th, EGO_LENGTH, EGO_WIDTH)
            assert got == ref, (name, x, y, th, area)
            if engineer is not None and (area == 0.0 or area >= 1e-2):
                # warp_sp.scenes.scenario.off_road closes the lanelet union morphologically by 1 cm, so it
                # may differ from this reference on excursions of a few square centimetres
                assert bool(engineer(sc, x, y, th, EGO_LENGTH, EGO_WIDTH)) == ref, (name, x, y, th, area)
            counts[ref] += 1
    assert counts[True] > 30 and counts[False] > 30


def _same_record(a: dict, b: dict) -> None:
    skip = set(TIMING_KEYS) | {"timing", "lockstep", "error", "min_obstacle_distance"}
    for k in a:
        if k not in skip:
            assert a[k] == b.get(k), k
    # numpy rectangle distance vs shapely's: equal to rounding
    assert (a["min_obstacle_distance"] is None) == (b["min_obstacle_distance"] is None)
    if a["min_obstacle_distance"] is not None:
        assert abs(a["min_obstacle_distance"] - b["min_obstacle_distance"]) < 1e-9


def test_closed_loop_on_cached_scene_equals_built_scene(scenes, exact):
    ev = BatchEvaluator(EvalConfig(), device="cpu", cpu_threads=2)
    pl = make_fop(125, ev)
    # the built scene checks off-road only where warp_sp.scenes.scenario has that check
    kw = dict(max_cycles=50, check_off_road=hasattr(scenario_mod, "off_road"))
    for name in ("DEU_Lohmar-56_1_T-1.xml.gz", "USA_US101-26_2_T-1.xml.gz", "CHN_SIND-863_1579_T-1654.xml.gz"):
        _same_record(run_scenario(scenes[name], pl, **kw), run_scenario(exact[name], pl, **kw))


def test_cache_folder_freshness_and_errors(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    files = []
    for p in BUNDLED[:2]:
        (src / p.name).write_bytes(p.read_bytes())
        files.append(str(src / p.name))
    cache = tmp_path / "cache"
    r1 = build_cache(files, cache, progress=False)
    assert (r1["n_built"], r1["n_ok"]) == (2, 2)
    assert build_cache(files, cache, progress=False)["n_built"] == 0  # unchanged: kept
    # same scenario, other bytes (recompressed): rebuilt
    raw = gzip.decompress(Path(files[0]).read_bytes())
    Path(files[0]).write_bytes(gzip.compress(raw, compresslevel=1))
    assert build_cache(files, cache, progress=False)["n_built"] == 1
    # an unreadable file is an index entry with its reason, not a crash
    (src / "Broken_1_T-1.xml.gz").write_bytes(b"not a scenario")
    r = build_cache(files + [str(src / "Broken_1_T-1.xml.gz")], cache, progress=False)
    assert r["n_skipped"] == 1
    c = SceneCache(cache)
    assert len(c) == 3
    from warp_sp.scenes.scenario import ScenarioError
    with pytest.raises(ScenarioError):
        c.load("Broken_1_T-1")
    sid = Path(files[1]).name[: -len(".xml.gz")]
    assert c.load(sid).scenario_id == sid
    with pytest.raises(CacheError, match="other scene code"):
        load_scene(cache / f"{sid}.npz", code="0123456789abcdef")
    with pytest.raises(CacheError, match="other scene code"):
        SceneCache(cache, code="0123456789abcdef")
    (tmp_path / "bad.npz").write_bytes(b"garbage")
    with pytest.raises(CacheError, match="bad.npz"):
        load_scene(tmp_path / "bad.npz")
    # chunks: every ok entry in exactly one chunk, each chunk within its limit unless it holds one entry
    sizes = [e["bytes"] for e in c.entries.values() if e["status"] == "ok"]
    chunks = pack_chunks(cache, tmp_path / "chunks", chunk_mib=max(sizes) * 1.01 / 2 ** 20)
    assert len(chunks) == 2
    seen = []
    for folder, n, b in chunks:
        sub = SceneCache(folder)
        assert b <= max(sizes) * 1.01
        seen += [s for s, e in sub.entries.items() if e["status"] == "ok"]
        for s, e in sub.entries.items():
            if e["status"] == "ok":
                assert sub.load(s).scenario_id == s
    assert sorted(seen) == sorted(s for s, e in c.entries.items() if e["status"] == "ok")
    # chunks without the BEV map arrays: smaller, the closed loop's data intact, the BEV refused
    slim = pack_chunks(cache, tmp_path / "slim", chunk_mib=100, drop_bev=True)
    assert len(slim) == 1 and slim[0][2] < sum(sizes)
    sub = SceneCache(slim[0][0])
    full = c.load(sid)
    cs = sub.load(sid)
    assert np.array_equal(cs.obstacles.center, full.obstacles.center) and np.array_equal(cs.path.x, full.path.x)
    with pytest.raises(CacheError, match="without its BEV"):
        cs.bev_scene


def test_closed_loop_from_cache_imports_neither_commonroad_nor_shapely(tmp_path, scenes):
    sc = scenes["USA_US101-21_2_T-1.xml.gz"]
    save_scene(sc, tmp_path / "c" / f"{sc.scenario_id}.npz", CacheConfig(precision="compact"))
    code = f"""
import sys, importlib.abc, json
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.split('.')[0] in ('commonroad', 'commonroad_route_planner', 'shapely'):
            raise ImportError('blocked: ' + name)
sys.meta_path.insert(0, Block())
from warp_sp.scenes.scene_cache import load_scene
from warp_sp.core.evaluator import BatchEvaluator
from warp_sp.core.params import EvalConfig
from warp_sp.planners.registry import make_planner
from warp_sp.sim.lockstep import Lockstep, SceneItem
cs = load_scene({str(tmp_path / 'c' / (sc.scenario_id + '.npz'))!r})
pl = make_planner('fop', 125, BatchEvaluator(EvalConfig(), device='cpu', cpu_threads=1))
recs = []
Lockstep(pl, 2, max_cycles=30, progress=False).run([SceneItem(cs.scenario_id, lambda: cs)], lambda r, s: recs.append(r))
cs.bev_scene.save({str(tmp_path / 'bev.npz')!r})
print(json.dumps({{'n_cycles': recs[0]['n_cycles'], 'reason': recs[0]['reason'],
                  'mods': sorted(m for m in sys.modules if m.split('.')[0] in ('commonroad', 'shapely'))}}))
"""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=REPO, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["mods"] == [] and res["n_cycles"] > 0
    assert (tmp_path / "bev.npz").is_file()


class _OtherBestPlan:  # a changed result container (its source differs from warp_sp.core.containers')
    extra = 1


class _OtherReferencePath:  # a changed scene container
    extra = 2


def test_code_key_follows_the_scene_containers_only(monkeypatch):
    """The cache key changes with a container a scene is made of (ReferencePath) and not with the
    evaluator's result containers (BestPlan), so evaluator work keeps the built caches."""
    from warp_sp.core import containers
    from warp_sp.scenes.scene_cache import code_key
    k0 = code_key()
    monkeypatch.setattr(containers, "BestPlan", _OtherBestPlan)
    assert code_key() == k0
    monkeypatch.setattr(containers, "ReferencePath", _OtherReferencePath)
    assert code_key() != k0
