"""Shared test helpers (no pytest import: the CUDA checks also run without pytest)."""
import math

import numpy as np

from warp_sp.core.containers import EgoState, ObstaclePrediction, PlanningProblem
from warp_sp.core.refpath import frenet_to_cartesian_xy, interpolate, reference_path_from_polyline


def random_problem(rng, n_obs=6, steps=80, t0=0):
    # a curvy road from a noisy polyline, smoothed by the library
    u = np.linspace(0, 1, 30)
    xy = np.stack([300 * u, 25 * np.sin(3 * u) + rng.normal(0, 0.05, u.size)], -1)
    path = reference_path_from_polyline(xy)
    s0 = rng.uniform(10, 40)
    ego = EgoState(s=s0, s_d=rng.uniform(2, 12), s_dd=rng.uniform(-1, 1), d=rng.uniform(-1, 1),
                   d_d=rng.uniform(-0.5, 0.5), d_dd=rng.uniform(-0.3, 0.3))
    # moving obstacles near the path, some absent at some steps
    center = np.zeros((steps, n_obs, 2))
    heading = np.zeros((steps, n_obs))
    valid = np.ones((steps, n_obs), bool)
    for j in range(n_obs):
        sj = s0 + rng.uniform(5, 60)
        vj = rng.uniform(0, 10)
        dj = rng.choice([-3.5, 0.0, 3.5]) + rng.uniform(-0.5, 0.5)
        ss = sj + vj * 0.1 * np.arange(steps)
        center[:, j] = frenet_to_cartesian_xy(path, ss, np.full(steps, dj))
        heading[:, j] = interpolate(path, ss)["theta"]
        a, b = sorted(rng.integers(0, steps, 2))
        if j % 2 == 0:
            valid[a:b, j] = False
    obs = ObstaclePrediction(center, heading, valid, rng.uniform(3.5, 5, n_obs), rng.uniform(1.6, 2.1, n_obs))
    return PlanningProblem(path, obs, ego, v_target=13.5, t0=t0)


def random_candidates(rng, n):
    return np.stack([rng.uniform(-1.7, 1.7, n), rng.uniform(0, 14, n), rng.uniform(3, 5, n)], -1).astype(np.float32)


def assert_matches(res, ref, rtol=1e-3, atol=1e-3):
    np.testing.assert_array_equal(np.asarray(res.reasons), ref["reasons"])
    np.testing.assert_array_equal(np.asarray(res.n_steps), ref["n_steps"])
    np.testing.assert_allclose(np.asarray(res.terms), ref["terms"], rtol=rtol, atol=atol)
    fin = np.isfinite(ref["cost"])
    np.testing.assert_array_equal(np.isfinite(np.asarray(res.cost)), fin)
    np.testing.assert_allclose(np.asarray(res.cost)[fin], ref["cost"][fin], rtol=rtol, atol=atol)
    assert res.best == ref["best"] or math.isclose(ref["cost"][res.best], ref["cost"][ref["best"]], rel_tol=1e-4)


def with_random_corridor(rng, prob, half_width=2.3, wobble=0.8):
    """prob with a smooth random drivable corridor about its reference line:
    d_left = half_width + wobble sin(...), d_right = -(half_width + wobble sin(...))."""
    s = prob.path.s
    dl = half_width + wobble * np.sin(s / rng.uniform(8, 20) + rng.uniform(0, 2 * np.pi))
    dr = -half_width - wobble * np.sin(s / rng.uniform(8, 20) + rng.uniform(0, 2 * np.pi))
    return PlanningProblem(prob.path.with_corridor(dl, dr), prob.obstacles, prob.ego, prob.v_target, prob.t0)


