"""FISS+ (Sun et al., IROS 2023) on the shared batched evaluator.

A best-first local search over the (d_f, s_d_f, T) grid that generates (polynomials + true
cost) only the cells it visits, validates them lazily in cost order, and refines the accepted
cell by a projected gradient step in the continuous end state.  Follows the authors' public code
(SS47816/fiss_plus_planner, ``fiss_planner.py`` and ``fiss_plus_planner.py``; see
``method-notes.md`` §2.2) with these project choices:

* trajectories, feasibility, disc collision and cost all come from the same
  ``BatchEvaluator`` as FOP; "generating" a cell = one evaluator row, whose raw total cost
  (sum of the cost terms, finite also for infeasible rows) goes into the heaps, and whose
  feasibility bits are only *looked at* when the cell is popped for validation;
* the search has two forms with the same cells, steps and result (``SEARCHES``): on the CPU one
  launch of ``kernels.fiss.fiss_search`` runs the whole search in one thread (a cell is a
  ``kernels.frenet.direct_row`` of the evaluator's ``rows_pass``), on CUDA, where one thread is
  slow, each search step is one ``BatchEvaluator.score`` call of the centre's six axis neighbours
  (plus the centre if new); each refinement iteration is one ``score`` call of up to 7 end
  states (raw totals and rejection bits as lists, the same numbers as ``evaluate``);
* the estimate's speed range is the grid's ``v_range`` (the authors use the target speed as
  the highest sampled speed; this project's grids are fixed).

Refinement points: with ``refine_final_point=True`` (default, as in the authors' code) the
stepped point x_k of iteration k is evaluated together with iteration k+1's six probes, and the
last one in a final call, so 6 + 7 + 7 + 1 = 21 end states in 4 calls for 3 iterations
(the coarse point itself is known and not re-evaluated).  That final call is a roll-out (with
the trajectory) of two rows: the last point and the one other plan that can still be chosen (the
first feasible point so far in cost order within the coarse cost, else the coarse plan), so plan()
makes no separate roll-out call.  With ``refine_final_point=False``
each iteration evaluates x and its six probes in one 7-row call (3 calls, 21 rows; the first
row repeats the coarse plan and the last step is never evaluated).
"""
from __future__ import annotations

import heapq
import math
import time
from typing import Optional

import numpy as np
import warp as wp

import kernels.fiss as KS
import kernels.frenet as KF

from ..core.evaluator import BatchEvaluator
from ..core.params import SamplingGrid
from .base import PlanContext, PlanResult
from .options import PlannerOptions

_INF = float("inf")

#: the two forms of the coarse search: the same cells, steps and result where ``score`` evaluates a
#: row as the kernel does (on the CPU; on CUDA with ``shape="rows"``), tests/test_fiss_kernel.py
SEARCHES = {
    "auto": "kernel on the CPU, steps on CUDA",
    "kernel": "one launch of kernels.fiss.fiss_search: one thread runs the whole search (on the CPU no "
              "launch and bookkeeping per step; on a GPU one thread is slow: the first FISS+-1000 cycle of "
              "the benchmark road took 13.3 ms on an H200, and 4.97 ms with steps on an H100)",
    "steps": "one BatchEvaluator.score call per search step, from Python",
}


