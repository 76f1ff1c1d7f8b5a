"""FISS+'s two search forms (warp_sp.planners.fiss.SEARCHES): the search kernel (kernels.fiss.fiss_search,
the CPU default) against the search written in Python over ``BatchEvaluator.score`` (one call per
step, the CUDA default, and the form warp_sp.planners.fiss had before the kernel): the same cells
generated, in the same search steps, the same restarts, validations and result, on random
problems with obstacles, with and without history, with many equal costs, and where nothing is
feasible; and the kernel's heaps against heapq."""
from __future__ import annotations

import heapq

import numpy as np
import pytest
import warp as wp

import kernels.fiss as KS

from warp_sp.core.containers import EgoState, ObstaclePrediction, PlanningProblem
from warp_sp.core.evaluator import BatchEvaluator, init_warp
from warp_sp.planners.fiss import make_fiss
from warp_sp.core.params import CostWeights, EvalConfig, PLANNING_WEIGHTS
from warp_sp.planners.base import PlanContext
from warp_sp.core.refpath import straight_path

from .helpers import kernel_search, python_search, random_problem

init_warp()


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


def test_ties_are_broken_as_in_the_python_search():
    """Without the cost terms that vary continuously (only the horizon term, then none at all),
    thousands of cells share a cost: the kernel's heaps must break those ties by cell index, as
    Python's heapq does for (cost, cell) tuples."""
    for weights in (CostWeights(w_v=0.0, w_a=0.0, w_j=0.0, w_d=0.0, w_lc=0.0),
                    CostWeights(w_v=0.0, w_a=0.0, w_j=0.0, w_d=0.0, w_lc=0.0, w_t=0.0)):
        ev = BatchEvaluator(EvalConfig(weights=weights), device="cpu", cpu_threads=1)
        p = make_fiss(216, ev)
        rng = np.random.default_rng(2)
        ties = 0
        for k, ctx in enumerate(_cases(rng, 5)):
            ev.set_problem(ctx.problem)
            want = python_search(p, ev)
            assert kernel_search(p, ev) == want, f"case {k}"
            costs = list(want["cost"].values())
            ties += len(costs) - len(set(costs))
            if want["best"] >= 0:
                p._set_history(want["best"])
        assert ties > 100


@wp.kernel
def _heap_ops(op: wp.array(dtype=int), k_in: wp.array(dtype=float), c_in: wp.array(dtype=int),
              keys: wp.array(dtype=float), cells: wp.array(dtype=int), k_out: wp.array(dtype=float),
              c_out: wp.array(dtype=int)):
    """op[i] = 1: push (k_in[i], c_in[i]); 0: pop into k_out / c_out (in order)."""
    size = int(0)
    n_out = int(0)
    for i in range(op.shape[0]):
        if op[i] == 1:
            size = KS.heap_push(keys, cells, size, k_in[i], c_in[i])
        elif size > 0:
            k_out[n_out] = keys[0]
            c_out[n_out] = cells[0]
            n_out = n_out + 1
            size = KS.heap_pop(keys, cells, size)


def test_heaps_pop_in_heapq_order():
    """Random pushes and pops with many equal keys (and inf): the same pops as heapq on tuples."""
    rng = np.random.default_rng(0)
    for trial in range(20):
        n = 200
        op = (rng.random(n) < 0.6).astype(np.int32)
        keys = rng.choice(np.array([0.0, 0.5, 1.0, 2.0, np.inf], np.float32), n)
        cells = rng.permutation(n).astype(np.int32)
        want, heap = [], []
        for o, k, c in zip(op, keys, cells):
            if o:
                heapq.heappush(heap, (float(k), int(c)))
            elif heap:
                want.append(heapq.heappop(heap))
        arrays = [wp.array(op, dtype=int), wp.array(keys, dtype=float), wp.array(cells, dtype=int),
                  wp.zeros(n, dtype=float), wp.zeros(n, dtype=int), wp.zeros(n, dtype=float), wp.zeros(n, dtype=int)]
        wp.launch(_heap_ops, dim=1, inputs=arrays, device="cpu")
        got = list(zip(arrays[5].numpy()[: len(want)].tolist(), arrays[6].numpy()[: len(want)].tolist()))
        assert got == want, trial
