"""The table of planners: one place that says which planners exist and how to build them.

``eval.sweep``, ``eval.closed_loop``, ``eval.figures``, the recorder and the benchmarks loop over
``planner_specs()``; a new sampler or planner is one ``register(PlannerSpec(...))`` call (see the
README's "Adding a sampler" recipe).  ``make_planner`` builds the planner on a given evaluator and
wraps it in the safety layer (``warp_sp.planners.safety``) unless ``PlannerOptions.safety.enabled`` is off.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable, Optional

from ..core.params import SAMPLING_BOX, SPEED_CAP, SPEED_MARGIN, SamplingGrid, adaptive_top_speed
from .safety import SafePlanner, SafetyConfig

#: SP's default sampling temperature (ours; the paper samples at 1).  Chosen on the validation
#: split with the offline metrics (``python -m training.offline_val --temperature 1 2 3``): 2
#: lowered the offline p_B of every model (e.g. 0.133 -> 0.099) at the best cost ratio; 3 helped
#: p_B a little more but cost more.
SP_TEMPERATURE = 2.0


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


@dataclass(frozen=True)
class PlannerOptions:
    """What every planner of a run shares besides its evaluator and N.

    box: the sampling box (its d, s_d and T ranges; the grid sizes are ignored).  The T range is
      the planning horizon range of every grid planner and of the SP fallback; the CVAE sampler
      clips to the box its checkpoint was trained with.
    safety: the safety layer (``enabled=False``: the paper's behaviour).
    checkpoint: the SP checkpoint (None: the bundled default).
    fallback_n: SP's fallback grid size (the paper: 125 = 5 x 5 x 5; 0 = none).
    warm_start: SP adds last cycle's chosen end state to its samples (ours, the default; False =
      the paper's SP).
    sp_temperature: scale of the CVAE prior's standard deviation when SP samples (ours, default
      ``SP_TEMPERATURE`` = 2; 1 = the paper's sampler).
    sp_refine: SP's refinement steps around the chosen end state (ours, ``SamplingPlanner.refine``;
      0 = none, the paper's SP).
    sp_refine_when: "always" (every cycle) or "fallback" (only cycles the fallback planned)."""

    box: SamplingGrid = SAMPLING_BOX
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    checkpoint: Optional[str] = None
    fallback_n: int = 125
    adaptive_speed: bool = True  # widen the speed range for fast scenes (see box_for)
    speed_margin: float = SPEED_MARGIN  # top speed of the box = margin * the scene's initial speed ...
    speed_cap: float = SPEED_CAP  # [m/s] ... at most this (below the vehicle's v_max)
    warm_start: bool = True
    sp_temperature: float = SP_TEMPERATURE
    sp_refine: int = 0
    sp_refine_when: str = "always"

    def __post_init__(self) -> None:
        _check(isinstance(self.box, SamplingGrid), "PlannerOptions.box must be a SamplingGrid")
        _check(isinstance(self.safety, SafetyConfig), "PlannerOptions.safety must be a SafetyConfig")
        _check(isinstance(self.fallback_n, int) and self.fallback_n >= 0, "PlannerOptions.fallback_n must be >= 0")
        _check(math.isfinite(self.speed_margin) and self.speed_margin >= 1.0, "PlannerOptions.speed_margin must be >= 1")
        _check(isinstance(self.sp_temperature, (int, float)) and math.isfinite(self.sp_temperature)
               and self.sp_temperature > 0, "PlannerOptions.sp_temperature must be a number > 0")
        _check(isinstance(self.sp_refine, int) and not isinstance(self.sp_refine, bool) and self.sp_refine >= 0,
               "PlannerOptions.sp_refine must be an int >= 0")
        from .sampling import REFINE_WHEN
        _check(self.sp_refine_when in REFINE_WHEN, f"PlannerOptions.sp_refine_when must be one of {REFINE_WHEN}")
        _check(math.isfinite(self.speed_cap) and self.speed_cap >= self.box.v_range[1],
               "PlannerOptions.speed_cap must be >= the box's top speed")

    def grid(self, n: int, box: Optional[SamplingGrid] = None) -> SamplingGrid:
        """The planner grid with n samples over ``box`` (default: this options' box)."""
        return SamplingGrid.for_n(n, box=box or self.box)

    def box_for(self, v0: float) -> SamplingGrid:
        """The sampling box of a scene whose ego starts at v0 [m/s].

        The paper's box tops out at 14 m/s, which makes a planner brake on a highway and be
        rear-ended by the recorded (non-reacting) traffic.  With ``adaptive_speed`` the top speed
        becomes max(box top, min(speed_cap, ceil(speed_margin * v0))): scenes starting below
        14 / 1.25 = 11.2 m/s keep the paper's box exactly; faster ones get room to keep up."""
        lo, hi = self.box.v_range
        if self.adaptive_speed:
            hi = adaptive_top_speed(v0, hi, self.speed_margin, self.speed_cap)
        if hi == self.box.v_range[1]:
            return self.box
        return SamplingGrid(1, 1, 1, d_range=self.box.d_range, v_range=(lo, hi), t_range=self.box.t_range)

    def as_dict(self) -> dict:
        from dataclasses import asdict
        return {"d_range": list(self.box.d_range), "v_range": list(self.box.v_range),
                "t_range": list(self.box.t_range), "safety": asdict(self.safety), "checkpoint": self.checkpoint,
                "fallback_n": self.fallback_n, "adaptive_speed": self.adaptive_speed,
                "speed_margin": self.speed_margin, "speed_cap": self.speed_cap, "warm_start": self.warm_start,
                "sp_temperature": self.sp_temperature, "sp_refine": self.sp_refine,
                "sp_refine_when": self.sp_refine_when}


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

    def plan(self, ctx):
        return self._planner(self.box_of(ctx)).plan(ctx)


# --- the built-in planners ---------------------------------------------------------------------
def _grid_n(n: int) -> None:
    if n == 19040:
        return
    k = round(n ** (1.0 / 3.0))
    if k ** 3 != n:
        raise ValueError(f"N = {n} is not a cube (125, 216, 512, 1000, ...) nor 19040 (the dense expert)")


def _fop(n, evaluator, options):
    from .sampling import GridSampler, SamplingPlanner
    return SamplingPlanner(GridSampler(options.grid(n)), evaluator, name=f"FOP-{n}")


def _fiss(n, evaluator, options):
    from .fiss import FissPlusPlanner
    return FissPlusPlanner(options.grid(n), evaluator, name=f"FISS+-{n}")


_MODELS: dict = {}


def _sp(n, evaluator, options):
    from .sparse import DEFAULT_CHECKPOINT, _torch_device, load_checkpoint, make_sparse_planner
    key = (str(options.checkpoint or DEFAULT_CHECKPOINT), _torch_device(evaluator))
    if key not in _MODELS:  # one model per checkpoint and device, shared by every SP planner
        _MODELS[key] = load_checkpoint(key[0], device=key[1])[0]
    return make_sparse_planner(n, evaluator, model=_MODELS[key], fallback_n=options.fallback_n,
                               fallback_box=options.box, warm_start=options.warm_start,
                               temperature=float(options.sp_temperature), refine=options.sp_refine,
                               refine_when=options.sp_refine_when)


def _ensure_builtins() -> None:
    if "fop" in _REGISTRY:
        return
    register(PlannerSpec("fop", "FOP", _fop, default_n=(125, 1000), paper_n=(125, 216, 512, 1000),
                         valid_n=_grid_n, doc="Frenet Optimal Planner over a cubic grid (or the 19040 expert grid)"))
    register(PlannerSpec("fiss", "FISS+", _fiss, default_n=(125, 1000), paper_n=(125, 216, 512, 1000),
                         valid_n=_grid_n, doc="FISS+ heuristic search + continuous refinement"))
    register(PlannerSpec("sp", "SP", _sp, default_n=(16, 64), paper_n=(1, 8, 16, 64, 125, 216, 512, 1000),
                         has_fallback=True, needs_checkpoint=True,
                         doc="Sparse Planner: CVAE samples, FOP-125 fallback"))


__all__ = ["PlannerOptions", "PlannerSpec", "register", "unregister", "planner_specs", "get_spec", "label_of",
           "make_planner"]
