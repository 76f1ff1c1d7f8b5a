"""Planner-facing interfaces shared by FOP, FISS+ and the Sparse Planner.

A *sampler* proposes candidate end states; a *planner* turns a planning problem into a
``PlanResult``.  The closed loop (``warp_sp.sim.closed_loop``) only sees ``Planner``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional, Protocol, runtime_checkable

import numpy as np

from ..core.containers import PlanningProblem


@dataclass
class PlanContext:
    """What a sampler may look at in one cycle besides the planning problem.

    ``scene`` is scenario-level data (e.g. the BEV renderer of the Sparse Planner) and
    ``ego_poses`` the executed ego poses so far, (k, 3) [x, y, heading] in world coordinates,
    the last row being the current pose.  ``previous_end`` is the end state (d_f, s_d_f, T) of
    the plan the planner itself chose last cycle (None at the start and after a safety-layer
    step); a planner with ``warm_start`` adds it to its candidates."""

    problem: PlanningProblem
    step: int  # absolute scenario step of this cycle
    ego_poses: Optional[np.ndarray] = None  # (k, 3) [m, m, rad]
    scene: Any = None
    previous_end: Optional[np.ndarray] = None  # (3,) [m, m/s, s]


@runtime_checkable
class Sampler(Protocol):
    """Proposes (N, 3) end states [d_f [m], s_d_f [m/s], T [s]] for one planning cycle.

    The result may be a torch tensor on the evaluator's device (used zero-copy), a NumPy
    array or a Warp array.

    Optional hooks, looked up by name (a sampler without them works everywhere):

    * ``reset()``: forget per-scenario state (a seed stream is re-seeded); called at every
      scenario's start.
    * ``slot_copy() -> Sampler``: a sampler with this one's settings and its own state.  The
      lockstep driver (``warp_sp.sim.lockstep``) gives every scenario slot its own copy, so a seeded
      or stateful sampler samples in lockstep exactly as in the per-scenario loop.  Stateless
      samplers leave it out and are shared.
    * ``propose_batch(samplers, ctxs, exact=False) -> (P, N, 3)``: the proposals of P slots at
      once (the slots' own samplers and contexts; ``exact``: bit-identical to P ``propose`` calls).
      Without it the lockstep stacks P ``propose`` calls."""

    name: str

    def propose(self, ctx: PlanContext): ...


@dataclass
class PlanResult:
    """One planning cycle's outcome."""

    success: bool
    trajectory: Optional[np.ndarray] = None  # (K, len(TRAJ_FIELDS)) float64, the chosen plan
    end_state: Optional[np.ndarray] = None  # (3,) [d_f, s_d_f, T] of the chosen plan
    cost: float = float("inf")  # total cost of the chosen plan
    terms: Optional[np.ndarray] = None  # (len(COST_TERMS),) per-term cost of the chosen plan
    n_evaluated: int = 0  # candidates generated (polynomials + cost) this cycle
    n_validated: int = 0  # candidates checked for feasibility / collision this cycle
    n_feasible: int = 0  # feasible among the evaluated candidates (where known)
    fallback: bool = False  # the plan came from the fallback sampler (Sparse Planner)
    layer: Optional[str] = None  # which layer made the plan: "planner" or a safety layer (warp_sp.planners.safety.LAYERS)
    planner_failed: bool = False  # the planner itself (incl. its fallback) found nothing feasible
    timings: dict = field(default_factory=dict)  # [s] stage name -> wall time
    info: dict = field(default_factory=dict)


@runtime_checkable
class Planner(Protocol):
    """Plans one cycle.  Optional hooks, looked up by name; wrappers pass them on:

    * ``warm_up(ctx)``: called once before any timed cycle (after one throw-away ``plan``) to load
      kernels and allocate the buffers of the cycles that come rarely (a safety layer's or a
      fallback's);
    * ``prepare(ctx)``: called with each scene's first context before its first timed cycle, for
      the set-up that a scene can need (``PerSceneBox``: the planner of a sampling box that is new
      to the process), so that no timed cycle includes it."""

    name: str

    def reset(self) -> None:
        """Forget per-scenario state (e.g. the FISS+ history cell)."""

    def plan(self, ctx: PlanContext) -> PlanResult: ...
