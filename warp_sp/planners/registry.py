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

    def prepare(self, ctx) -> bool:
        """Before a scene's first timed cycle: build the planner of its box if the box is new to
        this process, and run one throw-away cycle and its ``warm_up`` on it (its buffers and
        recorded launches), so that the scene's timed cycles do not pay for that set-up.  Returns
        whether a planner was built."""
        top = self.box_of(ctx).v_range[1]
        if top in self._by_top:
            return False
        p = self._planner(self.box_of(ctx))
        p.plan(ctx)
        hook = getattr(p, "warm_up", None)
        if hook is not None:
            hook(ctx)
        p.reset()
        return True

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


def _rnd(n, evaluator, options):
    from .uniform import make_random_planner
    return make_random_planner(n, evaluator, options)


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
    register(PlannerSpec("rnd", "RND", _rnd, default_n=(16, 64), paper_n=(1, 8, 16, 64, 125, 216, 512, 1000),
                         has_fallback=True,
                         doc="the control: N uniform random end states in the box, with SP's warm start and fallback"))
    load_plugins()


# --- planners from other packages ----------------------------------------------------------------
#: the entry-point group through which an installed package adds planners (pyproject.toml:
#: ``[project.entry-points."warp_sp.planners"] NAME = "package.module:OBJECT"``)
ENTRY_POINT_GROUP = "warp_sp.planners"
_PLUGINS: dict = {}  # reference -> the kinds it registered


def _register_object(obj, where: str) -> list:
    """Register what a plugin reference names: a ``PlannerSpec``, a list of them, or a callable that
    returns one or a list (called with no arguments).  Returns the kinds."""
    if callable(obj) and not isinstance(obj, PlannerSpec):
        obj = obj()
    specs = [obj] if isinstance(obj, PlannerSpec) else list(obj) if isinstance(obj, (list, tuple)) else None
    if not specs or not all(isinstance(s, PlannerSpec) for s in specs):
        raise TypeError(f"{where}: expected a PlannerSpec, a list of them, or a callable returning one; "
                        f"got {type(obj).__name__}")
    for s in specs:
        if _REGISTRY.get(s.kind) != s:
            register(s)  # a kind that is taken by another planner is refused
    return [s.kind for s in specs]


def register_from(ref: str) -> list:
    """Register the planners of ``"package.module:object"`` (``--planners package.module:object``:
    a module on the path, no installation needed); returns their kinds.  Raises ValueError with
    one line when the reference cannot be imported or names no ``PlannerSpec``."""
    if ref in _PLUGINS:
        return _PLUGINS[ref]
    mod, sep, attr = ref.partition(":")
    if not (mod and sep and attr):
        raise ValueError(f"{ref!r} is not module:object")
    import importlib
    try:
        obj = getattr(importlib.import_module(mod), attr)
    except (ImportError, AttributeError) as e:
        raise ValueError(f"{ref}: {type(e).__name__}: {e}") from None
    try:
        kinds = _register_object(obj, ref)
    except Exception as e:  # noqa: BLE001  the plugin's own error, in one line
        raise ValueError(f"{ref}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}") from None
    _PLUGINS[ref] = kinds
    return kinds


def load_plugins() -> None:
    """Register the planners of every installed package's ``warp_sp.planners`` entry points (once per
    process; the programs and their worker processes all see them).  A plugin that fails to load is
    reported on stderr in one line and left out."""
    import sys
    from importlib.metadata import entry_points

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        ref = f"entry point {ep.name} ({ep.value})"
        if ref in _PLUGINS:
            continue
        try:
            _PLUGINS[ref] = _register_object(ep.load(), ref)
        except Exception as e:  # noqa: BLE001
            _PLUGINS[ref] = []
            print(f"warp_sp: the planner plugin {ref} is left out: {type(e).__name__}: {e}", file=sys.stderr)


__all__ = ["PlannerOptions", "SP_TEMPERATURE", "PlannerSpec", "register", "unregister", "planner_specs", "get_spec",
           "label_of", "make_planner", "register_from", "load_plugins", "ENTRY_POINT_GROUP"]
