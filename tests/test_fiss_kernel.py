"""FISS+'s two search forms (warp_sp.fiss.SEARCHES): the search kernel (kernels.fiss.fiss_search,
the CPU default) against the search written in Python over ``BatchEvaluator.score`` (one call per
step, the CUDA default, and the form warp_sp.fiss had before the kernel): the same cells generated, in the same search steps, the same restarts, validations
and result, on random problems with obstacles, with and without history, and where nothing is
feasible."""
from __future__ import annotations

import numpy as np
import pytest

from warp_sp.containers import EgoState, ObstaclePrediction, PlanningProblem
from warp_sp.evaluator import BatchEvaluator
from warp_sp.fiss import make_fiss
from warp_sp.params import EvalConfig, PLANNING_WEIGHTS
from warp_sp.planning import PlanContext
from warp_sp.refpath import straight_path

from .helpers import kernel_search, python_search, random_problem


def _cases(rng, n: int):
    """Random problems with 0-12 obstacles on a curvy road (many with restarts: the cheapest cells
    collide), and a wall across a straight road (nothing feasible)."""
    for k in range(n):
        yield PlanContext(random_problem(rng, n_obs=int(rng.integers(0, 13)), t0=int(rng.integers(0, 5))), step=0)
    wall = ObstaclePrediction.static([[25.0, d, 0.0, 1.0, 1.0] for d in np.arange(-4.0, 4.5, 1.0)], 200)
    e = EgoState(s=10.0, s_d=10.0, s_dd=0.0, d=0.0, d_d=0.0, d_dd=0.0)
    yield PlanContext(PlanningProblem(straight_path(300.0), wall, e, 13.5, 0), step=0)


@pytest.mark.parametrize("n,weights", [(125, None), (1000, None), (216, PLANNING_WEIGHTS)])
def test_kernel_search_equals_python_search(n, weights):
    cfg = EvalConfig() if weights is None else EvalConfig(weights=weights)
    ev = BatchEvaluator(cfg, device="cpu", cpu_threads=1)
    p = make_fiss(n, ev)
    rng = np.random.default_rng(n)
    restarts = fails = 0
    for k, ctx in enumerate(_cases(rng, 14)):
        if k % 3 == 0:
            p.reset()
        ev.set_problem(ctx.problem)
        want = python_search(p, ev)
        got = kernel_search(p, ev)
        assert got == want, f"case {k}"
        restarts += want["n_outer"] > 1
        fails += want["best"] < 0
        if want["best"] >= 0:  # the next case starts from this history, as in a closed loop
            p._set_history(want["best"])
    assert restarts >= 2 and fails >= 1  # the restart and failure branches ran


def test_plan_uses_the_kernel_search_result():
    """plan()'s coarse cell, cost and counts are the kernel search's."""
    ev = BatchEvaluator(EvalConfig(), device="cpu", cpu_threads=1)
    p = make_fiss(1000, ev)
    rng = np.random.default_rng(3)
    for ctx in list(_cases(rng, 4))[:4]:
        p.reset()
        ev.set_problem(ctx.problem)
        want = python_search(p, ev)
        r = p.plan(ctx)
        assert r.success == (want["best"] >= 0)
        if r.success:
            assert r.info["coarse_cell"] == want["best"] and r.info["coarse_cost"] == want["cost"][want["best"]]
            assert r.info["n_cells_generated"] == want["n_gen"] and r.info["n_outer_iters"] == want["n_outer"]


def test_search_option():
    ev = BatchEvaluator(EvalConfig(), device="cpu", cpu_threads=1)
    assert make_fiss(125, ev).search == "kernel" and make_fiss(125, ev, search="steps").search == "steps"
    with pytest.raises(ValueError, match="search must be one of"):
        make_fiss(125, ev, search="gpu")


def test_steps_search_plans_the_same_as_the_kernel():
    """Whole plan() calls, search="steps" against search="kernel": the same plans, bit for bit."""
    ev = BatchEvaluator(EvalConfig(), device="cpu", cpu_threads=1)
    a, b = make_fiss(216, ev), make_fiss(216, ev, search="steps")
    rng = np.random.default_rng(8)
    for ctx in _cases(rng, 6):
        ra, rb = a.plan(ctx), b.plan(ctx)  # (history carried along in both)
        assert ra.success == rb.success
        if ra.success:
            np.testing.assert_array_equal(ra.trajectory, rb.trajectory)
            assert ra.cost == rb.cost and ra.n_evaluated == rb.n_evaluated
            assert ra.info["n_search_steps"] == rb.info["n_search_steps"] == rb.info["n_calls"] - (
                ra.info["n_calls"] - 1)
