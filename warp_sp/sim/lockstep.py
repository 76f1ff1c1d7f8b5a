"""Lockstep closed loop: many scenarios advanced together, one evaluator call per candidate set.

``run_scenario`` (``warp_sp.sim.closed_loop``) drives one ``Episode`` with one planning problem per
evaluator call.  ``Lockstep`` holds a batch of up to P episodes and, every 0.1 s cycle:

1. gathers the P planning problems (``Episode.context``);
2. groups them by their sampling planner: the grid of one sampling box (``PerSceneBox`` picks the
   box from the scene's initial speed), i.e. the problems that share a candidate set;
3. per group, uploads the problems (``BatchEvaluator.set_problems``) and evaluates every candidate
   of every problem in ONE ``evaluate`` call (the grid's factorisation shared), takes the cheapest
   feasible candidate per problem, evaluates the fallback grid where a problem has none (SP), and
   rolls the chosen plans out in one ``rollout`` call;
4. per scenario, applies the safety layer (``warp_sp.planners.safety.SafePlanner``'s own code, one
   instance per episode, on a separate single-problem evaluator: only the rare cycles without a
   feasible candidate use it) and moves the ego (``Episode.execute``);
5. checks every moved ego of a cached scene in one launch (``warp_sp.sim.step_checks``: the exact
   rectangle, road and goal tests of ``kernels.episode``, on the evaluator's device), then per
   scenario decides the step (``Episode.conclude``: the termination rules) and, when the episode
   has ended, streams its record;
6. refills the freed slots from the queue (their scenes' check tables go up in one upload).

The results are the per-scenario loop's: the evaluator scores each problem of a batch exactly as
alone, and every per-scenario state (safety layer, sampler seeds, BEV renderer) lives in the slot.
``tests/test_lockstep.py`` checks records, executed states and layers against ``run_scenario``.

Slots and uploads: a group's problem list changes only when a scenario ends, and every change
re-uploads the group's roads and predictions.  A finished episode therefore stays in its group as a
*ghost* (its last problem is evaluated and ignored) until ``refill_fraction`` of the slots are
ghosts; then the queue refills them all at once (or, once the queue is empty, they are dropped).

FISS+ (a sequential best-first search with refinement) has no batched form: a FISS+ planner is
rejected here and keeps running per scenario (``eval.sweep`` does so).

Timing: a batched cycle does not measure a per-problem planning time.  Lockstep records have
``"timing": "lockstep"``, empty ``cycle_times_ms`` and no ``mean_cycle_ms`` / ``stage_ms``; the
batch times per cycle and the throughput (problem-cycles per second) are reported by
``Lockstep.run`` (and under ``record["lockstep"]``).  Keep the per-scenario mode for the paper's t̄.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Callable, Iterable, Optional, Sequence

import numpy as np

from .closed_loop import Episode
from ..core.evaluator import BatchEvaluator
from ..core.params import CostWeights
from ..planners.sampling import GridSampler, SamplingPlanner
from ..planners.base import PlanContext, PlanResult
from ..planners.safety import SafePlanner
from ..scenes.scenario import EGO_LENGTH, EGO_WIDTH

LOCKSTEP_TIMING = "lockstep"
#: record keys that hold per-problem timings (empty / None in lockstep records)
TIMING_KEYS = ("cycle_times_ms", "mean_cycle_ms", "p95_cycle_ms", "std_cycle_ms", "max_cycle_ms", "stage_ms")


@dataclass
class SceneItem:
    """One scenario of a lockstep run: its id and how to get its scene (a built ``Scene`` or a
    ``CachedScene``).  ``load`` raising any exception gives a skipped record with the message."""

    scenario_id: str
    load: Callable[[], object]


def scene_items(files: Sequence[str], cache=None, population: Optional[str] = None) -> list:
    """SceneItems for scenario files, loaded by ``warp_sp.sim.runner.load_run_scene``: from ``cache``
    where it holds the scenario, else built; outside ``population`` (if given) a skipped record."""
    from ..scenes.scenario import scenario_id_of
    from .runner import load_run_scene

    return [SceneItem(scenario_id_of(f), lambda f=f: load_run_scene(f, cache=cache, population=population))
            for f in files]


def skip_record(sid: str, exc: BaseException) -> dict:
    """The record of a scenario whose scene cannot be loaded, or that lies outside the run's
    population (``"filtered"``: the population's name), as ``eval.sweep`` writes it."""
    from ..scenes.splits import NotInPopulation
    if isinstance(exc, NotInPopulation):
        return {"scenario_id": sid, "skipped": True, "filtered": exc.population, "reason": str(exc)}
    return {"scenario_id": sid, "skipped": True, "reason": f"{type(exc).__name__}: {exc}"}


# ---------------------------------------------------------------------------------------------
# the batched sampling planner
# ---------------------------------------------------------------------------------------------
class _Given:
    """An inner planner whose result was computed by the batch (the safety layer wraps it)."""

    def __init__(self, evaluator: BatchEvaluator, name: str):
        self.evaluator = evaluator
        self.name = name
        self.result: Optional[PlanResult] = None

    def reset(self) -> None:
        self.result = None

    def plan(self, ctx: PlanContext) -> PlanResult:
        res, self.result = self.result, None
        if res is None:
            raise RuntimeError("lockstep: no batched result for this cycle")
        return res


def _torch():
    import torch
    return torch


_TILES: dict = {}  # (id(evaluator), id(grid), P) -> (evaluator, grid, (P, N, 3) copy on its device)


def _tiled(ev: BatchEvaluator, cand: np.ndarray, P: int):
    """A grid's (N, 3) candidates repeated for P problems, on the evaluator's device, built once
    per (evaluator, grid, P) and checked once (the evaluator then skips its per-call check)."""
    key = (id(ev), id(cand), P)
    hit = _TILES.get(key)
    if hit is not None and hit[0] is ev and hit[1] is cand:
        return hit[2]
    c = np.asarray(cand, dtype=np.float32)
    if not (np.isfinite(c).all() and c[:, 2].min() > 0 and c[:, 2].max() <= ev.config.max_horizon + 1e-6):
        raise ValueError("grid candidates: NaN/inf or T outside (0, max_horizon]")
    tiled = np.array(np.broadcast_to(c, (P,) + c.shape), dtype=np.float32, order="C")  # a writable copy
    if not ev.device.is_cpu:
        import warp as wp
        tiled = _torch().from_numpy(tiled).to(wp.device_to_torch(ev.device))
    if len(_TILES) > 32:
        _TILES.clear()
    _TILES[key] = (ev, cand, tiled)
    return tiled


def _proposals(sampler, samplers: Optional[list], ctxs: list, ev: BatchEvaluator, exact_encode: bool = True):
    """(candidates (P, N, 3) to evaluate, factors, the rows to pick the chosen end states from,
    whether to validate) for a group: a grid's candidates repeated for every problem, with the
    grid's factorisation, or per-problem candidates from each slot's own sampler."""
    if isinstance(sampler, GridSampler):
        return _tiled(ev, sampler.candidates, len(ctxs)), sampler.factors, sampler.candidates, False
    if samplers is None:
        samplers = [sampler] * len(ctxs)
    batch = getattr(samplers[0], "propose_batch", None)  # the batched hook of warp_sp.planners.base.Sampler
    if batch is not None:
        c = batch(samplers, ctxs, exact=exact_encode)
        return c, None, c, True
    props = [s.propose(c) for s, c in zip(samplers, ctxs)]
    if hasattr(props[0], "detach"):
        c = _torch().stack([p.reshape(-1, 3) for p in props])
    else:
        c = np.stack([np.asarray(p, np.float32).reshape(-1, 3) for p in props])
    return c, None, c, True


@dataclass
class _Chosen:
    best: np.ndarray  # (P,) int64, -1: none feasible
    cost: np.ndarray  # (P,) float64 cost of the best
    terms: np.ndarray  # (P, n_terms) float64
    n_eval: int
    n_feas: np.ndarray  # (P,) int64


def _select(res, P: int) -> _Chosen:
    """Best candidate per problem and its cost / terms, copied to the host (small)."""
    torch = _torch()
    best = np.atleast_1d(np.asarray(res.best, dtype=np.int64)).reshape(P)
    cost = res.cost
    terms = res.terms
    reasons = res.reasons
    N = int(cost.shape[-1])
    if isinstance(cost, torch.Tensor):
        c = cost.reshape(P, N)
        t = terms.reshape(terms.shape[0], P, N)
        feas = (reasons.reshape(P, N) == 0).sum(1).cpu().numpy().astype(np.int64)
        idx = torch.as_tensor(np.maximum(best, 0), device=c.device)
        rows = torch.arange(P, device=c.device)
        cb = c[rows, idx].double().cpu().numpy()
        tb = t[:, rows, idx].double().cpu().numpy().T
    else:
        c = np.asarray(cost).reshape(P, N)
        t = np.asarray(terms).reshape(terms.shape[0], P, N)
        feas = (np.asarray(reasons).reshape(P, N) == 0).sum(1).astype(np.int64)
        idx = np.maximum(best, 0)
        cb = c[np.arange(P), idx].astype(np.float64)
        tb = t[:, np.arange(P), idx].astype(np.float64).T
    return _Chosen(best, cb, tb, N, feas)


def _rows(cand, best: np.ndarray, P: int) -> np.ndarray:
    """(P, 3) float64 chosen end states (row 0 where best < 0) of shared (N, 3) or (P, N, 3) candidates."""
    idx = np.maximum(best, 0)
    if hasattr(cand, "detach"):
        c = cand.detach()
        if c.dim() == 2:
            out = c[_torch().as_tensor(idx, device=c.device)]
        else:
            out = c[_torch().arange(P, device=c.device), _torch().as_tensor(idx, device=c.device)]
        return out.cpu().numpy().astype(np.float64)
    c = np.asarray(cand)
    out = c[idx] if c.ndim == 2 else c[np.arange(P), idx]
    return out.astype(np.float64)


def plan_group(planner: SamplingPlanner, ev: BatchEvaluator, ctxs: list, samplers: Optional[list] = None,
               stage: Optional[dict] = None, exact_encode: bool = True, live: Optional[np.ndarray] = None) -> list:
    """``SamplingPlanner.plan`` for P problems that share ``planner`` (and so its candidate set):
    one evaluate call for all of them, the fallback sampler for those with no feasible candidate,
    one rollout call for the chosen plans.  Returns P ``PlanResult``s (no per-problem timings;
    ``stage`` accumulates the batch's stage times [s]); ``live``: (P,) bool, the problems whose
    result is wanted (a finished episode's ghost problem is evaluated with its group, its result
    is None)."""
    P = len(ctxs)
    live = np.ones(P, bool) if live is None else np.asarray(live, bool).reshape(P)
    stage = stage if stage is not None else {}

    def tick(key, t):
        stage[key] = stage.get(key, 0.0) + time.perf_counter() - t

    t = time.perf_counter()
    ev.set_problems([c.problem for c in ctxs])
    tick("setup", t)
    t = time.perf_counter()
    cand, factors, rows, check = _proposals(planner.sampler, samplers, ctxs, ev, exact_encode)
    if getattr(planner, "warm_start", False) and factors is None:
        from ..planners.sampling import with_previous_end
        cand = rows = with_previous_end(cand, ctxs)
    tick("sample", t)
    t = time.perf_counter()
    out = "torch" if hasattr(cand, "detach") or not ev.device.is_cpu else "numpy"
    res = ev.evaluate(cand, factors=factors, output=out, validate=check)
    ch = _select(res, P)
    top = None
    if getattr(planner, "keep_top", 0):  # SamplingPlanner.keep_top: the labels of the sampler's own pass
        from ..planners.sampling import good_feasible
        top = good_feasible(res.cost.reshape(P, -1), rows, planner.keep_top, planner.label_band)
    tick("evaluate", t)
    ends = _rows(rows, ch.best, P)
    n_eval = np.full(P, ch.n_eval, np.int64)
    n_feas = ch.n_feas.copy()
    fallback = np.zeros(P, bool)
    fail = ch.best < 0
    if fail.any() and planner.fallback is not None:
        t = time.perf_counter()
        fcand, ffactors, frows, fcheck = _proposals(planner.fallback, None, ctxs, ev)
        fres = ev.evaluate(fcand, factors=ffactors, output="torch" if hasattr(fcand, "detach") else "numpy",
                           validate=fcheck)
        fch = _select(fres, P)
        fends = _rows(frows, fch.best, P)
        ch.best[fail] = fch.best[fail]
        ch.cost[fail] = fch.cost[fail]
        ch.terms[fail] = fch.terms[fail]
        ends[fail] = fends[fail]
        n_eval[fail] += fch.n_eval
        n_feas[fail] += fch.n_feas[fail]
        fallback[fail] = True
        tick("fallback", t)
    ok = ch.best >= 0
    active = ok.copy()  # 6. refinement (SamplingPlanner.refine): the problems still improving
    if getattr(planner, "refine_when", "always") == "fallback":
        active &= fallback
    for _ in range(getattr(planner, "refine", 0)):
        if not active.any():
            break
        from ..planners.sampling import refine_stencil
        t = time.perf_counter()
        stencil = refine_stencil(ends, planner.refine_box)
        rch = _select(ev.evaluate(stencil, output="numpy", validate=False), P)
        n_eval[active] += stencil.shape[1]
        n_feas[active] += rch.n_feas[active]
        active &= (rch.best >= 0) & (rch.cost < ch.cost)
        ends[active] = stencil[active, rch.best[active]]
        ch.cost[active] = rch.cost[active]
        ch.terms[active] = rch.terms[active]
        tick("refine", t)
    trajs = [None] * P
    if ok.any():
        t = time.perf_counter()
        roll_in = ends.astype(np.float32)
        roll_in[~ok] = roll_in[ok][0]  # any valid row for the problems without a plan (ignored)
        roll = ev.rollout(roll_in[:, None, :])
        tr = np.asarray(roll.traj).reshape(P, -1, roll.traj.shape[-1])
        ns = np.asarray(roll.n_steps).reshape(P)
        for p in np.nonzero(ok & live)[0]:
            trajs[p] = np.asarray(tr[p, : int(ns[p])], dtype=np.float64)
        tick("rollout", t)
    results = []
    for p in range(P):
        if not live[p]:
            results.append(None)
            continue
        info = {} if top is None else {"top": (top[0][p], top[1][p])}
        if not ok[p]:
            results.append(PlanResult(success=False, n_evaluated=int(n_eval[p]), n_validated=int(n_eval[p]),
                                      n_feasible=int(n_feas[p]), fallback=bool(fallback[p]), timings={}, info=info))
        else:
            results.append(PlanResult(success=True, trajectory=trajs[p], end_state=ends[p].copy(),
                                      cost=float(ch.cost[p]), terms=ch.terms[p].copy(), n_evaluated=int(n_eval[p]),
                                      n_validated=int(n_eval[p]), n_feasible=int(n_feas[p]),
                                      fallback=bool(fallback[p]), timings={}, info=info))
    return results


# ---------------------------------------------------------------------------------------------
# planner decomposition
# ---------------------------------------------------------------------------------------------
class _Spec:
    """A planner of ``warp_sp.planners.registry.make_planner`` / ``warp_sp.planners.sampling.make_fop`` taken apart:
    the safety layer's settings, the per-box choice and the sampling planners."""

    def __init__(self, planner):
        from ..planners.registry import PerSceneBox

        self.planner = planner
        self.name = getattr(planner, "name", type(planner).__name__)
        p = planner
        self.safety = None
        if isinstance(p, SafePlanner):
            self.safety = p.config
            p = p.inner
        self.per_box = p if isinstance(p, PerSceneBox) else None
        for q in ([p] if self.per_box is None else list(self.per_box._by_top.values())):
            self._check(q)
        self.fixed = p
        self.evaluator: BatchEvaluator = planner.evaluator

    @staticmethod
    def _check(p) -> None:
        if not isinstance(p, SamplingPlanner):
            raise TypeError(f"lockstep needs sampling planners (FOP, SP); {getattr(p, 'name', type(p).__name__)} "
                            f"({type(p).__name__}) runs per scenario")

    def inner_for(self, ctx: PlanContext) -> SamplingPlanner:
        if self.per_box is None:
            return self.fixed
        p = self.per_box._planner(self.per_box.box_of(ctx))
        self._check(p)
        return p


def _slot_sampler(sampler):
    """The slot's own sampler: a copy with its own state (``Sampler.slot_copy``, the per-slot hook of
    samplers with a seed stream or a per-scene renderer, reset for the new scenario), else the shared one."""
    copy = getattr(sampler, "slot_copy", None)
    if copy is None:
        return None
    s = copy()
    if hasattr(s, "reset"):
        s.reset()
    return s


# ---------------------------------------------------------------------------------------------
# the driver
# ---------------------------------------------------------------------------------------------
@dataclass
class _Slot:
    item: SceneItem
    scene: object
    ep: Episode
    inner: SamplingPlanner
    safe: Optional[SafePlanner]
    given: Optional[_Given]
    sampler: object = None  # per-slot sampler copy (stateful samplers), else None
    ctx: Optional[PlanContext] = None
    ghost: bool = False
    t_fill: float = 0.0
    batch_ms: list = field(default_factory=list)
    batch_p: list = field(default_factory=list)
    cidx: int = -1  # the slot of the lockstep's StepChecker (-1: the scene's own checks)


def _evaluator_kwargs(ev: BatchEvaluator) -> dict:
    """Constructor arguments that give another evaluator like ``ev`` (config, device, threads and
    whatever else its constructor takes and it keeps as an attribute of the same name)."""
    import inspect

    kw = {"config": ev.config, "device": str(ev.device)}
    for name in inspect.signature(type(ev).__init__).parameters:
        if name not in ("self", "config", "device") and hasattr(ev, name):
            kw[name] = getattr(ev, name)
    return kw


def _stats(a) -> dict:
    a = np.asarray(a, dtype=np.float64)
    if a.size == 0:
        return {"median": None, "p95": None, "mean": None}
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "mean": float(a.mean())}


