"""Sampling planners on the shared batched evaluator.

``SamplingPlanner`` is the one planner for every sampler: FOP is a ``SamplingPlanner`` with a
``GridSampler``; the Sparse Planner is a ``SamplingPlanner`` with the CVAE sampler and a
5 x 5 x 5 ``GridSampler`` as fallback.  FISS+ (``warp_sp.planners.fiss``) is a search, not a sampler,
and has its own planner class on the same evaluator.
"""
from __future__ import annotations

import math
import time
from typing import Optional

import numpy as np

from ..core.evaluator import BatchEvaluator, GridFactors, factorize
from ..core.params import SamplingGrid
from .base import PlanContext, PlanResult, Sampler
from .options import LABEL_BAND, REFINE_WHEN, PlannerOptions


class GridSampler:
    """Uniform (d_f, s_d_f, T) grid; its factorisation is computed once."""

    def __init__(self, grid: SamplingGrid):
        if not isinstance(grid, SamplingGrid):
            raise TypeError("GridSampler needs a SamplingGrid")
        self.grid = grid
        self.name = f"grid{grid.size}"
        self.candidates = grid.candidates()
        self.factors: GridFactors = factorize(self.candidates)

    def propose(self, ctx: PlanContext):
        return self.candidates


#: steps of SP's refinement stencil (ours): [m, m/s, s] along d_f, s_d_f and T, about half the
#: spacing of the FOP-1000 grid over the paper's box (0.38 m, 1.6 m/s, 0.22 s)
REFINE_STEP = (0.2, 0.5, 0.1)


def refine_stencil(ends, box: Optional[SamplingGrid] = None, step=REFINE_STEP) -> np.ndarray:
    """(P, 6, 3) float32 candidates: each of the P (3,) end states moved by -/+ one step along d_f,
    s_d_f and T (in that order), clipped to ``box``'s ranges (a row clipped onto its end state
    repeats it and cannot win).  Without the clip, a time cost that falls with T pulls the
    horizon below the box's shortest one, cycle after cycle through the warm start: the issue-11
    dead ends (on the val split 243 of 398 SP runs ended without a feasible plan)."""
    e = np.asarray(ends, np.float64).reshape(-1, 1, 3)
    delta = np.zeros((6, 3))
    for axis in range(3):
        delta[2 * axis, axis] = -step[axis]
        delta[2 * axis + 1, axis] = step[axis]
    out = e + delta[None]
    if box is not None:
        for axis, (lo, hi) in enumerate((box.d_range, box.v_range, box.t_range)):
            out[..., axis] = np.clip(out[..., axis], lo, hi)
    return out.astype(np.float32)




