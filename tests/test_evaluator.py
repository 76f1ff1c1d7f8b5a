"""Warp evaluator vs the float64 NumPy oracle, hand-computed cases, and bad input.

Tolerances: float32 kernels vs float64 oracle; cost terms agree to 1e-3 relative
(plus 1e-3 absolute), trajectories to 1e-3 m / rad.  Feasibility masks must agree exactly
except for candidates whose limiting quantity is within 1e-3 of its bound (none in these
seeded problems, which the test checks by requiring exact equality)."""
import math

import numpy as np
import pytest
import warp as wp

from warp_sp.core.containers import (REJECT_COLLISION, REJECT_CURVATURE, REJECT_INVALID, REJECT_SPEED, TRAJ, EgoState,
                                ObstaclePrediction, PlanningProblem)
from warp_sp.core.evaluator import BatchEvaluator, GridFactors, factorize, init_warp
from warp_sp.core.params import CostWeights, EvalConfig, SamplingGrid, VehicleParams
from warp_sp.core.reference import evaluate_reference
from warp_sp.core.refpath import circle_path, reference_path_from_polyline, straight_path

from .helpers import (argmin_pair, assert_matches, crowded_problem, order_pair, random_candidates, random_problem,
                      shortlist_passes)

init_warp()
DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() > 0 else [])
# (device, launch shape): both shapes on the CPU, the GPU's default shape on CUDA
CONFIGS = [("cpu", "rows"), ("cpu", "steps"), ("cpu", "walk")] + ([("cuda:0", "steps")] if wp.get_cuda_device_count() > 0 else [])


