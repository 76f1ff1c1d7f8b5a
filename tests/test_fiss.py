"""FISS+ (warp_sp.planners.fiss) on a straight road: agreement with exhaustive FOP, history heuristic,
refinement bound, clean failure, sparsity."""
from __future__ import annotations

import contextlib
import signal

import numpy as np
import pytest

from warp_sp.core.containers import EgoState, ObstaclePrediction, PlanningProblem
from warp_sp.core.evaluator import BatchEvaluator
from warp_sp.planners.fiss import FissPlusPlanner, make_fiss
from warp_sp.core.params import EvalConfig, SamplingGrid
from warp_sp.planners.sampling import make_fop
from warp_sp.planners.base import PlanContext, Planner
from warp_sp.core.refpath import straight_path

STEPS = 200


@pytest.fixture(scope="module")
def ev():
    # the paper's Eq. 7 (FISS+'s own cost): the landscapes these tests reason about are its
    from warp_sp.core.params import PAPER_WEIGHTS
    return BatchEvaluator(EvalConfig(weights=PAPER_WEIGHTS), device="cpu", cpu_threads=1)


@pytest.fixture(autouse=True)
def _no_hang():
    with deadline(120):
        yield


@pytest.fixture(scope="module")
def road():
    return straight_path(300.0)


def ctx_for(path, obstacles, ego: EgoState, v_target=13.5, t0=0) -> PlanContext:
    return PlanContext(PlanningProblem(path, obstacles, ego, v_target, t0), step=t0)


def ego(s_d=8.0, d=0.0, d_d=0.0, s_dd=0.0, s=10.0) -> EgoState:
    return EgoState(s=s, s_d=s_d, s_dd=s_dd, d=d, d_d=d_d, d_dd=0.0)


class Spy:
    """Records the rows of every evaluator call that scores candidates, in order: ``evaluate``,
    ``score`` (FISS+'s search and refinement steps) and ``rollout`` (the last refinement point,
    the chosen plan); ``kinds`` names the method of each call (instance attributes shadow the
    methods)."""

    METHODS = ("evaluate", "score", "rollout")

    def __init__(self, ev):
        self.ev = ev
        self.calls = []
        self.kinds = []

    def __enter__(self):
        for name in self.METHODS:
            orig = getattr(self.ev, name)

            def spy(cand, *a, _orig=orig, _name=name, **kw):
                self.calls.append(np.array(cand, dtype=np.float32, copy=True))
                self.kinds.append(_name)
                return _orig(cand, *a, **kw)
            setattr(self.ev, name, spy)
        return self

    def __exit__(self, *exc):
        for name in self.METHODS:
            delattr(self.ev, name)

    def scored(self) -> list:
        """Rows of the calls other than roll-outs."""
        return [c for c, k in zip(self.calls, self.kinds) if k != "rollout"]


@contextlib.contextmanager
def deadline(seconds: int):
    """Turn a hang into a test failure (SIGALRM, main thread only)."""
    def boom(*_):
        raise TimeoutError(f"plan() did not return within {seconds} s")
    old = signal.signal(signal.SIGALRM, boom)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def axis_local_minima(costs: np.ndarray, grid: SamplingGrid) -> list:
    """Cells whose cost is <= every axis neighbour's (discrete local minima of the landscape)."""
    c = costs.reshape(grid.n_d, grid.n_v, grid.n_t)
    out = []
    for idx in np.ndindex(c.shape):
        ok = True
        for dim in range(3):
            for step in (-1, 1):
                j = list(idx)
                j[dim] += step
                if 0 <= j[dim] < c.shape[dim] and c[tuple(j)] < c[idx]:
                    ok = False
        if ok:
            out.append(idx)
    return out


# -- API ------------------------------------------------------------------------------------

def test_api_and_grid_sizes(ev):
    for n in (125, 216, 512, 1000):
        p = make_fiss(n, ev)
        assert isinstance(p, Planner) and p.n == n and p.name == f"FISS+-{n}"
        assert p.candidates.shape == (n, 3) and p.estimate().shape == (n,)
    with pytest.raises(TypeError):
        FissPlusPlanner(SamplingGrid.for_n(125), object())