def crowded_problem(rng, along_y: bool, t0: int) -> PlanningProblem:
    """Many obstacles around the candidates' reach: lanes, crossing cars, pairs at the same spot
    (ties of the sort key), some absent for a while; the road runs along x or along y."""
    steps, m = 90, 45
    u = np.linspace(0, 1, 30)
    xy = np.stack([200 * u, 12 * np.sin(4 * u)], -1)
    if along_y:
        xy = xy[:, ::-1] * np.array([-1.0, 1.0])
    path = reference_path_from_polyline(xy)
    center = np.zeros((steps, m, 2))
    heading = np.zeros((steps, m))
    valid = np.ones((steps, m), bool)
    for j in range(m):
        if j % 9 == 8:  # same place as the previous obstacle
            center[:, j], heading[:, j] = center[:, j - 1], heading[:, j - 1]
            continue
        sj, vj = rng.uniform(25, 140), rng.uniform(-2, 12)
        ss = sj + vj * 0.1 * np.arange(steps)
        dj = rng.choice([-3.5, 0.0, 3.5]) + rng.uniform(-1.0, 1.0)
        center[:, j] = frenet_to_cartesian_xy(path, ss, np.full(steps, dj))
        heading[:, j] = interpolate(path, ss)["theta"] + (np.pi / 2 if j % 7 == 0 else 0.0)
        if j % 3 == 0:
            a, b = sorted(rng.integers(0, steps, 2))
            valid[a:b, j] = False
    obs = ObstaclePrediction(center, heading, valid, rng.uniform(3.5, 5.5, m), rng.uniform(1.6, 2.4, m))
    ego = EgoState(s=rng.uniform(5, 15), s_d=rng.uniform(3, 12), s_dd=0.0, d=rng.uniform(-1, 1), d_d=0.0, d_dd=0.0)
    return PlanningProblem(path, obs, ego, v_target=13.5, t0=t0)


def shortlist_passes(device: str, list_cap: int, variants) -> tuple:
    """(problems, grid, {name: cost, reasons, terms, n_steps, best}) of one grid pass over a batch
    of three crowded problems per variant (name, shape, steps_shortlist_min); asserts that the
    steps shape scanned shortlists exactly where steps_shortlist_min = 0."""
    from warp_sp.core.evaluator import BatchEvaluator, factorize
    from warp_sp.core.params import EvalConfig, SamplingGrid

    rng = np.random.default_rng(77)
    probs = [crowded_problem(rng, False, t0) for t0 in (0, 5, 40)]
    grid = SamplingGrid.uniform(7).candidates()
    factors = factorize(grid)
    cand = np.broadcast_to(grid, (len(probs), len(grid), 3)).copy()
    out = {}
    for name, shape, smin in variants:
        ev = BatchEvaluator(EvalConfig(), device=device, shape=shape, cpu_threads=1, list_cap=list_cap)
        ev.steps_shortlist_min = smin
        ev.set_problems(probs)
        r = ev.evaluate(cand, factors=factors, output="numpy")
        assert ev._main.tab.shortlist == int(shape in ("steps", "walk") and smin == 0)
        out[name] = {k: np.array(getattr(r, k)) for k in ("cost", "reasons", "terms", "n_steps")}
        out[name]["best"] = ev.best_plan().index
    return probs, grid, out



def argmin_pair(device: str, ties: bool) -> None:
    """best_rows (serial per problem) and launch_parallel_argmin (atomics over the candidates) on
    the same costs of a batch on ``device``: the same best cost, index and feasible count for
    every problem, with ties of the minimum (the lowest index wins), a problem with nothing
    feasible and one where everything is; both against numpy."""
    import warp as wp

    import kernels.frenet as K
    from warp_sp.core.evaluator import BatchEvaluator
    from warp_sp.core.params import EvalConfig

    rng = np.random.default_rng(5)
    P, N = 6, 257
    cost = rng.uniform(1.0, 50.0, (P, N)).astype(np.float32)
    cost[rng.random((P, N)) < 0.4] = np.inf
    cost[2] = np.inf  # nothing feasible
    cost[3] = rng.uniform(1.0, 2.0, N)  # everything feasible
    if ties:
        cost[0, [40, 7, 200]] = 0.5  # the minimum three times: index 7 wins
        cost[4, [N - 1, N - 2]] = 0.25
    ev = BatchEvaluator(EvalConfig(), device=device, shape="rows")
    ev.set_problems([random_problem(rng, n_obs=2) for _ in range(P)])
    ev.evaluate(np.tile(random_candidates(rng, N)[None], (P, 1, 1)), output="numpy")
    out = ev._main.out
    got = {}
    for name, launch in (("serial", K.launch_best_rows), ("parallel", K.launch_parallel_argmin)):
        wp.copy(out.cost, wp.array(cost.reshape(-1), dtype=wp.float32, device=device), count=P * N)
        launch(P, N, out, device=ev.device)
        got[name] = [out.best_cost.numpy()[:P].min(1), out.best_idx.numpy()[:P].copy()]  # the lanes' minimum
        got[name].append(out.n_feas.numpy()[:P].sum(1))  # the lanes of the count
    for a, b in zip(got["serial"], got["parallel"]):
        np.testing.assert_array_equal(a, b)
    best_cost, best_idx, n_feas = got["parallel"]
    np.testing.assert_array_equal(n_feas, np.isfinite(cost).sum(1))
    assert best_idx[2] == N and best_cost[2] == np.inf and n_feas[3] == N
    for p in (0, 1, 3, 4, 5):
        assert best_idx[p] == int(np.argmin(cost[p])) and best_cost[p] == cost[p].min()
    if ties:
        assert best_idx[0] == 7 and best_idx[4] == N - 2


