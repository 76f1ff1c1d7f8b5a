"""The safety layer shared by every planner (ours, beyond the paper).

The paper's planners end a closed-loop run the moment a cycle has no feasible candidate.  A
real planner does not stop existing there: it keeps driving the plan it has, or stops.
``SafePlanner`` wraps any ``Planner`` (FOP, FISS+, SP with its FOP fallback) and, when the
wrapped planner finds nothing feasible, tries in this order:

1. ``previous``:  the rest of the last executed plan.  The ego is always exactly on row 1 of
   the plan it executed last (the closed loop moves it there with the full Frenet state), and a
   quintic / quartic is the unique polynomial through its boundary conditions, so the rest of
   that plan is the candidate (d_f, s_d_f, T - k dt) evaluated from the current state.  It is
   re-checked by the evaluator (limits and collision against the current prediction) like any
   candidate and used only if it is still feasible and at least ``min_remaining_s`` long.
2. ``stop``:  the cheapest feasible stopping candidate: s_d_f = 0, T from ``stop_t_range`` in
   ``stop_t_step`` steps (down to about 1 s), lateral end offset = the current offset d (and the
   lane centre, ``stop_to_centre``).
3. ``emergency``: the hardest kinematically admissible stop among the same candidates, i.e.
   the shortest horizon whose only violations are a collision or leaving the road corridor (the
   vehicle brakes at its limit; the closed loop's exact tests then decide).

Layers 1-3 are evaluated together in one evaluator call (``BatchEvaluator.rollout``: small N,
trajectories included).  Each cycle's ``PlanResult.layer`` says which layer produced the plan
("planner", "previous", "stop", "emergency"); ``PlanResult.planner_failed`` is True whenever the
wrapped planner itself found nothing, which is what the paper's N_fail counts.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Optional

import numpy as np

from ..core.containers import REJECT_COLLISION, REJECT_OFF_ROAD
from .base import PlanContext, PlanResult

LAYERS = ("planner", "previous", "stop", "emergency")
#: one-letter code per layer, used in the closed-loop records (``record["layers"]``)
LAYER_CODE = {"planner": "P", "previous": "R", "stop": "S", "emergency": "E", None: "-"}


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


@dataclass(frozen=True)
class SafetyConfig:
    """Settings of the safety layer (``enabled=False`` gives the paper's behaviour: a cycle without
    a feasible candidate ends the run as "no_feasible_trajectory")."""

    enabled: bool = True
    keep_previous: bool = True  # layer 1: the rest of the last executed plan
    min_remaining_s: float = 0.3  # [s] shortest rest of the previous plan that is kept
    stop_t_range: tuple = (1.0, 5.0)  # [s] horizons of the stopping candidates (layers 2, 3)
    stop_t_step: float = 0.1  # [s]
    stop_to_centre: bool = True  # also stop towards d = 0, besides the current offset

    def __post_init__(self) -> None:
        lo, hi = self.stop_t_range
        _check(all(isinstance(v, (int, float)) and math.isfinite(v) for v in (lo, hi, self.stop_t_step,
                                                                              self.min_remaining_s)),
               "SafetyConfig: numbers must be finite")
        _check(0 < lo <= hi, f"SafetyConfig.stop_t_range must satisfy 0 < lo <= hi, got {self.stop_t_range}")
        _check(self.stop_t_step > 0, "SafetyConfig.stop_t_step must be > 0")
        _check(self.min_remaining_s > 0, "SafetyConfig.min_remaining_s must be > 0")

    def stop_horizons(self, max_horizon: float) -> np.ndarray:
        lo, hi = self.stop_t_range
        hi = min(hi, max_horizon)
        n = int(math.floor((hi - lo) / self.stop_t_step + 1e-6)) + 1
        return (lo + self.stop_t_step * np.arange(max(n, 1))).astype(np.float64)


class SafePlanner:
    """Wraps a planner with the safety layer (see the module docstring).

    The wrapped planner must expose its ``evaluator`` (every planner of this package does);
    ``name`` is the wrapped planner's, so records and tables keep their planner labels."""

    def __init__(self, inner, config: SafetyConfig = SafetyConfig()):
        if not isinstance(config, SafetyConfig):
            raise TypeError("SafePlanner needs a SafetyConfig")
        self.inner = inner
        self.config = config
        self.evaluator = inner.evaluator
        self.name = getattr(inner, "name", type(inner).__name__)
        self._prev: Optional[tuple] = None  # (end state (3,), absolute step the plan started at)

    def reset(self) -> None:
        self._prev = None
        self.inner.reset()

    # -- stages -------------------------------------------------------------------------------
    def _candidates(self, ctx: PlanContext) -> tuple[np.ndarray, int]:
        """(n, 3) safety candidates: [previous rest] + stops; returns them and 1 if the first row is
        the previous plan's rest, else 0."""
        cfg = self.config
        ev = self.evaluator
        rows = []
        has_prev = 0
        if cfg.keep_previous and self._prev is not None:
            end, step0 = self._prev
            rest = float(end[2]) - (ctx.step - step0) * ev.config.dt
            if rest >= cfg.min_remaining_s - 1e-9:
                rows.append([float(end[0]), float(end[1]), rest])
                has_prev = 1
        d_now = float(ctx.problem.ego.d)
        ds = [d_now] + ([0.0] if cfg.stop_to_centre and abs(d_now) > 1e-3 else [])
        for T in cfg.stop_horizons(ev.config.max_horizon):
            for d in ds:
                rows.append([d, 0.0, float(T)])
        return np.asarray(rows, dtype=np.float32), has_prev

    def warm_up(self, ctx: PlanContext) -> None:
        """Evaluate the stopping candidates of ``ctx`` once (kernels loaded, buffers allocated), so
        that the first cycle that needs the safety layer is not timed with a first allocation; then
        the wrapped planner's own ``warm_up``."""
        self.evaluator.set_problem(ctx.problem)
        cand, _ = self._candidates(ctx)
        self.evaluator.rollout(np.vstack([cand, cand[:1]]))  # one row more: room for the previous plan
        inner = getattr(self.inner, "warm_up", None)
        if inner is not None:
            inner(ctx)

    def prepare(self, ctx: PlanContext):
        """The wrapped planner's per-scene set-up (``PerSceneBox.prepare``), outside any timed cycle."""
        hook = getattr(self.inner, "prepare", None)
        return hook(ctx) if hook is not None else None

    def plan(self, ctx: PlanContext) -> PlanResult:
        # 1. the wrapped planner
        res = self.inner.plan(ctx)
        if res.success or not self.config.enabled:
            if res.success:
                self._prev = (np.asarray(res.end_state, dtype=np.float64).copy(), ctx.step)
            return replace(res, layer="planner" if res.success else None, planner_failed=not res.success)
        # 2. previous plan, stops and the emergency stop, evaluated in one call
        t = time.perf_counter()
        ev = self.evaluator
        ev.set_problem(ctx.problem)
        cand, has_prev = self._candidates(ctx)
        out = ev.rollout(cand)
        cost = np.asarray(out.cost, dtype=np.float64)
        reasons = np.asarray(out.reasons)
        pick, layer = -1, None
        if has_prev and np.isfinite(cost[0]):
            pick, layer = 0, "previous"
        else:
            stops = np.arange(has_prev, len(cand))
            ok = stops[np.isfinite(cost[stops])]
            if len(ok):
                pick, layer = int(ok[np.argmin(cost[ok])]), "stop"
            else:
                # brake as hard as the limits allow: shortest horizon whose only violations are collision
                # or leaving the road (the closed loop's exact checks decide those)
                adm = stops[(reasons[stops] & ~(REJECT_COLLISION | REJECT_OFF_ROAD)) == 0]
                if len(adm):
                    T = cand[adm, 2]
                    shortest = adm[T == T.min()]
                    total = np.asarray(out.total, dtype=np.float64)[shortest]
                    pick, layer = int(shortest[np.argmin(total)]), "emergency"
        timings = dict(res.timings or {})
        timings["safety"] = time.perf_counter() - t
        info = dict(res.info or {})
        info["safety_n_evaluated"] = int(len(cand))
        if pick < 0:
            return replace(res, timings=timings, info=info, layer=None, planner_failed=True)
        n = int(out.n_steps[pick])
        traj = np.asarray(out.traj[pick, :n], dtype=np.float64)
        end = cand[pick].astype(np.float64)
        self._prev = (end.copy(), ctx.step)
        terms = np.asarray(out.terms[:, pick], dtype=np.float64)
        return replace(res, success=True, trajectory=traj, end_state=end, cost=float(terms.sum()), terms=terms,
                       timings=timings, info=info, layer=layer, planner_failed=True)


__all__ = ["SafetyConfig", "SafePlanner", "LAYERS", "LAYER_CODE"]