class Lockstep:
    """Advance up to ``batch`` episodes together (see the module docstring).

    planner: a planner of ``warp_sp.planners.registry.make_planner`` (SafePlanner / PerSceneBox /
      SamplingPlanner) or ``warp_sp.planners.sampling.make_fop``; its evaluator's config, device and threads
      are used for the lockstep's evaluators (one per candidate set, one for the safety layer).
    batch: P, the most episodes held at a time.
    refill_fraction: finished episodes stay in their group as ghosts until more than this share of
      the slots are ghosts; then the queue refills them at once (fewer re-uploads of the groups'
      roads and predictions; 0 refills every freed slot at once).
    exact_encode: SP only; True runs each slot's ``CVAESampler.propose`` (bit-identical to the
      per-scenario loop), False encodes and decodes all slots as one batch (faster on a GPU, equal
      to rounding); None: True on the CPU, False on CUDA.
    checks: "kernels" (default): the executed poses of all slots with cached scenes are checked in
      one launch of ``kernels.episode`` on the evaluator's device (``warp_sp.sim.step_checks``);
      "scene": each scene's own methods, one call per slot (the reference).
    The episode options (max_cycles, weights, ego size, window_end_is_success, check_off_road,
    goal_timing) are
    ``run_scenario``'s."""

    def __init__(self, planner, batch: int = 64, *, max_cycles: Optional[int] = None,
                 weights: Optional[CostWeights] = None, ego_length: float = EGO_LENGTH, ego_width: float = EGO_WIDTH,
                 window_end_is_success: bool = True, check_off_road: bool = True, goal_timing: bool = True,
                 refill_fraction: float = 0.125,
                 exact_encode: Optional[bool] = None, progress: bool = True, desc: str = "lockstep",
                 checks: str = "kernels"):
        if not (isinstance(batch, int) and batch >= 1):
            raise ValueError(f"Lockstep: batch must be an int >= 1, got {batch!r}")
        if not (0.0 <= refill_fraction < 1.0):
            raise ValueError("Lockstep: refill_fraction must be in [0, 1)")
        self.spec = _Spec(planner)
        self.batch = batch
        if weights is None:  # as run_scenario: the planner's own weights price the executed run
            weights = self.spec.evaluator.config.weights
        self.episode_kw = dict(max_cycles=max_cycles, weights=weights, ego_length=ego_length, ego_width=ego_width,
                               window_end_is_success=window_end_is_success, check_off_road=check_off_road,
                               goal_timing=goal_timing)
        self.refill_fraction = refill_fraction
        self.progress = progress
        self.desc = desc
        self._evs: dict = {}
        ev = self.spec.evaluator
        self._ev_kw = _evaluator_kwargs(ev)
        self.safety_evaluator = BatchEvaluator(**self._ev_kw)
        # SP: propose per scenario (bit-identical to run_scenario) or encode / decode as one batch
        self.exact_encode = bool(ev.device.is_cpu) if exact_encode is None else bool(exact_encode)
        from .closed_loop import CHECK_MODES
        if checks not in CHECK_MODES:
            raise ValueError(f"Lockstep: checks {checks!r} is not one of {', '.join(CHECK_MODES)}")
        self.checks = checks
        self.checker = None  # the StepChecker of all slots, built at the first cached scene

    @property
    def name(self) -> str:
        return self.spec.name

    def _evaluator(self, inner) -> BatchEvaluator:
        key = id(inner)
        ev = self._evs.get(key)
        if ev is None:
            ev = self._evs[key] = (inner, BatchEvaluator(**self._ev_kw))
        return ev[1]

    def _fill(self, item: SceneItem, scene, cidx: int) -> _Slot:
        from .step_checks import SlotChecks, StepChecker, supports_tables
        slot_checks = None
        if self.checks == "kernels" and supports_tables(scene):
            if self.checker is None:
                self.checker = StepChecker(self.spec.evaluator.device, self.batch, self.episode_kw["ego_length"],
                                           self.episode_kw["ego_width"])
            self.checker.assign(cidx, scene)
            slot_checks = SlotChecks(self.checker, cidx)
        else:
            cidx = -1
        ep = Episode(scene, self.name, checks=slot_checks, **self.episode_kw)
        ctx0 = ep.context()
        inner = self.spec.inner_for(ctx0)
        sampler = _slot_sampler(inner.sampler)
        if inner.fallback is not None and hasattr(inner.fallback, "reset"):
            inner.fallback.reset()
        safe = given = None
        if self.spec.safety is not None:
            given = _Given(self.safety_evaluator, self.name)
            safe = SafePlanner(given, self.spec.safety)
            safe.reset()
        return _Slot(item, scene, ep, inner, safe, given, sampler, ctx0, t_fill=time.perf_counter(), cidx=cidx)

    def run(self, items: Iterable[SceneItem], on_record: Callable[[dict, object], None],
            on_cycle: Optional[Callable[[str, PlanContext, PlanResult], None]] = None,
            start_until_s: Optional[float] = None) -> dict:
        """Run every item; ``on_record(record, scene)`` is called as each scenario ends (scene None
        for a skipped one), ``on_cycle(scenario_id, ctx, result)`` after every executed cycle.
        ``start_until_s``: start no scenario later than this many seconds into the run (the running
        ones finish; the rest are left, counted as ``n_not_started``, for a resumed run).
        Returns the run's statistics (batch times per cycle, throughput)."""
        if start_until_s is not None and not (start_until_s >= 0):
            raise ValueError(f"Lockstep.run: start_until_s must be >= 0, got {start_until_s!r}")
        from tqdm import tqdm

        queue = list(items)
        seen = set()
        dup = [it.scenario_id for it in queue if it.scenario_id in seen or seen.add(it.scenario_id)]
        if dup:
            raise ValueError(f"Lockstep.run: scenario {dup[0]!r} is listed twice")
        queue.reverse()  # pop() from the end keeps the given order
        slots: list = []
        bar = tqdm(total=len(queue), desc=self.desc, unit="scn", disable=not self.progress)
        st = {"iterations": 0, "problem_cycles": 0, "ghost_cycles": 0, "n_scenarios": 0, "n_skipped": 0,
              "refills": 0, "max_groups": 0, "isolated_batches": 0}
        batch_ms, iter_ms, active_n, stage = [], [], [], {}
        t_run = time.perf_counter()

        def finish(slot: _Slot) -> None:
            rec = slot.ep.record()
            rec["timing"] = LOCKSTEP_TIMING
            rec["cycle_times_ms"] = []
            for k in ("mean_cycle_ms", "p95_cycle_ms", "std_cycle_ms", "max_cycle_ms"):
                rec[k] = None
            rec["stage_ms"] = {}
            rec["lockstep"] = {"batch": self.batch, "mean_batch_problems": float(np.mean(slot.batch_p)) if slot.batch_p else None,
                               "mean_batch_ms": float(np.mean(slot.batch_ms)) if slot.batch_ms else None,
                               "wall_s": time.perf_counter() - slot.t_fill}
            on_record(rec, slot.scene)
            st["n_scenarios"] += 1
            bar.update(1)

        def closed() -> bool:  # no more scenarios start (the first fill always does)
            return (start_until_s is not None and st["refills"] > 0
                    and time.perf_counter() - t_run > start_until_s)

        def refill() -> None:
            free = [i for i, s in enumerate(slots) if s is None or s.ghost]
            free += list(range(len(slots), self.batch))
            used = {s.cidx for s in slots if s is not None and not s.ghost}
            free_c = [c for c in range(self.batch) if c not in used]  # checker slots (a ghost is never checked)
            free_c.reverse()
            for i in free:
                slot = None
                while queue and slot is None and not closed():
                    it = queue.pop()
                    try:
                        scene = it.load()
                        slot = self._fill(it, scene, free_c[-1])
                    except Exception as e:  # noqa: BLE001 - a scene that fails to load is a skipped record
                        on_record(skip_record(it.scenario_id, e), None)
                        st["n_skipped"] += 1
                        bar.update(1)
                        slot = None
                        continue
                    if slot.ep.done:  # no cycle to run (time budget already spent)
                        finish(slot)
                        slot = None
                if slot is None:
                    break
                if slot.cidx >= 0:
                    free_c.pop()
                if i < len(slots):
                    slots[i] = slot
                else:
                    slots.append(slot)
            slots[:] = [s for s in slots if s is not None and not s.ghost]
            st["refills"] += 1

        refill()
        try:
            while True:
                active = [s for s in slots if not s.ghost]
                if not active:
                    if not queue or closed():
                        break
                    refill()
                    continue
                t_it = time.perf_counter()
                for s in active:
                    s.ctx = s.ep.context()
                groups: dict = {}
                for s in slots:
                    groups.setdefault(id(s.inner), []).append(s)
                st["max_groups"] = max(st["max_groups"], len(groups))
                results: dict = {}
                for members in groups.values():
                    inner = members[0].inner
                    ev = self._evaluator(inner)
                    ctxs = [m.ctx for m in members]
                    samplers = [m.sampler for m in members] if members[0].sampler is not None else None
                    try:
                        out = plan_group(inner, ev, ctxs, samplers, stage, self.exact_encode,
                                         live=np.array([not m.ghost for m in members]))
                    except Exception as e:  # noqa: BLE001 - isolate the failing problem(s), as run_scenario would
                        st["isolated_batches"] += 1
                        st.setdefault("first_isolation", f"{type(e).__name__}: {e}"[:300])
                        out = []
                        for m in members:
                            try:
                                out.append(plan_group(inner, self.safety_evaluator, [m.ctx],
                                                      None if m.sampler is None else [m.sampler], stage,
                                                      self.exact_encode)[0])
                            except Exception as e:  # noqa: BLE001
                                out.append(e)
                    for m, r in zip(members, out):
                        results[id(m)] = r
                t_batch = time.perf_counter() - t_it
                n_act = len(active)
                t_safe = 0.0
                moved = []  # (slot, the executed cycle's result or the planner's exception, pose to check)
                for s in active:  # 1. the safety layer, and the ego moved (Episode.execute)
                    res = results[id(s)]
                    s.batch_ms.append(1e3 * t_batch)
                    s.batch_p.append(len(slots))
                    try:
                        if isinstance(res, Exception):
                            raise res
                        if s.safe is not None:
                            t = time.perf_counter()
                            s.given.result = res
                            res = s.safe.plan(s.ctx)
                            t_safe += time.perf_counter() - t
                    except Exception as e:  # noqa: BLE001 - a crashing planner is a recorded failure
                        moved.append((s, e, None))
                        continue
                    moved.append((s, res, s.ep.execute(res, math.nan)))
                stage["safety"] = stage.get("safety", 0.0) + t_safe
                t = time.perf_counter()
                batch = [(s, pose) for s, res, pose in moved if pose is not None and s.cidx >= 0]
                checked = {}
                if batch:  # 2. every cached scene's checks in one launch
                    out = self.checker.check([s.cidx for s, _ in batch], np.stack([p[:4] for _, p in batch]),
                                             [s.ep.step for s, _ in batch], np.stack([p[4:] for _, p in batch]))
                    checked = {id(s): c for (s, _), c in zip(batch, out)}
                for s, res, pose in moved:  # 3. the outcomes, in slot order
                    if isinstance(res, Exception):
                        s.ep.fail(res, math.nan)
                        s.ghost = True
                        finish(s)
                        continue
                    if pose is not None:
                        s.ep.conclude(checked.get(id(s)))
                    if on_cycle is not None:
                        on_cycle(s.item.scenario_id, s.ctx, res)
                    if s.ep.done:
                        s.ghost = True
                        finish(s)
                stage["checks"] = stage.get("checks", 0.0) + time.perf_counter() - t
                st["iterations"] += 1
                st["problem_cycles"] += n_act
                st["ghost_cycles"] += len(slots) - n_act
                batch_ms.append(1e3 * t_batch)
                iter_ms.append(1e3 * (time.perf_counter() - t_it))
                active_n.append(n_act)
                n_ghost = sum(s.ghost for s in slots)
                if n_ghost and (n_ghost > self.refill_fraction * len(slots) or n_ghost == len(slots)):
                    refill()
                el = time.perf_counter() - t_run
                bar.set_postfix(P=n_act, batch_ms=f"{batch_ms[-1]:.0f}", cyc_s=f"{st['problem_cycles'] / el:.0f}", refresh=False)
        finally:
            bar.close()
        wall = time.perf_counter() - t_run
        st.update(batch=self.batch, planner=self.name, device=self._ev_kw["device"], wall_s=wall,
                  n_not_started=len(queue),
                  problem_cycles_per_s=st["problem_cycles"] / wall if wall > 0 else None,
                  mean_active=float(np.mean(active_n)) if active_n else None,
                  batch_ms=_stats(batch_ms), iteration_ms=_stats(iter_ms),
                  stage_s={k: float(v) for k, v in stage.items()},
                  refill_fraction=self.refill_fraction,
                  note="batch_ms: planning of all problems of one cycle (every group's evaluate, fallback, rollout "
                       "and the safety layer excluded); iteration_ms adds the safety layer and the checks; "
                       "per-problem planning times are not measured in lockstep mode")
        return st


