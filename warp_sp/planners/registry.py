"""The table of planners: one place that says which planners exist and how to build them.

``eval.sweep``, ``eval.closed_loop``, ``eval.figures``, the recorder and the benchmarks loop over
``planner_specs()``; a new sampler or planner is one ``register(PlannerSpec(...))`` call (see the
README's "Adding a sampler" recipe).  ``make_planner`` builds the planner on a given evaluator and
wraps it in the safety layer (``warp_sp.planners.safety``) unless ``PlannerOptions.safety.enabled`` is off.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from functools import partial
from typing import Callable, Optional

from ..core.params import SamplingGrid, check_grid_size
from .options import SP_TEMPERATURE, PlannerOptions
from .safety import SafePlanner

@dataclass(frozen=True)
class PlannerSpec:
    """One planner kind.

    factory(n, evaluator, options) -> Planner (without the safety layer);
    valid_n(n) -> None or raises ValueError naming the allowed values."""

    kind: str  # CLI name, e.g. "fop"
    label: str  # table / figure label, e.g. "FOP"
    factory: Callable
    default_n: tuple  # N list of the default (bundled) sweep
    paper_n: tuple  # N list of the paper's table
    has_fallback: bool = False  # p_B is reported
    needs_checkpoint: bool = False
    valid_n: Optional[Callable] = None
    doc: str = ""

    def check_n(self, n: int) -> None:
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"{self.label}: N must be an integer >= 1, got {n!r}")
        if self.valid_n is not None:
            self.valid_n(n)


_REGISTRY: dict = {}


def register(spec: PlannerSpec, replace: bool = False) -> PlannerSpec:
    if not isinstance(spec, PlannerSpec):
        raise TypeError("register needs a PlannerSpec")
    if spec.kind in _REGISTRY and not replace:
        raise ValueError(f"planner kind {spec.kind!r} is already registered")
    _REGISTRY[spec.kind] = spec
    return spec


def unregister(kind: str) -> None:
    _REGISTRY.pop(kind, None)


def planner_specs() -> list:
    """Registered planners, in registration order (the tables' row order)."""
    _ensure_builtins()
    return list(_REGISTRY.values())


def get_spec(kind: str) -> PlannerSpec:
    _ensure_builtins()
    if kind not in _REGISTRY:
        raise ValueError(f"unknown planner {kind!r}; registered: {', '.join(_REGISTRY)}")
    return _REGISTRY[kind]


def label_of(kind: str) -> str:
    _ensure_builtins()
    spec = _REGISTRY.get(kind)
    return spec.label if spec is not None else kind


def make_planner(kind: str, n: int, evaluator, options: PlannerOptions = PlannerOptions()):
    """Build planner ``kind`` with N = n on ``evaluator``, wrapped in the safety layer."""
    spec = get_spec(kind)
    spec.check_n(n)
    if options.adaptive_speed:
        inner = PerSceneBox(lambda box: spec.factory(n, evaluator, replace(options, box=box)), options, evaluator)
    else:
        inner = spec.factory(n, evaluator, options)
    if options.safety.enabled:
        return SafePlanner(inner, options.safety)
    return inner


class PerSceneBox:
    """One planner per sampling box: picks the planner of the scene's box (``PlannerOptions.box_for``
    of the scene's initial speed) every cycle, building it on first use.  Planners that share a
    model (SP's CVAE) are built by factories that load it once."""

    def __init__(self, factory: Callable, options: PlannerOptions, evaluator):
        self.factory = factory
        self.options = options
        self.evaluator = evaluator
        self._by_top: dict = {}
        first = self._planner(options.box)
        self.name = first.name

    def _planner(self, box: SamplingGrid):
        key = box.v_range[1]
        p = self._by_top.get(key)
        if p is None:
            p = self._by_top[key] = self.factory(box)
        return p

    def box_of(self, ctx) -> SamplingGrid:
        scene = getattr(ctx, "scene", None)
        pose = getattr(scene, "initial_pose", None)
        v0 = float(pose[3]) if pose is not None else float(ctx.problem.ego.s_d)
        return self.options.box_for(v0)

    def reset(self) -> None:
        for p in self._by_top.values():
            p.reset()

    def warm_up(self, ctx) -> None:
        """The ``warm_up`` of the planner of ``ctx``'s box (built here if new)."""
        hook = getattr(self._planner(self.box_of(ctx)), "warm_up", None)
        if hook is not None:
            hook(ctx)

    def plan(self, ctx):
        return self._planner(self.box_of(ctx)).plan(ctx)


# --- the built-in planners ---------------------------------------------------------------------
def _fop(n, evaluator, options):
    from .sampling import make_fop
    return make_fop(n, evaluator, options)


def _fiss(n, evaluator, options):
    from .fiss import make_fiss
    return make_fiss(n, evaluator, options)


def _sp(n, evaluator, options):
    from .sparse import make_sparse_planner
    return make_sparse_planner(n, evaluator, options)


def _ensure_builtins() -> None:
    if "fop" in _REGISTRY:
        return
    register(PlannerSpec("fop", "FOP", _fop, default_n=(125, 1000), paper_n=(125, 216, 512, 1000),
                         valid_n=partial(check_grid_size, of="fop"), doc="Frenet Optimal Planner over a cubic grid (or the 19040 expert grid)"))
    register(PlannerSpec("fiss", "FISS+", _fiss, default_n=(125, 1000), paper_n=(125, 216, 512, 1000),
                         valid_n=partial(check_grid_size, of="fiss"), doc="FISS+ heuristic search + continuous refinement"))
    register(PlannerSpec("sp", "SP", _sp, default_n=(16, 64), paper_n=(1, 8, 16, 64, 125, 216, 512, 1000),
                         has_fallback=True, needs_checkpoint=True,
                         doc="Sparse Planner: CVAE samples, FOP-125 fallback"))


__all__ = ["PlannerOptions", "SP_TEMPERATURE", "PlannerSpec", "register", "unregister", "planner_specs", "get_spec", "label_of",
           "make_planner"]