def order_pair(device: str) -> None:
    """A grid pass over a batch of crowded problems in both thread orders (``BatchEvaluator``'s
    ``order``: "natural" and "lon", the longitudinal-row-major slots of ``candidate_of``), for
    the rows, steps and walk shapes with and without shortlists, with per-candidate
    trajectories: the same results bit for bit (each candidate's arithmetic is its own; only
    which thread does it changes), and the order really was in force; and the walk shape's
    results are the steps shape's, bit for bit."""
    from warp_sp.core.evaluator import BatchEvaluator, factorize
    from warp_sp.core.params import EvalConfig, SamplingGrid

    rng = np.random.default_rng(78)
    probs = [crowded_problem(rng, along_y, t0) for along_y, t0 in ((False, 0), (True, 7), (False, 33))]
    grid = SamplingGrid(5, 6, 4).candidates()  # 120 candidates, 24 longitudinal rows of 5
    factors = factorize(grid)
    assert not np.array_equal(np.argsort(factors.lon_idx, kind="stable"), np.arange(len(grid)))
    cand = np.broadcast_to(grid, (len(probs), len(grid), 3)).copy()
    passes = {}
    for shape, smin in (("rows", 0), ("steps", 0), ("steps", 10 ** 9), ("walk", 0), ("walk", 10 ** 9)):
        got = passes[shape, smin] = {}
        for order in ("natural", "lon"):
            ev = BatchEvaluator(EvalConfig(), device=device, shape=shape, order=order, cpu_threads=1)
            ev.steps_shortlist_min = smin
            ev.set_problems(probs)
            r = ev.evaluate(cand, factors=factors, traj=True, output="numpy")
            assert ev._main.lay.ordered == int(order == "lon")
            bp = ev.best_plan()
            got[order] = {k: np.array(getattr(r, k)) for k in ("cost", "reasons", "terms", "n_steps", "traj")}
            got[order].update(best=bp.index, best_traj=bp.traj, n_feasible=bp.n_feasible)
        assert (got["lon"]["best"] >= 0).all() and (got["lon"]["reasons"] != 0).any()
        for k, v in got["natural"].items():
            np.testing.assert_array_equal(got["lon"][k], v, err_msg=f"{shape}/{smin}: {k}")
    # the walk shape is the steps shape's arithmetic in one thread per candidate: bit for bit
    for smin in (0, 10 ** 9):
        for k, v in passes["steps", smin]["natural"].items():
            np.testing.assert_array_equal(passes["walk", smin]["lon"][k], v, err_msg=f"walk vs steps /{smin}: {k}")


# -- FISS+'s two search forms (warp_sp.planners.fiss.SEARCHES), read out for comparison ------------------