@pytest.mark.parametrize("device,shape", CONFIGS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_problems_match_oracle(device, shape, seed):
    rng = np.random.default_rng(seed)
    prob = random_problem(rng, t0=int(rng.integers(0, 20)))
    cand = random_candidates(rng, 64)
    ev = BatchEvaluator(EvalConfig(), device=device, shape=shape)
    ev.set_problem(prob)
    res = ev.evaluate(cand, traj=True, output="numpy")
    ref = evaluate_reference(prob, cand)
    assert_matches(res, ref)
    # a mix of outcomes, so the comparison means something
    assert 0 < np.sum(ref["reasons"] == 0) < len(cand)
    for i in range(0, 64, 7):
        k = ref["n_steps"][i]
        np.testing.assert_allclose(res.traj[i, :k], ref["traj"][i], rtol=1e-3, atol=2e-3)
        assert np.all(res.traj[i, k:] == 0)


@pytest.mark.parametrize("device,shape", CONFIGS)
def test_grid_factorisation_matches_oracle(device, shape):
    rng = np.random.default_rng(5)
    prob = random_problem(rng)
    grid = SamplingGrid.uniform(5).candidates()
    ev = BatchEvaluator(EvalConfig(), device=device, shape=shape)
    ev.set_problem(prob)
    factors = factorize(grid)
    cost_f = np.array(ev.evaluate(grid, factors=factors, output="numpy").cost)
    res_i = ev.evaluate(grid, output="numpy")
    np.testing.assert_allclose(cost_f, np.asarray(res_i.cost), rtol=1e-6)
    assert_matches(ev.evaluate(grid, factors=factors, output="numpy"), evaluate_reference(prob, grid))


@pytest.mark.parametrize("device,shape", CONFIGS)
def test_batch_of_problems_equals_single_problems(device, shape):
    rng = np.random.default_rng(7)
    probs = [random_problem(rng, n_obs=int(rng.integers(0, 8)), steps=int(rng.integers(40, 90))) for _ in range(4)]
    cand = np.stack([random_candidates(rng, 50) for _ in probs])
    ev = BatchEvaluator(EvalConfig(), device=device, shape=shape)
    ev.set_problems(probs)
    res = ev.evaluate(cand, output="numpy")
    cost_b, reasons_b, best_b = np.array(res.cost), np.array(res.reasons), np.array(res.best)
    assert cost_b.shape == (4, 50) and res.terms.shape == (6, 4, 50)
    for p, prob in enumerate(probs):
        ref = evaluate_reference(prob, cand[p])
        np.testing.assert_array_equal(reasons_b[p], ref["reasons"])
        fin = np.isfinite(ref["cost"])
        np.testing.assert_allclose(cost_b[p][fin], ref["cost"][fin], rtol=1e-3, atol=1e-3)
        assert best_b[p] == ref["best"]


def test_torch_input_zero_copy_and_same_results():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(3)
    prob = random_problem(rng)
    cand = random_candidates(rng, 40)
    ev = BatchEvaluator(EvalConfig(), device="cpu")
    ev.set_problem(prob)
    t = torch.from_numpy(cand.copy())
    arr, n, kind = ev._as_warp(t, 1, validate=True)
    assert kind == "torch" and arr.ptr == t.data_ptr()  # the kernel reads the tensor's memory
    res_t = ev.evaluate(t)
    assert isinstance(res_t.cost, torch.Tensor)
    cost_t = res_t.cost.clone()
    res_n = ev.evaluate(cand)
    np.testing.assert_allclose(cost_t.numpy(), res_n.cost)


def test_straight_constant_speed_has_zero_jerk_and_accel():
    path = straight_path(300)
    prob = PlanningProblem(path, ObstaclePrediction.empty(), EgoState(20, 10, 0, 0, 0, 0), v_target=10.0)
    ev = BatchEvaluator(EvalConfig())
    ev.set_problem(prob)
    res = ev.evaluate(np.array([[0.0, 10.0, 4.0]], np.float32), traj=True)
    speed, acc, jerk, obstacle, lateral, time_ = res.terms[:, 0]
    assert jerk == 0.0 and acc == 0.0 and speed == 0.0 and lateral == 0.0 and obstacle == 0.0
    assert time_ == pytest.approx(4.0)
    assert res.cost[0] == pytest.approx(4.0)
    tr = res.traj[0, : res.n_steps[0]]
    assert res.n_steps[0] == 40
    np.testing.assert_allclose(tr[:, TRAJ["x"]], 20 + 10 * 0.1 * np.arange(40), atol=1e-4)
    np.testing.assert_allclose(tr[:, TRAJ["y"]], 0, atol=1e-6)


def test_hand_computed_speed_term():
    # s_d goes 10 -> 10 at v_target 12: speed term = w_v * sum (12 - 10)^2 * dt = 0.1 * 4 * 30 * 0.1
    # (the paper's weights: w_v = 0.1, no cost-to-go)
    prob = PlanningProblem(straight_path(300), ObstaclePrediction.empty(), EgoState(0, 10, 0, 0, 0, 0), 12.0)
    ev = BatchEvaluator(EvalConfig(weights=CostWeights(w_v=0.1, t_tail=0.0)))
    ev.set_problem(prob)
    res = ev.evaluate(np.array([[0.0, 10.0, 3.0]], np.float32))
    assert res.terms[0, 0] == pytest.approx(0.1 * 4 * 30 * 0.1, rel=1e-5)


def test_hand_computed_speed_cost_to_go():
    # as above, plus the cost-to-go: w_v * t_tail * (12 - s_d(T))^2 = 0.1 * 5 * 4 once
    prob = PlanningProblem(straight_path(300), ObstaclePrediction.empty(), EgoState(0, 10, 0, 0, 0, 0), 12.0)
    cfg = EvalConfig(weights=CostWeights(w_v=0.1, t_tail=5.0))
    ev = BatchEvaluator(cfg)
    ev.set_problem(prob)
    res = ev.evaluate(np.array([[0.0, 10.0, 3.0], [0.0, 12.0, 3.0]], np.float32))
    assert res.terms[0, 0] == pytest.approx(0.1 * 4 * 30 * 0.1 + 0.1 * 5 * 4, rel=1e-5)
    # ending at the target speed adds nothing beyond the integral
    ref = evaluate_reference(prob, np.array([[0.0, 12.0, 3.0]]), cfg)
    assert res.terms[0, 1] == pytest.approx(ref["terms"][0, 0], rel=1e-5)
    no_tail = EvalConfig(weights=CostWeights(w_v=0.1, t_tail=0.0))
    assert ref["terms"][0, 0] == pytest.approx(evaluate_reference(prob, np.array([[0.0, 12.0, 3.0]]), no_tail)["terms"][0, 0])


@pytest.mark.parametrize("device,shape", CONFIGS)
def test_cost_to_go_matches_oracle_in_every_launch_shape(device, shape):
    rng = np.random.default_rng(11)
    prob = random_problem(rng)
    cfg = EvalConfig(weights=CostWeights(w_v=0.7, t_tail=7.0))
    ev = BatchEvaluator(cfg, device=device, shape=shape)
    ev.set_problem(prob)
    cand = random_candidates(rng, 64)
    assert_matches(ev.evaluate(cand, output="numpy"), evaluate_reference(prob, cand, cfg))
    grid = SamplingGrid.uniform(5).candidates()
    assert_matches(ev.evaluate(grid, factors=factorize(grid), output="numpy"), evaluate_reference(prob, grid, cfg))


def test_candidate_through_parked_obstacle_is_infeasible():
    path = straight_path(300)
    parked = ObstaclePrediction.static([[40.0, 0.0, 0.0, 4.5, 1.8]], n_steps=100)
    prob = PlanningProblem(path, parked, EgoState(10, 10, 0, 0, 0, 0), 13.5)
    ev = BatchEvaluator(EvalConfig())
    ev.set_problem(prob)
    cand = np.array([[0.0, 10.0, 4.0],  # drives straight through it
                     [0.0, 0.0, 3.0]], np.float32)  # stops 15 m short of it
    res = ev.evaluate(cand)
    assert res.reasons[0] & REJECT_COLLISION and not res.feasible[0] and np.isinf(res.cost[0])
    assert res.reasons[1] == 0 and res.feasible[1] and res.best == 1
    # the obstacle term is larger for the candidate that gets closer
    assert res.terms[3, 0] > res.terms[3, 1] > 0


@pytest.mark.parametrize("R,d", [(30.0, 0.0), (50.0, 0.0), (30.0, 1.0), (30.0, -1.5)])
def test_curvature_on_circle(R, d):
    path = circle_path(R, 200)
    prob = PlanningProblem(path, ObstaclePrediction.empty(), EgoState(10, 5, 0, d, 0, 0), 5.0)
    ev = BatchEvaluator(EvalConfig(check_curvature=False))
    ev.set_problem(prob)
    res = ev.evaluate(np.array([[d, 5.0, 3.0]], np.float32), traj=True)
    kappa = res.traj[0, : res.n_steps[0], TRAJ["kappa"]]
    np.testing.assert_allclose(kappa, 1.0 / (R - d), rtol=1e-4)
    v = res.traj[0, : res.n_steps[0], TRAJ["v"]]
    np.testing.assert_allclose(v, 5.0 * (1 - d / R), rtol=1e-4)  # v = (1 - kappa d) s_d


def test_curvature_limit_rejects_tight_circle():
    path = circle_path(2.0, 60)  # kappa 0.5 > 0.345
    prob = PlanningProblem(path, ObstaclePrediction.empty(), EgoState(1, 3, 0, 0, 0, 0), 3.0)
    ev = BatchEvaluator(EvalConfig())
    ev.set_problem(prob)
    res = ev.evaluate(np.array([[0.0, 3.0, 3.0]], np.float32))
    assert res.reasons[0] & REJECT_CURVATURE


def test_speed_limit():
    cfg = EvalConfig(vehicle=VehicleParams(v_max=12.0))
    prob = PlanningProblem(straight_path(300), ObstaclePrediction.empty(), EgoState(0, 10, 0, 0, 0, 0), 13.5)
    ev = BatchEvaluator(cfg)
    ev.set_problem(prob)
    res = ev.evaluate(np.array([[0.0, 14.0, 3.0], [0.0, 11.0, 3.0]], np.float32))
    assert res.reasons[0] == REJECT_SPEED and res.reasons[1] == 0


def _ev():
    ev = BatchEvaluator(EvalConfig())
    ev.set_problem(PlanningProblem(straight_path(100), ObstaclePrediction.empty(), EgoState(0, 5, 0, 0, 0, 0), 5.0))
    return ev


@pytest.mark.parametrize("bad,msg", [
    (np.array([[np.nan, 1.0, 3.0]]), "NaN"),
    (np.array([[0.0, np.inf, 3.0]]), "NaN or inf"),
    (np.zeros((0, 3)), "N = 0"),
    (np.array([[0.0, 5.0, 0.0]]), "T must be > 0"),
    (np.array([[0.0, 5.0, -1.0]]), "T must be > 0"),
    (np.array([[0.0, 5.0, 7.0]]), "max_horizon"),
    (np.zeros((4, 2)), "shape"),
    (np.zeros((2, 4, 3)) + [0, 5, 3], "problems"),
])
def test_invalid_candidates_raise(bad, msg):
    with pytest.raises(ValueError, match=msg):
        _ev().evaluate(bad)


def test_invalid_candidates_without_validation_do_not_crash():
    ev = _ev()
    bad = np.array([[np.nan, 1, 3], [0, 5, -1], [0, 5, 1e9], [0, 5, 3]], np.float32)
    res = ev.evaluate(bad, validate=False)
    assert list(res.reasons[:3] & REJECT_INVALID) == [REJECT_INVALID] * 3
    assert res.reasons[3] == 0 and res.best == 3


def test_invalid_problems_raise():
    with pytest.raises(ValueError, match="at least 2"):
        reference_path_from_polyline(np.array([[0.0, 0.0]]))
    ev = BatchEvaluator(EvalConfig())
    with pytest.raises(ValueError, match="ego state"):
        ev.set_problem(PlanningProblem(straight_path(50), ObstaclePrediction.empty(),
                                       EgoState(0, float("nan"), 0, 0, 0, 0), 5.0))
    with pytest.raises(RuntimeError, match="set_problem"):
        BatchEvaluator(EvalConfig()).evaluate(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="shape"):
        ObstaclePrediction(np.zeros((5, 2, 2)), np.zeros((5, 3)), np.ones((5, 2), bool), np.ones(2), np.ones(2))


def test_buffers_are_reused_between_calls():
    ev = _ev()
    cand = SamplingGrid.uniform(5).candidates()
    ev.evaluate(cand)
    ids = {k: a.ptr for k, a in ev._main._arrays.items()}
    for _ in range(3):
        ev.evaluate(cand)
    assert ids == {k: a.ptr for k, a in ev._main._arrays.items()}


@pytest.mark.parametrize("device,shape", CONFIGS)
def test_small_calls_on_one_evaluator_equal_fresh_evaluators(device, shape):
    """A search's many small calls of changing size (FISS+: 1..26 rows), mixed with grid passes
    and trajectory roll-outs, reuse the wired structs, recorded launches and buffer views of
    earlier calls; each must give exactly what a fresh evaluator gives for that call alone,
    also for ``best`` (on the CPU the argmin runs only when read) and ``best_plan``."""
    rng = np.random.default_rng(11)
    prob = random_problem(rng, n_obs=6, t0=3)
    grid = SamplingGrid.uniform(5).candidates()
    pool = random_candidates(rng, 200)
    ev = BatchEvaluator(EvalConfig(), device=device, shape=shape)
    ev.set_problem(prob)
    calls = [(pool[:7], None), (pool[7:8], None), (grid, factorize(grid)), (pool[8:34], None), (pool[34:39], None),
             (pool[39:40], "rollout"), (pool[40:46], None), (pool[46:49], "best_plan"), (pool[49:56], None)]
    for cand, how in calls:
        fresh = BatchEvaluator(EvalConfig(), device=device, shape=shape)
        fresh.set_problem(prob)
        factors = how if isinstance(how, GridFactors) else None
        if how == "rollout":
            a, b = ev.rollout(cand), fresh.rollout(cand)
            np.testing.assert_array_equal(a.traj, b.traj)
        else:
            a = ev.evaluate(cand, factors=factors, validate=False, output="numpy")
            b = fresh.evaluate(cand, factors=factors, output="numpy")
        for name in ("cost", "reasons", "terms", "n_steps"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        if how == "best_plan":  # the chosen trajectory without reading ``best`` first
            pa, pb = ev.best_plan(), fresh.best_plan()
            np.testing.assert_array_equal(pa.index, pb.index)
            np.testing.assert_array_equal(pa.traj, pb.traj)
        elif how != "rollout":
            cost = np.asarray(b.cost)
            expect = int(np.argmin(cost)) if np.isfinite(cost).any() else -1
            assert a.best == b.best == expect


def test_stale_results_do_not_redo_a_newer_argmin():
    """Reading ``best`` of an older result after a newer call must not overwrite the newer
    call's argmin (the deferred argmin runs only for the evaluator's latest pass)."""
    rng = np.random.default_rng(12)
    ev = BatchEvaluator(EvalConfig(), device="cpu", shape="rows")
    ev.set_problem(random_problem(rng, n_obs=4))
    pool = random_candidates(rng, 40)
    old = ev.evaluate(pool[:30], output="numpy")
    new = ev.evaluate(pool[30:], output="numpy")
    expect = int(np.argmin(np.asarray(new.cost))) if np.isfinite(np.asarray(new.cost)).any() else -1
    assert new.best == expect
    old.best  # noqa: B018 (stale: launches nothing)
    assert int(ev.best_plan().index[0]) == (expect if expect >= 0 else -1)


def _three_problems(rng, grid: bool, n_obs: int, n_random: int) -> tuple:
    """(problems, (3, N, 3) candidates, their GridFactors or None): three random problems with
    the 5 x 5 x 5 grid (factorised) or n_random arbitrary candidates each."""
    probs = [random_problem(rng, n_obs=n_obs, t0=int(rng.integers(0, 10))) for _ in range(3)]
    if grid:
        g = SamplingGrid.uniform(5).candidates()
        return probs, np.stack([g] * 3), factorize(g)
    return probs, np.stack([random_candidates(rng, n_random) for _ in probs]), None


@pytest.mark.parametrize("device,shape", CONFIGS)
@pytest.mark.parametrize("grid", [False, True])
def test_best_plan_is_the_argmin_and_its_trajectory(device, shape, grid):
    probs, cand, factors = _three_problems(np.random.default_rng(21), grid, n_obs=5, n_random=80)
    ev = BatchEvaluator(EvalConfig(), device=device, shape=shape)
    ev.set_problems(probs)
    res = ev.evaluate(cand, factors=factors, output="numpy")
    cost = np.array(res.cost)
    bp = ev.best_plan()
    for p, prob in enumerate(probs):
        ref = evaluate_reference(prob, cand[p])
        assert bp.index[p] == res.best[p]
        # the feasible count of the summary row (counted on the device) = the oracle's
        assert bp.n_feasible[p] == int(np.isfinite(cost[p]).sum()) == int(np.isfinite(ref["cost"]).sum())
        if ref["best"] < 0:
            assert bp.index[p] == -1 and bp.trajectory(p) is None
            continue
        i = bp.index[p]
        assert np.isclose(ref["cost"][i], ref["cost"][ref["best"]], rtol=1e-4)
        assert bp.cost[p] == cost[p, i]
        np.testing.assert_allclose(bp.terms[p], np.asarray(res.terms)[:, p, i], rtol=1e-6)
        np.testing.assert_array_equal(bp.end_state[p], cand[p, i])
        k = ref["n_steps"][i]
        assert bp.n_steps[p] == k and np.all(bp.traj[p, k:] == 0)
        np.testing.assert_allclose(bp.trajectory(p), ref["traj"][i], rtol=1e-3, atol=2e-3)
    # the single-problem rollout (separate buffers) gives the same trajectory
    ev.set_problem(probs[0])
    res0 = ev.evaluate(cand[0], factors=factors)
    b0 = ev.best_plan()
    roll = ev.rollout(cand[0][res0.best][None])
    np.testing.assert_allclose(b0.trajectory(0), roll.traj[0, : roll.n_steps[0]], rtol=1e-5, atol=1e-5)


def test_candidates_on_the_wrong_problem_count_raise():
    ev = BatchEvaluator(EvalConfig())
    rng = np.random.default_rng(0)
    ev.set_problems([random_problem(rng) for _ in range(2)])
    with pytest.raises(ValueError, match="problems"):
        ev.evaluate(random_candidates(rng, 5)[None].repeat(3, 0))
    with pytest.raises(RuntimeError, match="evaluate first"):
        BatchEvaluator(EvalConfig()).best_plan()
    with pytest.raises(ValueError, match="shape"):
        BatchEvaluator(EvalConfig(), shape="tiles")


def test_graph_cycle_bookkeeping_on_cpu(monkeypatch):
    # The capture itself needs CUDA (tests/test_cuda.py compares it with eager results there).
    # Here the capture is replaced by re-running the issued work, which checks what the graph
    # path uploads and replays per call: same grid object (no upload), new samples (copied into
    # the graph's own buffer), a new shape (a new capture).
    ev = BatchEvaluator(EvalConfig(), cpu_threads=1)
    ref_ev = BatchEvaluator(EvalConfig(), cpu_threads=1)
    captures = []
    monkeypatch.setattr(ev, "_capture", lambda issue: captures.append(issue) or issue)
    ev.graph = True
    rng = np.random.default_rng(2)
    base = random_problem(rng)
    grid = SamplingGrid.uniform(5).candidates()
    factors = factorize(grid)
    for c in range(3):
        prob = PlanningProblem(base.path, base.obstacles, EgoState(20 + c, 8 - c, 0, 0.3 * c, 0, 0), 13.5, t0=c)
        for e in (ev, ref_ev):
            e.set_problem(prob)
        got, want = ev.evaluate(grid, factors=factors), ref_ev.evaluate(grid, factors=factors)
        np.testing.assert_array_equal(got.cost, want.cost)
        np.testing.assert_array_equal(ev.best_plan().traj, ref_ev.best_plan().traj)
    assert len(captures) == 1
    for n in (40, 40, 41):
        cand = random_candidates(rng, n)
        got, want = ev.evaluate(cand), ref_ev.evaluate(cand)
        np.testing.assert_array_equal(got.reasons, want.reasons)
        assert got.best == want.best
        np.testing.assert_array_equal(ev.best_plan().traj, ref_ev.best_plan().traj)
    assert len(captures) == 3  # 40 (once) and 41


@pytest.mark.parametrize("along_y", [False, True])
def test_sorted_obstacle_scan_equals_the_full_loop(along_y):
    """direct_rows (arbitrary samples, rows shape on the CPU) scans each step's obstacles sorted
    along one axis and stops early (kernels.frenet.obstacles_near); the results must be bit for
    bit those of the loop over every obstacle (``Obstacles.sorted = 0``), for costs, terms,
    rejection bits and trajectories, also for a batch of problems."""
    rng = np.random.default_rng(31 + along_y)
    probs = [crowded_problem(rng, along_y, t0) for t0 in (0, 5, 40)]
    ev = BatchEvaluator(EvalConfig(), device="cpu", shape="rows", cpu_threads=1)
    for problems in (probs[:1], probs):
        ev.set_problems(problems)
        assert ev._obs.sorted == 1
        cand = np.stack([rng.uniform(-2.5, 2.5, 400), rng.uniform(0, 16, 400), rng.uniform(1, 5, 400)], -1)
        cand = np.broadcast_to(cand.astype(np.float32), (len(problems), 400, 3)).copy()
        out = {}
        for flag in (1, 0):
            ev._obs.sorted = flag
            r = ev.evaluate(cand, traj=True)
            out[flag] = {k: np.array(getattr(r, k)) for k in ("cost", "reasons", "terms", "n_steps", "traj")}
        ev._obs.sorted = 1
        for k in out[0]:
            np.testing.assert_array_equal(out[1][k], out[0][k], err_msg=k)
        reasons = out[0]["reasons"]
        assert ((reasons & REJECT_COLLISION) != 0).mean() > 0.05  # collisions found
        assert (reasons == 0).any()  # and feasible candidates with a proximity term
        assert (out[0]["terms"][3][reasons == 0] > 0).all()


@pytest.mark.parametrize("list_cap", [8, 1])
def test_steps_shortlists_equal_the_full_obstacle_loop(list_cap):
    """The steps shape (CUDA's) scans per-point obstacle shortlists for large grid passes
    (``steps_shortlist_min``): bit for bit the results of its loop over every obstacle, also where
    a shortlist overflows its capacity (list_cap = 1: the point scans every obstacle), for a batch
    of crowded problems; and the same as the rows shape to float32 summation order."""
    _, _, out = shortlist_passes("cpu", list_cap, (("short", "steps", 0), ("full", "steps", 10 ** 9),
                                                   ("rows", "rows", 0), ("walk", "walk", 0)))
    for k in out["full"]:
        np.testing.assert_array_equal(out["short"][k], out["full"][k], err_msg=k)
        np.testing.assert_array_equal(out["walk"][k], out["full"][k], err_msg=k)
        if k in ("reasons", "n_steps", "best"):
            np.testing.assert_array_equal(out["rows"][k], out["full"][k], err_msg=k)
        else:
            fin = np.isfinite(out["full"][k])
            np.testing.assert_allclose(out["rows"][k][fin], out["full"][k][fin], rtol=2e-6, err_msg=k)
    reasons = out["full"]["reasons"]
    assert ((reasons & REJECT_COLLISION) != 0).mean() > 0.05 and (reasons == 0).any()
    assert (out["full"]["terms"][3][reasons == 0] > 0).all()  # proximity terms of feasible candidates


@pytest.mark.parametrize("shape", ["rows", "steps", "walk"])
def test_score_equals_evaluate_and_keeps_the_last_results(shape):
    """``score`` (FISS+'s small calls): the raw totals and rejection bits of ``evaluate(...,
    validate=False)`` bit for bit (the kernel's float32 sum of the terms = numpy's terms.sum(0)),
    for calls of changing size (the owned buffer grows), interleaved with evaluate / rollout calls,
    invalid rows marked REJECT_INVALID, a batch of problems (general path); and the results of the
    last ``evaluate`` stay valid (separate buffers)."""
    rng = np.random.default_rng(41)
    prob = random_problem(rng, n_obs=8, t0=2)
    pool = random_candidates(rng, 300)
    pool[17] = (np.nan, 3.0, 4.0)
    pool[18] = (0.5, 3.0, 7.0)  # T beyond max_horizon
    ev = BatchEvaluator(EvalConfig(), device="cpu", shape=shape, cpu_threads=1)
    ref = BatchEvaluator(EvalConfig(), device="cpu", shape=shape, cpu_threads=1)
    ev.set_problem(prob)
    ref.set_problem(prob)
    kept = ev.evaluate(pool[200:260], output="numpy")
    kept_cost = np.array(kept.cost)
    at = 0
    for k in (1, 7, 3, 12, 7, 40, 2, 6):
        rows = pool[at:at + k]
        at += k
        tot, rs = ev.score(rows)
        want = ref.evaluate(rows, validate=False, output="numpy")
        assert isinstance(tot, list) and isinstance(rs, list)
        np.testing.assert_array_equal(np.array(tot, np.float32), want.terms.sum(0))
        assert rs == want.reasons.tolist()
        if at % 2:
            ev.rollout(pool[250:252], validate=False)
    assert ev.score(pool[17:19])[1] == [REJECT_INVALID, REJECT_INVALID]
    np.testing.assert_array_equal(kept.cost, kept_cost)  # untouched by the score calls
    kept.best  # noqa: B018 (the deferred argmin of the kept pass still runs on its own buffers)
    assert kept.best == (int(np.argmin(kept_cost)) if np.isfinite(kept_cost).any() else -1)
    # several problems: the general path, problem-major rows
    probs = [prob, random_problem(rng, n_obs=3, t0=0)]
    ev.set_problems(probs)
    ref.set_problems(probs)
    rows = np.stack([pool[:5], pool[5:10]])
    tot, rs = ev.score(rows)
    want = ref.evaluate(rows, validate=False, output="numpy")
    np.testing.assert_array_equal(np.array(tot, np.float32), want.terms.sum(-2).reshape(-1))
    assert rs == want.reasons.reshape(-1).tolist()
    with pytest.raises(ValueError, match="N = 0"):
        ev.set_problem(prob)
        ev.score(pool[:0])


@pytest.mark.parametrize("ties", [False, True])
def test_parallel_argmin_equals_the_serial_one(ties):
    """The rows shape's argmin on a GPU (``launch_parallel_argmin``: reset, atomic min and count
    over the candidates, then the lowest index of the minimum) against best_rows' serial scan
    (the CPU's), run here on the CPU on the same costs (``helpers.argmin_pair``; the CUDA check
    runs it on the GPU)."""
    argmin_pair("cpu", ties)


@pytest.mark.parametrize("grid", [False, True])
def test_chosen_plan_from_the_tables_equals_the_recomputed_one(grid):
    """After a steps-shape pass the chosen trajectory is read from the pass's own profile tables;
    after a rows-shape pass it is recomputed from the end state with the same functions.  On the
    CPU the two are bit for bit the same, for grid (factorised) and arbitrary candidates, with
    short horizons and invalid rows among them."""
    probs, cand, factors = _three_problems(np.random.default_rng(31), grid, n_obs=4, n_random=60)
    if not grid:
        cand[:, :5, 2] = 0.35  # 4-point plans
        cand[1, 7] = np.nan
    plans = {}
    for shape in ("steps", "rows"):
        ev = BatchEvaluator(EvalConfig(), device="cpu", shape=shape, cpu_threads=1)
        ev.set_problems(probs)
        ev.evaluate(cand, factors=factors, validate=False)
        plans[shape] = ev.best_plan()
    np.testing.assert_array_equal(plans["steps"].index, plans["rows"].index)
    assert (plans["rows"].index >= 0).all()
    np.testing.assert_array_equal(plans["steps"].traj, plans["rows"].traj)


def test_thread_order_does_not_change_results():
    """Grid passes in longitudinal-row-major thread order (CUDA's default for the rows shape and
    shortlisted steps passes, ``BatchEvaluator.order_for``) give the natural order's results bit
    for bit, on the CPU (``helpers.order_pair``; the CUDA check runs the same on the GPU)."""
    order_pair("cpu")


def test_best_readback_is_validated():
    ev = BatchEvaluator(EvalConfig(), device="cpu")
    assert ev.best_readback == "mapped" and not ev._mapped_best()  # the CPU reads its own buffers
    ev.best_readback = "copy"
    assert ev.best_readback == "copy"
    with pytest.raises(ValueError, match="best_readback must be"):
        ev.best_readback = "pinned"


def test_order_is_validated_and_auto_is_natural_on_the_cpu():
    with pytest.raises(ValueError, match="order must be one of"):
        BatchEvaluator(EvalConfig(), device="cpu", order="sorted")
    ev = BatchEvaluator(EvalConfig(), device="cpu")
    assert ev.order_for("rows") == "natural" and ev.order_for("steps") == "natural"


@pytest.mark.parametrize("device,shape", CONFIGS)
@pytest.mark.parametrize("grid", [False, True])
def test_s_max_holds_the_front_before_the_map_end(device, shape, grid):
    """PlanningProblem.s_max (the mapped road's end while a goal is still to come): a plan whose
    footprint front (s + length / 2) passes s_max + road_tolerance at some point is off road,
    in every launch shape, grid or not, as in the float64 oracle; s_max = inf changes nothing."""
    from dataclasses import replace

    from warp_sp.core.containers import REJECT_OFF_ROAD
    path = straight_path(300.0)
    cfg = EvalConfig()
    base = PlanningProblem(path, ObstaclePrediction.empty(100), EgoState(s=20, s_d=8, s_dd=0, d=0, d_d=0, d_dd=0),
                           v_target=13.5)
    cand = SamplingGrid.uniform(6).candidates()
    ev = BatchEvaluator(cfg, device=device, shape=shape)
    for s_max in (math.inf, 45.0, 60.0):
        prob = replace(base, s_max=s_max)
        ev.set_problem(prob)
        res = ev.evaluate(cand, factors=factorize(cand) if grid else None, traj=True, output="numpy")
        ref = evaluate_reference(prob, cand)
        np.testing.assert_array_equal(np.asarray(res.reasons), ref["reasons"])
        # by hand: the front at the plan's farthest point against s_max + tolerance
        front = np.array([res.traj[i, :res.n_steps[i], TRAJ["s"]].max() for i in range(len(cand))]) + 0.5 * cfg.vehicle.length
        expect = front > s_max + cfg.road_tolerance
        assert np.array_equal((np.asarray(res.reasons) & REJECT_OFF_ROAD) != 0, expect)
        if math.isfinite(s_max):
            assert 0 < expect.sum() < len(cand)  # some plans stop in time, some do not
        else:
            assert not expect.any()


def test_candidate_stats_kernel_hand_computed():
    """The device-side input check of NumPy batches on CUDA (kernels.frenet.candidate_stats), run
    on the CPU: finite flag, min and max T of the rows it is given."""
    import kernels.frenet as KF
    init_warp()
    c = np.array([[0.0, 5.0, 3.5], [1.0, 2.0, 4.5], [0.0, 1.0, 3.25]], np.float32)
    for rows, want in ((c, (1.0, 3.25, 4.5)), (np.vstack([c, [[np.inf, 0.0, 4.0]]]).astype(np.float32), (0.0, 3.25, 4.5))):
        stats = wp.array(np.array([1.0, 3.0e38, -3.0e38], np.float32), dtype=float, device="cpu")
        KF.launch_candidate_stats(len(rows), wp.array(rows, dtype=float, device="cpu"), stats, device=wp.get_device("cpu"))
        np.testing.assert_array_equal(stats.numpy(), np.array(want, np.float32))
