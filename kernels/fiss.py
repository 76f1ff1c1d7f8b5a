"""The FISS+ grid search as one Warp kernel (``warp_sp.planners.fiss``), and its host launcher.

One thread runs the whole best-first local search of one problem over the N cells of a
(d_f, s_d_f, T) grid, as ``warp_sp.planners.fiss.FissPlusPlanner`` describes it: generate the centre's new
axis neighbours, step to the cheapest frontier cell not dearer than its centre, validate the
cheapest generated cell, restart from the cheapest estimate where nothing is left.  "Generating" a
cell is ``kernels.frenet.direct_row`` on row ``cell`` of the evaluator's pass, so each cell's
results (cost terms, raw total, rejection bits) land in row ``cell`` of ``Outputs``, with the same
values as a ``BatchEvaluator.score`` of that row where ``score`` runs direct_row too (the CPU; on
CUDA the rows shape).  The heaps order (key, cell) pairs lexicographically, as Python's
``heapq`` orders (cost, cell) tuples, so the search visits the cells in the same order as the
steps form, ``warp_sp.planners.fiss.FissPlusPlanner._search_steps`` (``tests/test_fiss_kernel.py``).

In one launch a search needs no host round trip per step: on the CPU the Python form spent ~7 us
of launch and bookkeeping per search step (17 steps in a first FISS+-1000 cycle on the benchmark
road), next to ~3.6 us per generated cell.
"""
from __future__ import annotations

import warp as wp

from .frenet import EgoDiscs, Layout, Limits, Obstacles, Outputs, Road, Starts, Weights, _launch, direct_row

wp.set_module_options({"enable_backward": False})  # forward only (module options are per module)

#: stats written by fiss_search: best cell (-1: none feasible), evaluator-call equivalents (search
#: steps that generated cells), cells generated, cells validated, outer iterations, feasible cells
N_STATS = 6
N_NEIGHBOURS = 6


@wp.struct
class Search:
    """The search of one problem over N grid cells (buffers allocated once, per planner)."""

    nbrs: wp.array2d(dtype=int)  # (N, 6) the cell's axis neighbours (those inside the grid first), then -1
    est: wp.array(dtype=wp.float64)  # (N,) estimated cost (with the history term) of the cycle
    gen: wp.array(dtype=int)  # (N,) 1: generated this cycle (cleared by the kernel)
    key: wp.array(dtype=float)  # (N,) raw total of a generated cell, NaN -> inf (the heaps' key)
    cand_key: wp.array(dtype=float)  # (N,) heap of the generated cells not yet validated
    cand_cell: wp.array(dtype=int)
    front_key: wp.array(dtype=float)  # (N,) heap of the local search's frontier
    front_cell: wp.array(dtype=int)
    stats: wp.array(dtype=int)  # (N_STATS,)


@wp.func
def before(k1: float, c1: int, k2: float, c2: int) -> bool:
    """(k1, c1) < (k2, c2) lexicographically (keys are never NaN)."""
    return k1 < k2 or (k1 == k2 and c1 < c2)


@wp.func
def heap_push(keys: wp.array(dtype=float), cells: wp.array(dtype=int), size: int, k: float, c: int) -> int:
    """Push (k, c) onto the binary min-heap of ``size`` entries; returns the new size."""
    j = size
    moving = int(1)
    while j > 0 and moving == 1:
        up = (j - 1) // 2
        if before(k, c, keys[up], cells[up]):
            keys[j] = keys[up]
            cells[j] = cells[up]
            j = up
        else:
            moving = 0
    keys[j] = k
    cells[j] = c
    return size + 1


@wp.func
def heap_pop(keys: wp.array(dtype=float), cells: wp.array(dtype=int), size: int) -> int:
    """Remove the top (read keys[0], cells[0] first) of a heap of ``size`` >= 1 entries; returns
    the new size."""
    n = size - 1
    k = keys[n]
    c = cells[n]
    j = int(0)
    moving = int(1)
    while 2 * j + 1 < n and moving == 1:
        m = 2 * j + 1
        if m + 1 < n and before(keys[m + 1], cells[m + 1], keys[m], cells[m]):
            m = m + 1
        if before(keys[m], cells[m], k, c):
            keys[j] = keys[m]
            cells[j] = cells[m]
            j = m
        else:
            moving = 0
    if n > 0:
        keys[j] = k
        cells[j] = c
    return n