class FissPlusPlanner:
    """FISS+ over a ``SamplingGrid`` (follows ``warp_sp.planners.base.Planner``).

    grid: the coarse (d_f, s_d_f, T) grid (the paper: 5 x 5 x 5); evaluator: the shared
    ``BatchEvaluator``; refine_iters: gradient refinement iterations (0 = no refinement);
    history_weight: weight of the history heuristic (10 in the authors' code).
    """

    def __init__(self, grid: SamplingGrid, evaluator: BatchEvaluator, refine_iters: int = 3,
                 history_weight: float = 10.0, name: Optional[str] = None, refine_final_point: bool = True,
                 search: str = "auto"):
        if not isinstance(grid, SamplingGrid):
            raise TypeError("FissPlusPlanner needs a SamplingGrid")
        if not isinstance(evaluator, BatchEvaluator):
            raise TypeError("FissPlusPlanner needs a BatchEvaluator")
        if not (isinstance(refine_iters, int) and refine_iters >= 0):
            raise ValueError(f"refine_iters must be an int >= 0, got {refine_iters!r}")
        if search not in SEARCHES:
            raise ValueError(f"search must be one of {tuple(SEARCHES)}, got {search!r}")
        if not (math.isfinite(history_weight) and history_weight >= 0):
            raise ValueError(f"history_weight must be finite and >= 0, got {history_weight!r}")
        self.grid = grid
        self.evaluator = evaluator
        self.refine_iters = refine_iters
        self.history_weight = float(history_weight)
        self.refine_final_point = bool(refine_final_point)
        if search == "auto":
            search = "kernel" if evaluator.device.is_cpu else "steps"
        self.search = search
        self.name = name or f"FISS+-{grid.size}"
        n_d, n_v, n_t = self.sizes = (grid.n_d, grid.n_v, grid.n_t)
        self.n = grid.size
        self.candidates = np.ascontiguousarray(grid.candidates(), dtype=np.float32)  # (N, 3)
        self.index3 = np.stack(np.unravel_index(np.arange(self.n), self.sizes), axis=1)  # (N, 3) int
        self._index3_tuples = [tuple(int(v) for v in i3) for i3 in self.index3]
        # Estimated cost without history (authors' sample_end_frenet_states).
        (d_lo, d_hi), (v_lo, v_hi), (t_lo, t_hi) = grid.d_range, grid.v_range, grid.t_range
        c = self.candidates.astype(np.float64)
        lat_norm = max(d_lo * d_lo, d_hi * d_hi) or 1.0
        v_norm = (v_hi - v_lo) ** 2 or 1.0
        t_span = (t_hi - t_lo) or 1.0
        self.estimate_base = (c[:, 0] ** 2 / lat_norm + (v_hi - c[:, 1]) ** 2 / v_norm
                              + (1.0 - (c[:, 2] - t_lo) / t_span))
        self._hist_norm = float(n_d * n_d + n_v * n_v + n_t * n_t)
        # Axis neighbours (+-1 per dimension), as Python lists for cheap scalar access.
        nbrs = []
        for i in range(self.n):
            i3 = self.index3[i]
            row = []
            for dim in range(3):
                for step in (-1, 1):
                    j3 = i3.copy()
                    j3[dim] += step
                    if 0 <= j3[dim] < self.sizes[dim]:
                        row.append(int(np.ravel_multi_index(tuple(j3), self.sizes)))
            nbrs.append(tuple(row))
        self.neighbours = nbrs
        self._lower = grid.lower.astype(np.float64)
        self._upper = grid.upper.astype(np.float64)
        self._steps = grid.steps.astype(np.float64)
        self._buf = np.empty((7, 3), np.float32)  # rows of one refinement call
        # Every row plan() evaluates is a grid cell or a point clipped to the grid box, so checking
        # the cells and the box corners once here lets each call skip the evaluator's validation.
        evaluator.check_candidates(np.concatenate([self.candidates, np.stack([self._lower, self._upper])]))
        # history term: squared index offsets per dimension, (n, n) tables (see _set_history)
        self._offset2 = [(np.arange(m)[:, None] - np.arange(m)[None, :]) ** 2 for m in self.sizes]
        self.prev_cell: Optional[int] = None
        self._picked_roll = None  # (roll-out, row) of the plan, from _refine's final call (see _refine)
        self._search = None  # the search kernel's buffers (search="kernel")
        self._est_host = None
        self._last_costs: dict = {}
        if self.search == "kernel":
            self._make_search(evaluator.device)
        self.reset()

    # -- state ------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the history cell (next cycle is a first cycle)."""
        self.prev_cell = None
        self._set_estimate(self.estimate_base.copy())

    def estimate(self) -> np.ndarray:
        """(N,) estimated cost of every cell for the next cycle (incl. the history term)."""
        return self._estimate.copy()

    def _set_estimate(self, est: np.ndarray) -> None:
        self._estimate = est
        if self._est_host is not None:  # CPU: the search kernel reads this memory
            self._est_host[:] = est
        elif self._search is not None:
            self._search.est.assign(est)

    def _set_history(self, cell: int) -> None:
        if cell != self.prev_cell:
            self.prev_cell = cell
            # d2 = sum over dimensions of (index - index of cell)^2, as the int array
            # ((index3 - index3[cell]) ** 2).sum(1), built from the per-dimension tables
            i, j, k = np.unravel_index(cell, self.sizes)
            od, ov, ot = self._offset2
            d2 = (od[i][:, None, None] + ov[j][None, :, None] + ot[k][None, None, :]).reshape(-1)
            self._set_estimate(self.estimate_base + self.history_weight * d2 / self._hist_norm)

    def _make_search(self, device) -> None:
        """The search kernel's buffers (kernels.fiss.Search), allocated once."""
        N = self.n
        nb = np.full((N, KS.N_NEIGHBOURS), -1, np.int32)
        for i, row in enumerate(self.neighbours):
            nb[i, : len(row)] = row
        s = KS.Search()
        s.nbrs = wp.array(nb, dtype=int, device=device)
        s.est = wp.zeros(N, dtype=wp.float64, device=device)
        s.gen = wp.zeros(N, dtype=int, device=device)
        s.key = wp.zeros(N, dtype=float, device=device)
        s.cand_key = wp.zeros(N, dtype=float, device=device)
        s.cand_cell = wp.zeros(N, dtype=int, device=device)
        s.front_key = wp.zeros(N, dtype=float, device=device)
        s.front_cell = wp.zeros(N, dtype=int, device=device)
        s.stats = wp.zeros(KS.N_STATS, dtype=int, device=device)
        self._search = s
        cpu = wp.get_device(device).is_cpu
        self._est_host = s.est.numpy() if cpu else None  # views of the CPU arrays (no copies)
        self._stats_host = s.stats.numpy() if cpu else None
        self._key_host = s.key.numpy() if cpu else None
        self._launches = KF.LaunchCache()

    # -- planning -----------------------------------------------------------------------------
    def plan(self, ctx: PlanContext) -> PlanResult:
        ev = self.evaluator
        timings: dict = {}
        # 1. the problem
        t_start = time.perf_counter()
        ev.set_problem(ctx.problem)
        timings["setup"] = time.perf_counter() - t_start

        # 2. the coarse search (kernels.fiss on the CPU, one score call per step on CUDA: see SEARCHES)
        t = time.perf_counter()
        if self.search == "kernel":
            best, n_steps, n_gen, n_valid, n_outer, n_feas, coarse_cost = self._search_kernel()
            n_calls = 1
        else:
            best, n_steps, n_gen, n_valid, n_outer, n_feas, coarse_cost = self._search_steps()
            n_calls = n_steps
        timings["search"] = time.perf_counter() - t
        # n_calls: evaluator launches of plan(); n_search_steps: the search's steps that generated cells
        info = {"n_calls": n_calls, "n_search_steps": n_steps, "n_cells_generated": n_gen, "n_outer_iters": n_outer,
                "refined": False, "n_refine_points": 0}
        if best < 0:
            timings["total"] = time.perf_counter() - t_start
            return PlanResult(success=False, n_evaluated=n_gen, n_validated=n_valid, n_feasible=n_feas,
                              timings=timings, info=info)
        self._set_history(best)
        end = self.candidates[best].astype(np.float64)
        info.update(coarse_cell=best, coarse_index=self._index3_tuples[best],
                    coarse_end_state=end.copy(), coarse_cost=coarse_cost)
        chosen_cost = coarse_cost

        # 3. the refinement of the coarse cell (FISS+)
        t = time.perf_counter()
        n_ref = 0
        roll, row = None, 0
        if self.refine_iters > 0:
            r_end, r_cost, n_ref, n_rcalls, n_rvalid, n_rfeas = self._refine(end, coarse_cost)
            n_calls += n_rcalls
            n_valid += n_rvalid
            n_feas += n_rfeas
            if r_end is not None:
                end, chosen_cost = r_end, r_cost
                info["refined"] = True
            if self._picked_roll is not None:
                roll, row = self._picked_roll
            self._picked_roll = None
        info["n_refine_points"] = n_ref
        timings["refine"] = time.perf_counter() - t

        # 4. the chosen plan's roll-out (separate buffers), unless the refinement's last call made it
        t = time.perf_counter()
        if roll is None:
            roll = ev.rollout(end[None].astype(np.float32), validate=False)  # inside the checked box
            n_calls += 1
        traj = np.asarray(roll.traj[row, : int(roll.n_steps[row])], dtype=np.float64)
        terms = np.asarray(roll.terms[:, row], dtype=np.float64)
        timings["rollout"] = time.perf_counter() - t
        timings["total"] = time.perf_counter() - t_start
        info["n_calls"] = n_calls
        return PlanResult(success=True, trajectory=traj, end_state=end, cost=float(chosen_cost), terms=terms,
                          n_evaluated=n_gen + n_ref, n_validated=n_valid, n_feasible=n_feas, timings=timings,
                          info=info)

    def _search_kernel(self) -> tuple:
        """The search as one launch of kernels.fiss.fiss_search: (best cell or -1, search steps,
        cells generated, validated, outer iterations, feasible, the best cell's raw total)."""
        ev = self.evaluator
        args = ev.rows_pass(self.candidates)  # grid cells, checked once in __init__
        KS.launch_fiss_search(self.n, *args, self._search, device=ev.device, cache=self._launches)
        if self._stats_host is not None:
            best, n_steps, n_gen, n_valid, n_outer, n_feas = self._stats_host.tolist()
            key = float(self._key_host[best]) if best >= 0 else _INF
        else:  # (copies; .numpy() waits for the kernel)
            best, n_steps, n_gen, n_valid, n_outer, n_feas = self._search.stats.numpy().tolist()
            key = float(self._search.key[best:best + 1].numpy()[0]) if best >= 0 else _INF
        return best, n_steps, n_gen, n_valid, n_outer, n_feas, key

    def _search_steps(self) -> tuple:
        """The same search with one ``score`` call per step (the six axis neighbours of a centre,
        and the centre if new, in one call), as kernels.fiss.fiss_search runs it: the same
        tuple.  ``_last_costs``: every generated cell's raw total (NaN -> inf), for the tests."""
        N = self.n
        cand = self.candidates
        nbrs = self.neighbours
        score = self.evaluator.score
        cost: dict = {}  # generated cell -> its raw total (in generation order)
        reason: dict = {}  # generated cell -> its rejection bits
        cands: list = []  # heap of (raw total, cell) of every generated cell not yet validated
        fresh: list = []  # (raw total, cell) generated since cands was last heapified
        frontier: list = []
        push, pop, heapify = heapq.heappush, heapq.heappop, heapq.heapify
        n_steps = n_gen = n_valid = n_outer = n_feas = 0
        best = -1
        self._last_costs = cost
        while True:
            n_outer += 1
            # initial guess / restart point
            if fresh:  # (the heap's pop order is the order of the (cost, cell) pairs alone)
                cands.extend(fresh)
                fresh.clear()
                heapify(cands)
            if not cands:
                if n_gen >= N:
                    break
                # argmin of the estimate over the cells not generated; ties -> the last, as in the authors' code
                est = self._estimate.copy()
                est[list(cost)] = _INF
                start = N - 1 - int(np.argmin(est[::-1]))
            else:
                start = cands[0][1]
            # local search: generate the centre's new axis neighbours (and the centre if new) in
            # one call, step to the cheapest frontier cell not above its centre
            centre = start
            while True:
                new = [j for j in nbrs[centre] if j not in cost]
                batch = new if centre in cost else [centre] + new
                if batch:
                    tot, rs = score(cand[batch])  # grid rows, checked once in __init__
                    n_steps += 1
                    n_gen += len(batch)
                    n_feas += rs.count(0)
                    st = sum(tot)
                    if st != st:  # NaN guard (a NaN cannot be ordered)
                        tot = [_INF if c != c else c for c in tot]
                    cost.update(zip(batch, tot))
                    reason.update(zip(batch, rs))
                    fresh.extend(zip(tot, batch))
                    cc = cost[centre]
                    for cj, j in zip(tot[len(batch) - len(new):], new):
                        if cj <= cc:
                            push(frontier, (cj, j))
                if not frontier:
                    break
                centre = pop(frontier)[1]
            # validation of the cheapest generated candidate
            if fresh:
                cands.extend(fresh)
                fresh.clear()
                heapify(cands)
            if not cands:
                break
            _, cell = pop(cands)
            n_valid += 1
            if reason[cell] == 0:
                best = cell
                break
        return best, n_steps, n_gen, n_valid, n_outer, n_feas, (cost[best] if best >= 0 else _INF)

    def _refine(self, x0: np.ndarray, coarse_cost: float):
        """Projected-gradient refinement around the coarse end state x0 (authors' refine_solution).

        Returns (end state or None, its cost, points generated, evaluator calls, validated, feasible).
        With ``refine_final_point`` the last point is evaluated by a roll-out (with its trajectory,
        the same scores as ``score``) whose second row is the plan chosen if the last point is not:
        ``_picked_roll`` = (that roll-out, the row of the returned plan, or of the coarse plan when
        None is returned), which plan() uses instead of rolling the plan out once more.

        The 3-vectors are Python floats (a handful of numpy calls per iteration cost more than the
        evaluator call itself); every operation is the float64 one numpy did before, in the
        same order, and the gradient norm is numpy's (``np.linalg.norm`` of a float64 vector is
        sqrt(g.dot(g))), so the results are bit-identical."""
        ev = self.evaluator
        lo0, lo1, lo2 = self._lower.tolist()
        hi0, hi1, hi2 = self._upper.tolist()
        flat = self._buf.reshape(-1)  # rows of one call, row-major (float32, as the evaluator sees them)
        coarse_row = [float(v) for v in x0]
        x0, x1, x2 = coarse_row
        r0, r1, r2 = self._steps.tolist()
        refined: list = []  # (cost, seq)
        points: list = []  # seq -> (row (3 floats, before the float32 cast), reasons)
        n_pts = n_calls = n_feas = 0
        final = self.refine_final_point
        final_roll = None
        self._picked_roll = None
        clip = _clip
        push = heapq.heappush

        def run(rows: list, roll: bool = False, extra: Optional[list] = None):
            # extra: one more row rolled out after `rows`, not a new point (see the final call)
            nonlocal n_pts, n_calls, n_feas, final_roll
            k = len(rows)
            flat[: 3 * k] = [v for row in rows for v in row]
            if roll:  # clipped to the grid box, checked in __init__
                m = k
                if extra is not None:
                    flat[3 * k: 3 * k + 3] = extra
                    m += 1
                final_roll = ev.rollout(self._buf[:m], validate=False)
                tot, rs = final_roll.terms[:, :k].sum(0).tolist(), final_roll.reasons[:k].tolist()
            else:
                tot, rs = ev.score(self._buf[:k])
            n_calls += 1
            n_pts += k
            base = len(points)
            st = sum(tot)
            keys = [_INF if c != c else c for c in tot] if st != st else tot  # NaN guard
            for item in zip(keys, range(base, base + k)):
                push(refined, item)
            points.extend(zip(rows, rs))
            n_feas += rs.count(0)
            return tot

        for it in range(self.refine_iters):
            # rows 0..5: x -/+ r per dimension (clipped, the other coordinates: x clipped); row 6: x
            # (see module docstring)
            c0, c1, c2 = clip(x0, lo0, hi0), clip(x1, lo1, hi1), clip(x2, lo2, hi2)
            m0, p0 = clip(x0 - r0, lo0, hi0), clip(x0 + r0, lo0, hi0)
            m1, p1 = clip(x1 - r1, lo1, hi1), clip(x1 + r1, lo1, hi1)
            m2, p2 = clip(x2 - r2, lo2, hi2), clip(x2 + r2, lo2, hi2)
            rows = [[m0, c1, c2], [p0, c1, c2], [c0, m1, c2], [c0, p1, c2], [c0, c1, m2], [c0, c1, p2]]
            if (not final) or it > 0:
                rows.append([x0, x1, x2])
            tot = run(rows)
            dx0, dx1, dx2 = p0 - m0, p1 - m1, p2 - m2
            g0 = (tot[1] - tot[0]) / dx0 if dx0 != 0 else 0.0
            g1 = (tot[3] - tot[2]) / dx1 if dx1 != 0 else 0.0
            g2 = (tot[5] - tot[4]) / dx2 if dx2 != 0 else 0.0
            r0, r1, r2 = r0 * 0.5, r1 * 0.5, r2 * 0.5
            ga = np.array((g0, g1, g2))
            gn = math.sqrt(ga.dot(ga))  # np.linalg.norm(ga), bit for bit
            if not math.isfinite(gn):
                break
            if gn > 0:
                x0 = clip(x0 - r0 * g0 / gn, lo0, hi0)
                x1 = clip(x1 - r1 * g1 / gn, lo1, hi1)
                x2 = clip(x2 - r2 * g2 / gn, lo2, hi2)
        else:
            if final and self.refine_iters > 0:
                # The plan is now either the final point or `other`: the first feasible point so far
                # in cost order within the bound, else the coarse plan.  The final call rolls out
                # both, so plan() needs no roll-out call of its own.
                other = coarse_row
                for c, seq in sorted(refined):
                    if c > coarse_cost:
                        break
                    if points[seq][1] == 0:
                        other = points[seq][0]
                        break
                run([[x0, x1, x2]], roll=True, extra=other)

        n_valid = 0
        last = len(points) - 1
        while refined:
            c, seq = heapq.heappop(refined)
            if c > coarse_cost:
                break
            n_valid += 1
            row, rs = points[seq]
            if rs == 0:
                if final_roll is not None:  # row 0: the final point, row 1: `other` (this one)
                    self._picked_roll = (final_roll, 0 if seq == last else 1)
                return np.asarray(row, np.float32).astype(np.float64), c, n_pts, n_calls, n_valid, n_feas
        if final_roll is not None:  # `other` was the coarse plan
            self._picked_roll = (final_roll, 1)
        return None, coarse_cost, n_pts, n_calls, n_valid, n_feas


def _clip(v: float, lo: float, hi: float) -> float:
    """``np.clip`` of one float (NaN and a value equal to a bound pass through unchanged)."""
    return lo if v < lo else (hi if v > hi else v)


def make_fiss(n: int, evaluator: BatchEvaluator, options: Optional[PlannerOptions] = None, **kw) -> FissPlusPlanner:
    """FISS+ over the grid of N = n samples (a cube k**3) over ``options.box`` (default: the
    paper's box); ``kw`` are ``FissPlusPlanner``'s search settings.  The planner alone: the
    registry's ``make_planner("fiss", ...)`` adds the per-scene box and the safety layer."""
    options = options or PlannerOptions()
    return FissPlusPlanner(options.grid(n), evaluator, name=f"FISS+-{n}", **kw)