def python_search(p, ev) -> dict:
    """The search of FISS+ planner p as ``search="steps"`` runs it (one ``score`` call per step) on
    ev's problem set, with the cells it generated and their raw totals."""
    best, n_calls, n_gen, n_valid, n_outer, n_feas, _ = p._search_steps()
    cost = dict(p._last_costs)
    return {"best": best, "n_calls": n_calls, "n_gen": n_gen, "n_valid": n_valid, "n_outer": n_outer,
            "n_feas": n_feas, "generated": sorted(cost), "cost": cost}


def kernel_search(p, ev) -> dict:
    """The search of FISS+ planner p as ``search="kernel"`` runs it on ev's problem set, with the
    cells it generated and their raw totals (read from the kernel's buffers)."""
    best, n_calls, n_gen, n_valid, n_outer, n_feas, _ = p._search_kernel()
    gen = np.flatnonzero(p._search.gen.numpy()).tolist()
    key = p._search.key.numpy()
    return {"best": best, "n_calls": n_calls, "n_gen": n_gen, "n_valid": n_valid, "n_outer": n_outer,
            "n_feas": n_feas, "generated": gen, "cost": {i: float(key[i]) for i in gen}}


def straight_scene(*, map_end: float = 200.0, route_end: float = 180.0, goal_x=(100.0, 110.0), goal_y=None,
                   goal_steps=None,
                   goal_speeds=None, v0: float = 10.0, v_target: float = 13.5, n_steps: int = 150,
                   parked: tuple = (), half_width: float = 1.75, path_length: float = 260.0):
    """A hand-built scene (a ``CachedScene``, so every check is the cache's NumPy one, as on the
    GPU machine): a straight one-lane road along x (|y| <= half_width) from x = -10 to ``map_end``,
    the reference path along it (with the corridor) to ``path_length``, the route ending at
    ``route_end``, an ego at x = 0 at ``v0``, a rectangular goal over ``goal_x`` x ``goal_y`` (default:
    the lane's width) with the time window ``goal_steps`` (0.1 s steps; None: always) and the speed interval
    ``goal_speeds`` (None: any), and standing cars at the x positions ``parked``."""
    from warp_sp.core.containers import EgoState, ObstaclePrediction
    from warp_sp.core.refpath import straight_path
    from warp_sp.scenes.corridor import map_end_s  # noqa: F401  (the rule the built scenes use)
    from warp_sp.scenes.goal import GoalArrays
    from warp_sp.scenes.scene_cache import CachedScene

    path = straight_path(path_length, origin=(-10.0, 0.0))
    s = path.s - 10.0  # x of each sample
    inside = s <= map_end
    last = s[inside].max()
    d_left = np.where(inside, half_width, half_width)
    path = path.with_corridor(d_left, -d_left)
    steps = n_steps + 60
    boxes = [[x, 0.0, 0.0, 4.5, 1.8] for x in parked]
    obs = ObstaclePrediction.static(boxes, steps) if boxes else ObstaclePrediction.empty(steps)
    t_lo, t_hi = (np.nan, np.nan) if goal_steps is None else map(float, goal_steps)
    v_lo, v_hi = (np.nan, np.nan) if goal_speeds is None else map(float, goal_speeds)
    a, b = goal_x
    lo, hi = (-half_width, half_width) if goal_y is None else goal_y
    ring = np.array([[a, lo], [b, lo], [b, hi], [a, hi], [a, lo]])
    offs, state, has = np.array([0, len(ring)], np.int64), np.array([0], np.int64), np.array([True])
    goal = GoalArrays(np.array([[t_lo, t_hi, v_lo, v_hi, np.nan, np.nan]]), ring, offs, state,
                      np.zeros((0, 4)), has)
    lane = (np.array([[-10.0, half_width], [map_end, half_width]]), np.array([[-10.0, -half_width], [map_end, -half_width]]))
    return CachedScene(scenario_id="hand", path=path, obstacles=obs,
                       initial_state=EgoState(s=10.0, s_d=v0, s_dd=0.0, d=0.0, d_d=0.0, d_dd=0.0),
                       initial_pose=(0.0, 0.0, 0.0, v0), v_target=v_target, n_steps=n_steps, t_start=0, dt=0.1,
                       dt_source=0.1, dt_header=0.1, capped=False, s_route_end=route_end + 10.0,
                       path_length_m=route_end, goal=goal, goal_reachable=True, route_lanelet_ids=[],
                       goal_lanelet_ids=[], ego_duplicate_ids=[], offroad_bounds=[lane], bev_arrays=None,
                       origin=(0.0, 0.0), s_map_end=float(last) + 10.0)