def test_estimate_and_history_formula(ev, road):
    p = make_fiss(125, ev)
    est = p.estimate()
    # first cycle: no history; cheapest estimate = d 0, v v_hi, T T_max (= 0)
    i = int(np.argmin(est))
    assert np.allclose(p.candidates[i], [0.0, 14.0, 5.0]) and est[i] == pytest.approx(0.0)
    assert est.max() == pytest.approx(3.0)  # 1 + 1 + 1 at a corner
    r = p.plan(ctx_for(road, ObstaclePrediction.empty(STEPS), ego()))
    assert r.success
    cell = r.info["coarse_cell"]
    assert p.prev_cell == cell
    i3 = np.array(p.grid.unravel(cell))
    d2 = ((p.index3 - i3) ** 2).sum(1)
    assert np.allclose(p.estimate(), p.estimate_base + 10.0 * d2 / 75.0)
    p.reset()
    assert p.prev_cell is None and np.allclose(p.estimate(), est)


# -- agreement with exhaustive FOP ----------------------------------------------------------

@pytest.mark.parametrize("scene,s_d", [("empty", 4.0), ("empty", 8.0), ("empty", 12.0),
                                       ("parked", 8.0), ("parked_left", 8.0)])
def test_coarse_cell_matches_fop(ev, road, scene, s_d):
    """Ego centred in the lane (d = 0, d_d = 0).  Here the raw-cost landscape of the empty road
    is unimodal (checked below), so FISS+'s local search must end in FOP's cell.  From
    off-centre states with lateral velocity it is not (two minima along d and T); FISS+ then
    legitimately returns a local minimum (about 1 in 5 random states, see the report)."""
    obstacles = {"empty": ObstaclePrediction.empty(STEPS),
                 "parked": ObstaclePrediction.static([[40.0, 0.0, 0.0, 4.5, 1.8]], STEPS),
                 "parked_left": ObstaclePrediction.static([[40.0, 1.6, 0.0, 4.5, 1.8]], STEPS)}[scene]
    ctx = ctx_for(road, obstacles, ego(s_d=s_d))
    fop = make_fop(125, ev)
    a = fop.plan(ctx)
    grid = SamplingGrid.for_n(125)
    if scene == "empty":
        res = ev.evaluate(grid.candidates())
        assert len(axis_local_minima(res.terms.sum(0).copy(), grid)) == 1
    fiss = make_fiss(125, ev, refine_iters=0)
    b = fiss.plan(ctx)
    assert a.success and b.success
    assert np.array_equal(b.info["coarse_end_state"], a.end_state)
    assert np.array_equal(b.end_state, a.end_state)  # no refinement
    assert b.cost == pytest.approx(a.cost, rel=1e-6)  # same evaluator, same cost
    assert b.n_validated >= 1 and b.n_evaluated < 125
    # with refinement the coarse cell is the same and the plan no worse
    c = make_fiss(125, ev).plan(ctx)
    assert c.info["coarse_cell"] == b.info["coarse_cell"] and c.cost <= a.cost + 1e-9


def test_coarse_cell_matches_fop_1000(ev, road):
    ctx = ctx_for(road, ObstaclePrediction.empty(STEPS), ego(s_d=8.0))
    a = make_fop(1000, ev).plan(ctx)
    b = make_fiss(1000, ev, refine_iters=0).plan(ctx)
    assert np.array_equal(b.end_state, a.end_state)


# -- history heuristic ----------------------------------------------------------------------

