"""Argmin and readback: the sub-steps (``@wp.func``) of the per-problem lowest cost and the feasible
count (lanes of 32-bit atomics).  Functions only; the argmin kernels are ``kernels.frenet``'s.
"""
from __future__ import annotations

import warp as wp

from .structs import FEAS_LANES, Outputs

wp.set_module_options({"enable_backward": False})  # forward only: no adjoint code to compile

@wp.func
def note_cost(out: Outputs, p: int, tid: int, c: float):
    """Count a feasible cost of problem p and lower the problem's lowest cost to it, both in lane
    tid % FEAS_LANES (32-bit atomics; a plain read first, so most candidates skip the atomic min).
    Atomics on one address run one after the other: one counter per problem cost 2.5 ms of a
    256 x 19040 batch on an H100, and one minimum per problem meets 19 040 atomic mins at once
    right after the reset; in lanes, the 32 threads of a warp never share an address."""
    if c < wp.inf:
        lane = tid % FEAS_LANES
        wp.atomic_add(out.n_feas, p, lane, 1)
        if c < out.best_cost[p, lane]:
            wp.atomic_min(out.best_cost, p, lane, c)


@wp.func
def lowest_cost(out: Outputs, p: int) -> float:
    """Problem p's lowest feasible cost: the minimum over its lanes (inf if none).  Eight lanes'
    loads per iteration (a fixed loop of 4, unrolled), so one thread does not wait for 32 loads
    one after the other."""
    best = float(wp.inf)
    for j in range(0, FEAS_LANES, 8):
        c0 = out.best_cost[p, j]
        c1 = out.best_cost[p, j + 1]
        c2 = out.best_cost[p, j + 2]
        c3 = out.best_cost[p, j + 3]
        c4 = out.best_cost[p, j + 4]
        c5 = out.best_cost[p, j + 5]
        c6 = out.best_cost[p, j + 6]
        c7 = out.best_cost[p, j + 7]
        best = wp.min(best, wp.min(wp.min(wp.min(c0, c1), wp.min(c2, c3)), wp.min(wp.min(c4, c5), wp.min(c6, c7))))
    return best


@wp.func
def feasible_count(out: Outputs, p: int) -> int:
    """Problem p's feasible candidates: the sum of its lanes, loaded as in ``lowest_cost``."""
    n = int(0)
    for j in range(0, FEAS_LANES, 8):
        n0 = out.n_feas[p, j]
        n1 = out.n_feas[p, j + 1]
        n2 = out.n_feas[p, j + 2]
        n3 = out.n_feas[p, j + 3]
        n4 = out.n_feas[p, j + 4]
        n5 = out.n_feas[p, j + 5]
        n6 = out.n_feas[p, j + 6]
        n7 = out.n_feas[p, j + 7]
        n = n + n0 + n1 + n2 + n3 + n4 + n5 + n6 + n7
    return n