def record_val_dataset(out, *args):
    """A real recorded dataset in ``out``: ``python -m training.record`` on the bundled
    DEU_Flensburg-15 with ``args`` (e.g. ``--max-cycles 12 --workers 1``), every sample then
    marked as the val split.  Returns ``out``."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from training.dataset import load_samples

    repo = Path(__file__).resolve().parents[1]
    f = repo / "data" / "scenarios" / "DEU_Flensburg-15_1_T-1.xml.gz"
    env = {**os.environ, "WARP_CACHE_PATH": os.environ.get("WARP_CACHE_PATH", str(repo / ".warp_cache"))}
    p = subprocess.run([sys.executable, "-m", "training.record", "--files", str(f), "--out", str(out), *map(str, args)],
                       cwd=repo, capture_output=True, text=True, timeout=600, env=env)
    assert p.returncode == 0, p.stderr[-2000:]
    arr = load_samples(out)
    arr["split"][:] = 1
    np.savez(Path(out) / "samples.npz", **arr)
    return out


def probe_poses(scene, rng, n: int = 300):
    """(pose (n, 4) [x, y, heading, v], step (n,), row0 (n, 2)) states that exercise every step
    check of ``scene``: the ego placed near obstacles (down to contact), across the road's edges
    along the reference path, inside and around the goal's shapes, in and out of its time window."""
    ob, path = scene.obstacles, scene.path
    poses, steps = [], []
    g = scene.goal
    shapes = [g.ring_xy[g.ring_offsets[k]: g.ring_offsets[k + 1]] for k in range(len(g.ring_state))]
    shapes += [np.array([[c[1] - c[3], c[2] - c[3]], [c[1] + c[3], c[2] + c[3]]]) for c in g.circles]
    t_goal = [iv[0] * scene.dt_source / scene.dt for iv in g.intervals if not np.isnan(iv[0])]
    for i in range(n):
        kind = i % 3
        step = int(rng.integers(-2, ob.n_steps + 2))
        h = rng.uniform(-np.pi, np.pi)
        if kind == 0 and ob.valid.any():  # near an obstacle, down to contact
            k, j = (int(a) for a in np.argwhere(ob.valid)[rng.integers(ob.valid.sum())])
            step = k
            r = 0.5 * np.hypot(ob.length[j], ob.width[j]) + 0.5 * np.hypot(4.5, 1.8)
            a = rng.uniform(0, 2 * np.pi)
            x, y = ob.center[k, j] + rng.uniform(0.2, 1.3) * r * np.array([np.cos(a), np.sin(a)])
        elif kind == 1 or not shapes:  # across the road's edges
            m = int(rng.integers(len(path.s)))
            d = rng.uniform(-9.0, 9.0)
            th = path.theta[m]
            x, y = path.x[m] - d * np.sin(th), path.y[m] + d * np.cos(th)
            h = th + rng.normal(0.0, 0.3)
        else:  # the goal's shapes, its window, its headings (wrapped by 2 pi)
            sh = shapes[int(rng.integers(len(shapes)))]
            lo, hi = sh.min(0) - 1.0, sh.max(0) + 1.0
            x, y = rng.uniform(lo, hi)
            iv = g.intervals[int(rng.integers(len(g.intervals)))]
            if not np.isnan(iv[4]):
                h = rng.uniform(iv[4] - 0.3, iv[5] + 0.3) + 2 * np.pi * int(rng.integers(-1, 2))
            if t_goal and rng.random() < 0.7:
                step = int(round(rng.choice(t_goal))) + int(rng.integers(-3, 20))
        v = float(rng.choice([0.0, rng.uniform(0.0, 3.0), rng.uniform(0.0, 25.0)]))
        poses.append([x, y, h, v])
        steps.append(step)
    pose = np.asarray(poses, np.float64)
    row0 = pose[:, :2] + rng.normal(0.0, 1.0, (n, 2))
    return pose, np.asarray(steps), row0