@wp.func
def generate(lay: Layout, st: Starts, road: Road, obs: Obstacles, ego: EgoDiscs, lim: Limits, w: Weights,
             out: Outputs, s: Search, cell: int) -> float:
    """Evaluate grid cell ``cell`` (row ``cell`` of the pass) and mark it generated; returns its key."""
    direct_row(lay, st, road, obs, ego, lim, w, out, cell)
    k = out.total[cell]
    if k != k:  # NaN: last in every order, as the Python search's guard makes it
        k = wp.inf
    s.key[cell] = k
    s.gen[cell] = 1
    return k


@wp.kernel
def fiss_search(lay: Layout, st: Starts, road: Road, obs: Obstacles, ego: EgoDiscs, lim: Limits, w: Weights,
                out: Outputs, s: Search, n_cells: int):
    """The FISS+ search of problem 0 over lay.cand's n_cells grid cells (one thread); writes
    s.stats and, for every generated cell, row ``cell`` of ``out``."""
    n = n_cells
    for i in range(n):
        s.gen[i] = 0
    n_cand = int(0)
    n_front = int(0)
    calls = int(0)
    n_gen = int(0)
    n_valid = int(0)
    n_outer = int(0)
    n_feas = int(0)
    best = int(-1)
    done = int(0)
    while done == 0:
        n_outer = n_outer + 1
        start = int(-1)
        if n_cand > 0:  # restart from the cheapest generated cell not yet validated
            start = s.cand_cell[0]
        elif n_gen >= n:
            done = 1
        else:  # the cheapest estimate among the cells not generated (ties: the last)
            lowest = wp.float64(wp.inf)
            for i in range(n):
                if s.gen[i] == 0 and s.est[i] <= lowest:
                    lowest = s.est[i]
                    start = i
        if done == 0:
            centre = start
            searching = int(1)
            while searching == 1:
                made = int(0)
                cc = float(0.0)
                for q in range(N_NEIGHBOURS + 1):  # q = 0: the centre, if new; then its axis neighbours
                    j = centre
                    if q > 0:
                        j = s.nbrs[centre, q - 1]
                    if j >= 0:
                        if s.gen[j] == 0:  # (one call site of generate: its code is inlined once)
                            kj = generate(lay, st, road, obs, ego, lim, w, out, s, j)
                            n_cand = heap_push(s.cand_key, s.cand_cell, n_cand, kj, j)
                            made = made + 1
                            if out.reasons[j] == 0:
                                n_feas = n_feas + 1
                            if q > 0 and kj <= cc:
                                n_front = heap_push(s.front_key, s.front_cell, n_front, kj, j)
                    if q == 0:
                        cc = s.key[centre]
                if made > 0:
                    calls = calls + 1
                    n_gen = n_gen + made
                if n_front == 0:
                    searching = 0
                else:
                    centre = s.front_cell[0]
                    n_front = heap_pop(s.front_key, s.front_cell, n_front)
            if n_cand == 0:
                done = 1
            else:  # validate the cheapest generated cell
                cell = s.cand_cell[0]
                n_cand = heap_pop(s.cand_key, s.cand_cell, n_cand)
                n_valid = n_valid + 1
                if out.reasons[cell] == 0:
                    best = cell
                    done = 1
    s.stats[0] = best
    s.stats[1] = calls
    s.stats[2] = n_gen
    s.stats[3] = n_valid
    s.stats[4] = n_outer
    s.stats[5] = n_feas


def launch_fiss_search(n_cells, lay, st, road, obs, ego, lim, w, out, s, *, device, cache=None):
    """Writes s.stats, s.gen, s.key, the heaps, and row ``cell`` of ``out`` for every generated cell."""
    _launch(fiss_search, 1, [lay, st, road, obs, ego, lim, w, out, s, n_cells], device, cache)