def test_history_reduces_generated_cells(ev, road):
    """Second cycle (same state, or the state 0.1 s along the plan) generates fewer cells than
    the first; without the history term (weight 0) the same state generates exactly as many."""
    obs = ObstaclePrediction.empty(STEPS)
    states = [ego(s_d=12.0), ego(s_d=4.0, d=0.5), ego(s_d=10.0, d=-0.6, d_d=-0.2), ego(s_d=6.0, d=1.0)]
    first, second, advanced, no_hist = [], [], [], []
    for e in states:
        ctx = ctx_for(road, obs, e)
        p = make_fiss(125, ev)
        r1 = p.plan(ctx)
        r2 = p.plan(ctx)
        first.append(r1.info["n_cells_generated"])
        second.append(r2.info["n_cells_generated"])
        q = make_fiss(125, ev, history_weight=0.0)
        q.plan(ctx)
        no_hist.append(q.plan(ctx).info["n_cells_generated"])
        # next cycle from plan point 1 (the closed loop's step)
        p.reset()
        r1 = p.plan(ctx)
        row = r1.trajectory[1]
        from warp_sp.core.containers import TRAJ
        e2 = EgoState(*(float(row[TRAJ[k]]) for k in ("s", "s_d", "s_dd", "d", "d_d", "d_dd")))
        advanced.append(p.plan(ctx_for(road, obs, e2, t0=1)).info["n_cells_generated"])
    assert no_hist == first
    assert all(b <= a for a, b in zip(first, second)) and sum(second) < sum(first)
    assert sum(advanced) < sum(first)


# -- refinement -----------------------------------------------------------------------------

def _random_case(road, rng, k):
    """Planning context k of a random sequence: no obstacle, one ahead, or two staggered, and a
    random ego state."""
    scenes = [ObstaclePrediction.empty(STEPS), ObstaclePrediction.static([[40.0, 0.0, 0.0, 4.5, 1.8]], STEPS),
              ObstaclePrediction.static([[35.0, 1.5, 0.0, 4.5, 1.8], [70.0, -1.5, 0.0, 4.5, 1.8]], STEPS)]
    e = ego(s_d=rng.uniform(1.0, 13.5), d=rng.uniform(-1.2, 1.2), d_d=rng.uniform(-0.5, 0.5),
            s_dd=rng.uniform(-1.0, 1.0))
    return ctx_for(road, scenes[k % 3], e)


def test_refinement_never_worse_than_coarse(ev, road):
    rng = np.random.default_rng(1)
    p = make_fiss(125, ev)
    improved = 0
    n = 0
    for k in range(24):
        ctx = _random_case(road, rng, k)
        with Spy(ev) as spy:
            r = p.plan(ctx)
        if not r.success:
            continue
        n += 1
        assert r.cost <= r.info["coarse_cost"]
        assert r.terms.sum() == pytest.approx(r.cost, rel=1e-5)  # roll-out agrees with the search
        roll = ev.rollout(r.end_state[None].astype(np.float32))
        assert int(roll.reasons[0]) == 0  # the returned plan is feasible
        assert r.info["n_refine_points"] == 21 and r.n_evaluated == r.info["n_cells_generated"] + 21
        assert all(len(c) <= 7 for c in spy.calls)
        improved += r.info["refined"] and r.cost < r.info["coarse_cost"]
    assert n >= 20 and improved >= n // 2


@pytest.mark.parametrize("final", [True, False])
def test_plan_trajectory_is_the_roll_out_of_its_end_state(ev, road, final):
    """With refine_final_point the last refinement point is scored by a roll-out of two rows, the
    last point and the one other plan that can still win, and plan() takes the chosen plan's row
    from it (no roll-out call of its own); without, plan() rolls the plan out.  Either way the
    returned trajectory, terms and cost are exactly a fresh roll-out of the returned end state."""
    rng = np.random.default_rng(5)
    p = make_fiss(216, ev, refine_final_point=final)
    fresh = BatchEvaluator(ev.config, device="cpu", cpu_threads=1)
    rows_used = set()
    separate = 0
    for k in range(30):
        ctx = _random_case(road, rng, k)
        with Spy(ev) as spy:
            r = p.plan(ctx)
        if not r.success:
            continue
        fresh.set_problem(ctx.problem)
        roll = fresh.rollout(r.end_state[None].astype(np.float32))
        n = int(roll.n_steps[0])
        np.testing.assert_array_equal(r.trajectory, roll.traj[0, :n].astype(np.float64))
        np.testing.assert_array_equal(r.terms, roll.terms[:, 0].astype(np.float64))
        assert r.cost == float(roll.terms[:, 0].sum()) and int(roll.reasons[0]) == 0
        rolls = [c for c, kind in zip(spy.calls, spy.kinds) if kind == "rollout"]
        assert len(spy.calls) == r.info["n_calls"] - 1  # (and the search kernel's launch)
        want = r.end_state.astype(np.float32).tobytes()
        if final:  # one roll-out: the final refinement call, whose rows are (last point, other)
            assert len(rolls) == 1 and len(rolls[0]) == 2 and spy.kinds[-1] == "rollout"
            row = [x.tobytes() for x in rolls[0]].index(want)
            rows_used.add((row, bool(r.info["refined"])))
        else:
            separate += 1
            assert rolls[-1].tobytes() == want
    if final:  # the final point, an earlier point and the coarse plan each won some cycle
        assert rows_used == {(0, True), (1, True), (1, False)}
    else:
        assert separate > 0