def reference_checks(scene, pose, step, row0, ego_length: float, ego_width: float) -> list:
    """The NumPy reference of ``StepChecker.check``: the cached scene's own methods."""
    from warp_sp.scenes.geometry import time_to_collision
    out = []
    for (x, y, h, v), k, (x0, y0) in zip(pose, step, row0):
        k = int(k)
        out.append(dict(hit=bool(scene.collides(x, y, h, k, ego_length, ego_width)),
                        off_road=bool(scene.off_road(x, y, h, ego_length, ego_width)),
                        goal=bool(scene.is_goal_reached(x, y, h, v, k)),
                        min_rect=float(scene.min_obstacle_distance(x, y, h, k, ego_length, ego_width)),
                        ttc=float(time_to_collision(scene.obstacles, k, x, y, h, v, ego_length, ego_width, scene.dt)),
                        center_dist=float(scene.min_center_distance(x0, y0, k - 1))))
    return out


def assert_checks_match(scenes, device: str, seed: int = 0, n: int = 300, capacity: int = 7) -> dict:
    """``StepChecker`` on ``device`` against ``reference_checks`` for ``probe_poses`` of every scene,
    several scenes in the checker's slots at once: flags identical, distances and times within
    1e-9 (sqrt(a^2 + b^2) against NumPy's hypot).  Returns counts of the states where each flag held."""
    from warp_sp.sim.step_checks import StepChecker

    rng = np.random.default_rng(seed)
    ch = StepChecker(device, capacity)
    held = {"hit": 0, "off_road": 0, "goal": 0, "states": 0}
    for i0 in range(0, len(scenes), capacity - 2):
        group = scenes[i0:i0 + capacity - 2]
        slots = [2 + j for j in range(len(group))]  # slots 0, 1 stay empty
        for sl, sc in zip(slots, group):
            ch.assign(sl, sc)
        probes = [probe_poses(sc, rng, n) for sc in group]
        for r in range(n):
            got = ch.check(slots, np.stack([p[0][r] for p in probes]), [p[1][r] for p in probes],
                           np.stack([p[2][r] for p in probes]))
            for sc, pr, g in zip(group, probes, got):
                want = reference_checks(sc, pr[0][r:r + 1], pr[1][r:r + 1], pr[2][r:r + 1], ch.ego_length,
                                        ch.ego_width)[0]
                where = (sc.scenario_id, pr[0][r].tolist(), int(pr[1][r]))
                for k in ("hit", "off_road", "goal"):
                    assert getattr(g, k) == want[k], (k, where, getattr(g, k), want[k])
                    held[k] += int(want[k])
                for k in ("min_rect", "ttc", "center_dist"):
                    a, b = getattr(g, k), want[k]
                    assert a == b or abs(a - b) <= 1e-9, (k, where, a, b)
                held["states"] += 1
    return held


def record_differences(a: dict, b: dict, j_rel: float = 0.0, terms_rel: float = 0.0) -> list:
    """The keys in which two closed-loop records of one scenario differ, timings aside: the
    obstacle distances within 1e-9 m (the kernels' sqrt(a^2 + b^2) against NumPy's hypot),
    ``J_total`` within ``j_rel`` and each of ``J_terms`` within ``terms_rel`` relative (0: exact)."""
    from warp_sp.sim.lockstep import TIMING_KEYS

    skip = set(TIMING_KEYS) | {"timing", "lockstep", "error"}
    bad = []
    for k in a:
        if k in skip:
            continue
        x, y = a[k], b[k]
        if k in ("min_obstacle_distance", "min_ttc_s") and x is not None and y is not None:
            same = abs(x - y) <= 1e-9
        elif k == "J_total":
            same = x == y or abs(x - y) <= j_rel * abs(x)
        elif k == "J_terms":
            same = x.keys() == y.keys() and all(x[t] == y[t] or abs(x[t] - y[t]) <= terms_rel * max(1.0, abs(x[t]))
                                                for t in x)
        else:
            same = x == y
        if not same:
            bad.append(k)
    return bad