class SamplingPlanner:
    """Evaluate the sampler's candidates in one batch and take the cheapest feasible one;
    if none is feasible and a fallback sampler is given, evaluate the fallback's candidates.

    plan() stages:
      1. upload the problem state (evaluator)               -> timings["setup"]
      2. propose candidates (sampler)                       -> timings["sample"]
      3. evaluate all candidates in one pass                -> timings["evaluate"]
      4. select: the argmin and its trajectory, written on the device by the same pass and read
         back in one copy (``BatchEvaluator.best_plan``)    -> timings["select"]
      5. fallback sampler if nothing is feasible (2-4 again) -> timings["fallback"]
      6. refine (``refine`` > 0, ours): evaluate the chosen end state's 6 neighbours within
         ``refine_box`` (``refine_stencil``) and keep a cheaper feasible one, up to ``refine``
         times; every cycle (``refine_when="always"``) or only where the fallback planned
         ("fallback": its coarse grid's choice) -> timings["refine"]

    warm_start (ours, for learned samplers): stage 2 adds one candidate, the end state that the
    planner chose last cycle (``PlanContext.previous_end``, same d_f, s_d_f and T: the same end
    state 0.1 s later), so a plan that stays good is not lost when the samples miss it.
    """

    _last_candidates = None  # the candidates of the last pass (``keep_top``)

    def __init__(self, sampler: Sampler, evaluator: BatchEvaluator, fallback: Optional[Sampler] = None,
                 name: Optional[str] = None, warm_start: bool = False, refine: int = 0,
                 refine_box: Optional[SamplingGrid] = None, refine_when: str = "always", keep_top: int = 0,
                 label_band: float = LABEL_BAND):
        if not (isinstance(refine, int) and refine >= 0):
            raise ValueError(f"refine must be an int >= 0, got {refine!r}")
        if not (isinstance(keep_top, int) and keep_top >= 0):
            raise ValueError(f"keep_top must be an int >= 0, got {keep_top!r}")
        self.keep_top, self.label_band = keep_top, float(label_band)
        if refine_when not in REFINE_WHEN:
            raise ValueError(f"refine_when must be one of {REFINE_WHEN}, got {refine_when!r}")
        self.refine_when = refine_when
        if refine and not isinstance(refine_box, SamplingGrid):
            raise ValueError("refine needs refine_box, the SamplingGrid whose ranges the stencil stays in")
        self.refine_box = refine_box
        self.sampler = sampler
        self.evaluator = evaluator
        self.fallback = fallback
        self.name = name or sampler.name
        self.warm_start = bool(warm_start)
        self.refine = refine
        self._warm_buf = None  # (device rows (N + 1, 3), pinned host row (3,)) of the torch warm start

    def reset(self) -> None:
        for s in (self.sampler, self.fallback):
            if s is not None and hasattr(s, "reset"):
                s.reset()

    def warm_up(self, ctx: PlanContext) -> None:
        """Evaluate the fallback sampler's candidates once (its kernels and buffers), so that the
        first cycle that falls back is not timed with a first call."""
        if self.fallback is None:
            return
        self.evaluator.set_problem(ctx.problem)
        self.evaluator.evaluate(self.fallback.propose(ctx), factors=getattr(self.fallback, "factors", None))
        self.evaluator.best_plan()

    def _with_previous_end(self, cand, ctx):
        """``with_previous_end(cand, [ctx])``; for an (N, 3) torch tensor into a buffer of this
        planner (two copies, no allocation: the CUDA cycle's sampler output stays on the device)."""
        if not hasattr(cand, "detach") or cand.dim() != 2:
            return with_previous_end(cand, [ctx])
        import torch
        n = cand.shape[0]
        buf = self._warm_buf
        if buf is None or buf[0].shape[0] != n + 1 or buf[0].device != cand.device or buf[0].dtype != cand.dtype:
            pin = cand.device.type == "cuda"
            buf = self._warm_buf = (torch.empty((n + 1, 3), dtype=cand.dtype, device=cand.device),
                                    torch.empty(3, dtype=cand.dtype, pin_memory=pin))
        rows, host = buf
        rows[:n].copy_(cand)
        if ctx.previous_end is None:
            rows[n].copy_(cand[0])
        else:
            host.copy_(torch.from_numpy(np.asarray(ctx.previous_end, np.float32).reshape(3)))
            rows[n].copy_(host, non_blocking=True)  # (the cycle's best_plan waits before host is reused)
        return rows

    def _propose_evaluate_select(self, sampler, ctx, timings, key):
        t = time.perf_counter()
        cand = sampler.propose(ctx)
        if self.warm_start and sampler is self.sampler:
            cand = self._with_previous_end(cand, ctx)
        timings[f"{key}sample"] = time.perf_counter() - t
        self._last_candidates = cand
        for k, v in getattr(sampler, "last_timings", {}).items():
            timings[f"{key}{k}"] = v
        t = time.perf_counter()
        # no validation: the kernels mark a NaN/inf row or a T outside (0, max_horizon] as
        # REJECT_INVALID, and on CUDA the check would wait for the sampler's kernels
        res = self.evaluator.evaluate(cand, factors=getattr(sampler, "factors", None), validate=False)
        timings[f"{key}evaluate"] = time.perf_counter() - t
        t = time.perf_counter()
        best = self.evaluator.best_plan()  # the one wait for the device (plan, summary, feasible count)
        n_eval = int(len(cand))
        n_feas = int(best.n_feasible[0])
        timings[f"{key}select"] = time.perf_counter() - t
        return res, best, n_eval, n_feas

    def plan(self, ctx: PlanContext) -> PlanResult:
        timings: dict = {}
        # 1. state upload (roads and predictions are cached by the evaluator)
        t = time.perf_counter()
        self.evaluator.set_problem(ctx.problem)
        timings["setup"] = time.perf_counter() - t
        # 2-4. propose, evaluate, select
        res, best, n_eval, n_feas = self._propose_evaluate_select(self.sampler, ctx, timings, "")
        info = {}
        if self.keep_top:  # labels: the near-optimal feasible set of the sampler's own pass
            ends, costs = good_feasible(res.cost, self._last_candidates, self.keep_top, self.label_band)
            info["top"] = (ends[0], costs[0])
        fallback = False
        # 5. fallback
        if best.index[0] < 0 and self.fallback is not None:
            fallback = True
            t = time.perf_counter()
            res, best, n_fb, n_fb_feas = self._propose_evaluate_select(self.fallback, ctx, timings, "fallback_")
            n_eval += n_fb
            n_feas += n_fb_feas
            timings["fallback"] = time.perf_counter() - t
        # 6. refinement around the chosen end state
        if self.refine and best.index[0] >= 0 and (fallback or self.refine_when == "always"):
            t = time.perf_counter()
            for _ in range(self.refine):
                self.evaluator.evaluate(refine_stencil(best.end_state[0], self.refine_box)[0], validate=False)
                nb = self.evaluator.best_plan()
                n_eval += 6
                n_feas += int(nb.n_feasible[0])
                if nb.index[0] < 0 or not nb.cost[0] < best.cost[0]:
                    break
                best = nb
            timings["refine"] = time.perf_counter() - t
        if best.index[0] < 0:
            return PlanResult(success=False, n_evaluated=n_eval, n_validated=n_eval, n_feasible=n_feas,
                              fallback=fallback, timings=timings, info=info)
        return PlanResult(success=True, trajectory=best.trajectory(0), end_state=best.end_state[0].copy(),
                          cost=float(best.cost[0]), terms=best.terms[0].copy(), n_evaluated=n_eval,
                          n_validated=n_eval, n_feasible=n_feas, fallback=fallback, timings=timings, info=info)