def test_refinement_bound_is_enforced(ev, road):
    """_refine returns nothing when every refined point costs more than the coarse plan, and the
    cheapest feasible refined point when the bound is loose."""
    ctx = ctx_for(road, ObstaclePrediction.empty(STEPS), ego(s_d=8.0, d=0.3))
    p = make_fiss(125, ev)
    r = p.plan(ctx)
    x0 = r.info["coarse_end_state"]
    end, c, n_pts, n_calls, n_valid, _ = p._refine(x0, r.cost - 1e-3)
    assert end is None and n_pts == 21 and n_calls == 4 and n_valid == 0
    end, c, *_ = p._refine(x0, float("inf"))
    assert end is not None and c == pytest.approx(r.cost, rel=1e-6)


def _refine_numpy(p: FissPlusPlanner, x0: np.ndarray, coarse_cost: float):
    """The refinement written with numpy 3-vectors (the straightforward form of
    FissPlusPlanner._refine, which uses Python floats for speed)."""
    ev, lo, hi = p.evaluator, p._lower, p._upper
    x, r = x0.copy(), p._steps.copy()
    refined, points = [], []
    n_pts = n_calls = n_feas = 0
    dims = np.arange(3)

    def run(rows, extra=None):
        nonlocal n_pts, n_calls, n_feas
        rows = rows.astype(np.float32)
        res = ev.evaluate(rows if extra is None else np.concatenate([rows, extra[None].astype(np.float32)]))
        n_calls += 1
        n_pts += len(rows)
        tot = res.terms[:, :len(rows)].sum(0).tolist()
        for j, rs in enumerate(res.reasons[:len(rows)].tolist()):
            cj = tot[j] if tot[j] == tot[j] else float("inf")
            refined.append((cj, len(points)))
            points.append((rows[j].astype(np.float64), rs))
            n_feas += rs == 0
        return tot

    for it in range(p.refine_iters):
        probes = np.repeat(x[None], 6, axis=0)
        probes[2 * dims, dims] -= r
        probes[2 * dims + 1, dims] += r
        np.clip(probes, lo, hi, out=probes)
        with_x = (not p.refine_final_point) or it > 0
        tot = run(np.concatenate([probes, x[None]]) if with_x else probes)
        jm, jp = np.asarray(tot[0:6:2]), np.asarray(tot[1:6:2])
        dx = probes[2 * dims + 1, dims] - probes[2 * dims, dims]
        g = np.zeros(3)
        nz = dx != 0
        g[nz] = (jp[nz] - jm[nz]) / dx[nz]
        r *= 0.5
        gn = float(np.linalg.norm(g))
        if not np.isfinite(gn):
            break
        if gn > 0:
            x = np.clip(x - r * g / gn, lo, hi)
    else:
        if p.refine_final_point and p.refine_iters > 0:
            # the second row: the first feasible point so far within the bound, else x0
            other = next((points[seq][0] for c, seq in sorted(refined) if c <= coarse_cost and points[seq][1] == 0),
                         x0)
            run(x[None], extra=other)
    n_valid = 0
    for c, seq in sorted(refined):
        if c > coarse_cost:
            break
        n_valid += 1
        if points[seq][1] == 0:
            return points[seq][0], c, n_pts, n_calls, n_valid, n_feas
    return None, coarse_cost, n_pts, n_calls, n_valid, n_feas