def run_lockstep(planner, items: Iterable[SceneItem], out_jsonl, batch: int = 64, resume: bool = True,
                 progress: bool = True, extra: Optional[dict] = None, **kw) -> dict:
    """Lockstep run of ``items`` streaming one JSON line per scenario to ``out_jsonl`` (flushed after
    each; with ``resume``, scenario ids already in the file are skipped, as ``run_many`` does).
    ``extra`` is merged into every record (e.g. planner_kind, N).  Returns ``Lockstep.run``'s stats."""
    import json
    from pathlib import Path

    from .records import prepare_records

    out = Path(out_jsonl)
    done = prepare_records(out, resume)
    todo = [it for it in items if it.scenario_id not in done]
    ls = Lockstep(planner, batch, progress=progress, **kw)
    with open(out, "a") as f:
        def on_record(rec, scene):
            if extra:
                rec.update(extra)
            f.write(json.dumps(rec) + "\n")
            f.flush()
        return ls.run(todo, on_record)


def add_lockstep_args(ap, device: bool = True) -> None:
    """The lockstep flags of ``training.record`` and ``eval.sweep``: --lockstep P, --scene-cache DIR
    and, where the parser has none yet, --device."""
    ap.add_argument("--lockstep", type=int, default=0, metavar="P",
                    help="advance P scenarios together, one evaluator call per candidate set and cycle "
                         "(warp_sp.sim.lockstep; 0 = per scenario, the default). Per-problem cycle times are not "
                         "measured in this mode; batch times and throughput are reported instead")
    ap.add_argument("--scene-cache", default=None, metavar="DIR",
                    help="load the scenes from this scene cache folder (warp_sp.scenes.scene_cache; needs neither "
                         "CommonRoad nor the scenario files) instead of building them. eval.sweep: the run's scenes "
                         "missing from it (or stale) are built into it first where CommonRoad is installed, so that "
                         "repeated sweeps over one folder build each scene once; the runs stay per scenario, with "
                         "their cycle times, unless --lockstep is given. training.record: runs through the "
                         "lockstep driver (P = 1 unless --lockstep is given)")
    if device and "--device" not in ap._option_string_actions:  # noqa: SLF001 - other entry points add it too
        ap.add_argument("--device", default="cpu", help="cpu or cuda[:k] (default cpu)")


def open_scene_cache(folder: Optional[str]):
    """The ``SceneCache`` of a --scene-cache folder (None: none); a bad folder is a CacheError naming it."""
    if not folder:
        return None
    from ..scenes.scene_cache import SceneCache
    return SceneCache(folder)


__all__ = ["Lockstep", "SceneItem", "scene_items", "plan_group", "run_lockstep",
           "skip_record", "add_lockstep_args", "open_scene_cache", "LOCKSTEP_TIMING", "TIMING_KEYS"]