def good_feasible(cost, cand, k: int, band: float = LABEL_BAND) -> tuple:
    """Up to k labels per problem of one pass: the near-optimal feasible set, stratified by rank.

    The feasible candidates whose cost is within ``band`` (relative) of the problem's cheapest,
    c <= c0 + band * |c0|, are sorted by cost; of these m, the k at evenly spaced ranks
    round(i * (m - 1) / (k - 1)), i = 0..k-1, are kept (all m when m <= k).  Rank 0, the argmin,
    always comes first.  So the labels spread over the set of end states that are almost as good
    as the expert's choice, weighted as that set is, not over the argmin's nearest grid neighbours
    (the 32 cheapest of 19,040 span about 0.1 m, 0.2 m/s and 0.1 s; the 5 % set 0.3 m, 0.4 m/s,
    0.4 s).  Deterministic: no random draw, so lockstep and per-scenario recordings agree.

    cost: the pass's (N,) or (P, N) costs (+inf where infeasible; NumPy or torch); cand: its (N, 3)
    or (P, N, 3) candidates.  Returns ends (P, k, 3) float32 (NaN past a problem's m) and costs
    (P, k) float32 (+inf there), cheapest first."""
    if not (isinstance(k, int) and k >= 1):
        raise ValueError(f"good_feasible: k must be an int >= 1, got {k!r}")
    if not (math.isfinite(band) and band >= 0):
        raise ValueError(f"good_feasible: band must be a number >= 0, got {band!r}")
    if hasattr(cost, "detach"):
        import torch
        vals, idx = torch.sort(cost.detach().reshape(-1, cost.shape[-1]).float(), dim=1, stable=True)
        vals, idx = vals.cpu().numpy(), idx.cpu().numpy()
    else:
        c = np.asarray(cost, np.float32).reshape(-1, np.shape(cost)[-1])
        idx = np.argsort(c, axis=1, kind="stable")
        vals = np.take_along_axis(c, idx, 1)
    x = cand.detach().cpu().numpy() if hasattr(cand, "detach") else np.asarray(cand)
    x = x.reshape((-1,) + x.shape[-2:]) if x.ndim == 3 else x[None]
    P = len(vals)
    ends = np.full((P, k, 3), np.nan, np.float32)
    costs = np.full((P, k), np.inf, np.float32)
    for p in range(P):
        c0 = vals[p, 0]
        if not np.isfinite(c0):
            continue
        m = int(np.searchsorted(vals[p], c0 + band * abs(c0), side="right"))
        ranks = np.arange(m) if m <= k else np.unique(np.round(np.linspace(0, m - 1, k)).astype(np.int64))
        ends[p, :len(ranks)] = x[p if len(x) == P else 0, idx[p, ranks]]
        costs[p, :len(ranks)] = vals[p, ranks]
    return ends, costs


def with_previous_end(cand, ctxs: list):
    """The candidates with each problem's ``previous_end`` appended: (N, 3) -> (N + 1, 3) for one
    context, (P, N, 3) -> (P, N + 1, 3) for P.  A context without one repeats its first
    candidate (the same cost, so the choice is unchanged).  torch tensors stay on their device."""
    single = len(ctxs) == 1 and len(getattr(cand, "shape", ())) == 2
    rows = [(cand[0] if single else cand[p, 0]) if c.previous_end is None
            else np.asarray(c.previous_end, np.float32).reshape(3) for p, c in enumerate(ctxs)]
    if hasattr(cand, "detach"):
        import torch
        extra = torch.stack([r if hasattr(r, "detach") else torch.as_tensor(r, device=cand.device)
                             for r in rows]).to(cand.dtype)
        return torch.cat([cand, extra], 0) if single else torch.cat([cand, extra[:, None, :]], 1)
    c = np.asarray(cand, np.float32)
    extra = np.stack([np.asarray(r, np.float32) for r in rows])
    return np.concatenate([c, extra], 0) if single else np.concatenate([c, extra[:, None, :]], 1)


def make_fop(n: int, evaluator: BatchEvaluator, options: Optional[PlannerOptions] = None) -> SamplingPlanner:
    """FOP: the grid of N = n samples (``SamplingGrid.for_n``: a cube k**3 or the dense expert)
    over ``options.box`` (default ``PlannerOptions()``: the paper's box).  The planner alone: the
    registry's ``make_planner("fop", ...)`` adds the per-scene box and the safety layer."""
    options = options or PlannerOptions()
    return SamplingPlanner(GridSampler(options.grid(n)), evaluator, name=f"FOP-{n}", keep_top=options.keep_top,
                           label_band=options.label_band)