@pytest.mark.parametrize("final", [True, False])
def test_refinement_equals_numpy_formulation(ev, road, final):
    """Bit-identical to the numpy form: the same rows reach the evaluator, the same point wins."""
    rng = np.random.default_rng(3)
    obstacles = ObstaclePrediction.static([[35.0, 1.5, 0.0, 4.5, 1.8], [70.0, -1.5, 0.0, 4.5, 1.8]], STEPS)
    p = make_fiss(1000, ev, refine_final_point=final)
    for k in range(8):
        e = ego(s_d=rng.uniform(1.0, 13.5), d=rng.uniform(-1.2, 1.2), d_d=rng.uniform(-0.5, 0.5))
        ev.set_problem(ctx_for(road, obstacles, e).problem)
        x0 = p.candidates[rng.integers(p.n)].astype(np.float64)
        if k % 2:
            x0 = p.candidates[np.argmax(p.candidates[:, 0])].astype(np.float64)  # d_f on the box edge
        for bound in (float("inf"), 50.0):
            with Spy(ev) as a:
                got = p._refine(x0, bound)
            with Spy(ev) as b:
                want = _refine_numpy(p, x0, bound)
            assert len(a.calls) == len(b.calls)
            for ra, rb in zip(a.calls, b.calls):
                assert ra.tobytes() == rb.tobytes()
            assert (got[0] is None) == (want[0] is None)
            if got[0] is not None:
                assert got[0].tobytes() == want[0].tobytes()
            assert got[1:] == want[1:]


def test_grid_beyond_the_evaluator_horizon_fails_at_construction(ev):
    """plan() skips the per-call validation, so make_fiss checks the grid box once."""
    with pytest.raises(ValueError, match="max_horizon"):
        FissPlusPlanner(SamplingGrid.for_n(125).with_t_range((3.0, 6.0)), ev)


def test_refinement_literal_variant(ev, road):
    ctx = ctx_for(road, ObstaclePrediction.empty(STEPS), ego(s_d=8.0, d=0.3))
    p = make_fiss(125, ev, refine_final_point=False)
    with Spy(ev) as spy:
        r = p.plan(ctx)
    assert r.success and r.cost <= r.info["coarse_cost"] and r.info["n_refine_points"] == 21
    assert [len(c) for c in spy.scored()[-3:]] == [7, 7, 7]  # (the chosen plan's roll-out follows)


# -- failure --------------------------------------------------------------------------------

@pytest.mark.parametrize("case", ["wall", "short_path"])
def test_fails_cleanly_when_nothing_is_feasible(ev, road, case):
    if case == "wall":  # a wall of parked cars across the road, overlapping the ego at step 0
        wall = [[12.0, y, 0.0, 4.5, 1.8] for y in np.arange(-4.0, 4.01, 1.0)]
        ctx = ctx_for(road, ObstaclePrediction.static(wall, STEPS), ego(s_d=8.0))
    else:  # every candidate leaves the 12 m path
        ctx = ctx_for(straight_path(12.0), ObstaclePrediction.empty(STEPS), ego(s_d=10.0, s=5.0))
    assert not make_fop(125, ev).plan(ctx).success
    p = make_fiss(125, ev)
    with Spy(ev) as spy, deadline(30):
        r = p.plan(ctx)
    assert not r.success and r.trajectory is None
    assert spy.calls == []  # the search kernel alone, no refinement or roll-out
    assert p._search.gen.numpy().all()  # every cell generated (once: n_evaluated counts them)
    assert r.n_evaluated == 125 and r.n_validated == 125 and r.n_feasible == 0
    assert p.prev_cell is None  # a failed cycle leaves no history


# -- sparsity -------------------------------------------------------------------------------

@pytest.mark.parametrize("n,frac", [(125, 0.3), (1000, 0.15)])
def test_generates_few_cells_on_easy_scene(ev, road, n, frac):
    ctx = ctx_for(road, ObstaclePrediction.empty(STEPS), ego(s_d=8.0))
    p = make_fiss(n, ev)
    r = p.plan(ctx)
    assert r.success
    assert r.info["n_cells_generated"] <= frac * n
    assert r.n_validated <= 3
