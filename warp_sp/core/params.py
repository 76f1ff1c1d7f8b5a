"""Frozen, validated parameter dataclasses.

Nothing here is decided at import time: every planner, evaluator and script receives these
objects explicitly.  Units are SI (m, s, rad) unless a field says otherwise.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Optional

import numpy as np


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


def _finite(name: str, *vals: float) -> None:
    for v in vals:
        _check(isinstance(v, (int, float)) and math.isfinite(v), f"{name} must be a finite number, got {v!r}")


@dataclass(frozen=True)
class VehicleParams:
    """Ego vehicle geometry and limits. Defaults: VW Vanagon (commonroad-vehicle-models
    parameters_vehicle3), as used by the FISS+ CommonRoad benchmark."""

    length: float = 4.569  # [m]
    width: float = 1.844  # [m]
    v_max: float = 41.7  # [m/s] speed limit on the Cartesian speed
    a_max: float = 11.5  # [m/s^2] limit on |longitudinal acceleration| (s_dd)
    kappa_max: float = 0.345  # [1/m] = sin(delta_max) / wheelbase, 1.023 rad / 2.472 m
    n_discs: Optional[int] = None  # discs covering the footprint along its length; None: disc_count(length, width)

    def __post_init__(self) -> None:
        _finite("VehicleParams", self.length, self.width, self.v_max, self.a_max, self.kappa_max)
        _check(self.length > 0 and self.width > 0, "VehicleParams: length and width must be > 0")
        _check(self.v_max > 0 and self.a_max > 0 and self.kappa_max > 0, "VehicleParams: limits must be > 0")
        _check(self.n_discs is None or (isinstance(self.n_discs, int) and 1 <= self.n_discs <= MAX_DISCS),
               f"VehicleParams: n_discs must be None or in 1..{MAX_DISCS}")

    @property
    def discs(self) -> int:
        """Number of discs of the ego cover (n_discs, or the disc_count rule when it is None)."""
        return disc_count(self.length, self.width) if self.n_discs is None else int(self.n_discs)

    def cover(self) -> tuple[float, np.ndarray]:
        """(radius [m], offsets (discs,) [m]) of the ego's disc cover, see ``disc_cover``."""
        return disc_cover(self.length, self.width, self.discs)


#: Upper bound of discs per footprint (a 20 m bus still gets a cover with r <= hypot(1.25, w / 2)).
MAX_DISCS = 16


def disc_count(length: float, width: float) -> int:
    """Discs of the cover of a length x width footprint: ceil(length / width) + 1, in 1..MAX_DISCS.

    With n discs the radius is hypot(length / 2n, width / 2), so this rule keeps the lateral
    overshoot r - width / 2 below about 0.21 width (car 4.5 x 1.8: 4 discs, r = 1.06 m;
    truck 12 x 2.7: 6 discs, r = 1.68 m; bike 2 x 0.8: 4 discs, r = 0.47 m)."""
    n = int(math.ceil(float(length) / float(width) - 1e-9)) + 1
    return max(1, min(n, MAX_DISCS))


def disc_cover(length: float, width: float, n: Optional[int] = None) -> tuple[float, np.ndarray]:
    """Cover a length x width rectangle with n equal discs whose centres lie on its long axis.

    Each disc circumscribes one of n equal sub-rectangles (length/n x width), so the union
    contains the rectangle (a conservative cover: rectangles that overlap always have an
    overlapping disc pair).  n = None uses ``disc_count``.  Returns (radius [m], offsets (n,) [m]
    from the centre, along the heading)."""
    if n is None:
        n = disc_count(length, width)
    seg = length / n
    radius = math.hypot(0.5 * seg, 0.5 * width)
    offsets = -0.5 * length + seg * (np.arange(n) + 0.5)
    return radius, offsets


@dataclass(frozen=True)
class CostWeights:
    """Weights of the FISS+ cost (Sparse Planner paper, Eq. 7); the terms are ``CostTerm``.

    The defaults are the project's one cost preset, "ours" (``DEFAULT_COST``): the paper's terms
    and weights but a 10x speed weight (w_v = 1 instead of 0.1) and a 5 s speed cost-to-go
    (t_tail).  With the paper's weights a receding-horizon planner never pays for speeding up (a
    3-5 s plan sees the acceleration cost, not the time it saves), so it stands still at
    intersections and stays below the target speed on highways (docs/design.md).  The paper's
    Eq. 7 as published is ``PAPER_WEIGHTS`` (``--cost paper``)."""

    w_v: float = 1.0  # speed deviation (v_target - s_d)^2 (the paper: 0.1)
    w_a: float = 10.0  # acceleration s_dd^2 + d_dd^2
    w_j: float = 10.0  # jerk s_ddd^2 + d_ddd^2
    w_d: float = 100.0  # obstacle proximity max_i exp(-w_dist * dist_i)
    w_dist: float = 0.1  # [1/m] decay of the proximity term (a shape parameter, not a term weight)
    w_t: float = 1.0  # [1/s] horizon T
    w_lc: float = 10.0  # lateral offset d^2
    t_tail: float = 5.0  # [s] speed cost-to-go: the plan's end speed held t_tail s more (the paper: 0)

    def __post_init__(self) -> None:
        _finite("CostWeights", *self.as_tuple())
        _check(all(w >= 0 for w in self.as_tuple()), "CostWeights: weights must be >= 0")

    def as_tuple(self) -> tuple[float, ...]:
        return (self.w_v, self.w_a, self.w_j, self.w_d, self.w_dist, self.w_t, self.w_lc, self.t_tail)


#: Ours, the one default of the library and of every program (``CostWeights()``, ``--cost ours``).
PLANNING_WEIGHTS = CostWeights()
#: Eq. 7 with the paper's weights (``--cost paper``), the reproduction: w_v = 0.1, no cost-to-go.
PAPER_WEIGHTS = CostWeights(w_v=0.1, t_tail=0.0)
#: the named cost presets of ``--cost`` (warp_sp.core.config.load_config)
COST_PRESETS = {"ours": PLANNING_WEIGHTS, "paper": PAPER_WEIGHTS}
#: the preset that ``CostWeights()``, ``EvalConfig()`` and every program's ``--cost`` default to
DEFAULT_COST = "ours"


def cost_preset_of(weights: "CostWeights") -> str:
    """The name of the preset ``weights`` equal ("ours", "paper"), or "custom"."""
    return next((name for name, w in COST_PRESETS.items() if w == weights), "custom")


class CostTerm(IntEnum):
    """The terms of Eq. 7, in the row order of every (term, N) cost array.  J = sum of the terms.

    ``term.weight`` names its ``CostWeights`` field, ``term.doc`` says what it sums
    (per trajectory point t_k, times dt, unless noted).  The one NumPy implementation is
    ``warp_sp.core.cost.cost_terms``; the Warp kernels (``kernels.frenet``) write the rows in this order."""

    SPEED = 0
    ACCEL = 1
    JERK = 2
    OBSTACLE = 3
    LATERAL = 4
    TIME = 5

    @property
    def label(self) -> str:
        return self.name.lower()

    @property
    def weight(self) -> str:
        return _TERM_INFO[self][0]

    @property
    def doc(self) -> str:
        return _TERM_INFO[self][1]


_TERM_INFO = {
    CostTerm.SPEED: ("w_v", "(v_target - s_d)^2, plus t_tail (v_target - s_d(T))^2 once (the speed cost-to-go)"),
    CostTerm.ACCEL: ("w_a", "s_dd^2 + d_dd^2"),
    CostTerm.JERK: ("w_j", "s_ddd^2 + d_ddd^2"),
    CostTerm.OBSTACLE: ("w_d", "exp(-w_dist * min_i |p - o_i|), obstacle centres present at the step"),
    CostTerm.LATERAL: ("w_lc", "d^2"),
    CostTerm.TIME: ("w_t", "the horizon T [s] (once, not per point)"),
}

#: Row names of the (term, N) cost array, in order (``CostTerm`` labels).  J = sum of the rows.
COST_TERMS = tuple(t.label for t in CostTerm)


@dataclass(frozen=True)
class SamplingGrid:
    """A uniform (d_f, s_d_f, T) end-state grid.

    inclusive=True: np.linspace over [lo, hi] with n samples (the N = 125 ... 1000 baselines).
    inclusive=False: lo + i * (hi - lo) / n, i < n (the paper's dense expert, 0.1 m / 0.5 m/s / 0.1 s).
    Candidate order is d-major: index = (i_d * n_v + i_v) * n_t + i_t.
    """

    n_d: int
    n_v: int
    n_t: int
    d_range: tuple[float, float] = (-1.7, 1.7)  # [m] lateral end offset, positive left
    v_range: tuple[float, float] = (0.0, 14.0)  # [m/s] longitudinal end speed
    t_range: tuple[float, float] = (3.0, 5.0)  # [s] horizon
    inclusive: bool = True

    def __post_init__(self) -> None:
        for name in ("n_d", "n_v", "n_t"):
            n = getattr(self, name)
            _check(isinstance(n, int) and n >= 1, f"SamplingGrid.{name} must be an int >= 1, got {n!r}")
        for name in ("d_range", "v_range", "t_range"):
            lo, hi = getattr(self, name)
            _finite(f"SamplingGrid.{name}", lo, hi)
            _check(lo <= hi, f"SamplingGrid.{name} must have lo <= hi, got {(lo, hi)}")
        _check(self.t_range[0] > 0, "SamplingGrid.t_range must be > 0")
        _check(self.v_range[0] >= 0, "SamplingGrid.v_range must be >= 0")

    # -- constructors ------------------------------------------------------------------
    @classmethod
    def uniform(cls, n_per_axis: int, **kw) -> "SamplingGrid":
        """n x n x n inclusive grid over the default box (N = 125, 216, 512, 1000 for n = 5, 6, 8, 10)."""
        return cls(n_per_axis, n_per_axis, n_per_axis, inclusive=True, **kw)

    @classmethod
    def dense_expert(cls, box: "SamplingGrid | None" = None) -> "SamplingGrid":
        """The paper's dense expert grid: half-open, 0.1 m x 0.5 m/s x 0.1 s over the box.  Over the
        paper's box (-1.7..1.7 m, 0..14 m/s, 3..5 s) that is 34 x 28 x 20 = 19040 candidates."""
        box = box or SAMPLING_BOX
        spacing = (0.1, 0.5, 0.1)
        ns = [max(int(round((hi - lo) / h)), 1) for (lo, hi), h in zip((box.d_range, box.v_range, box.t_range), spacing)]
        return cls(*ns, d_range=box.d_range, v_range=box.v_range, t_range=box.t_range, inclusive=False)

    @classmethod
    def for_n(cls, n: int, box: "SamplingGrid | None" = None) -> "SamplingGrid":
        """The grid planners' grid of size n (``check_grid_size``) over the box (default: the
        paper's): the cubic k x k x k grid for n = k**3, or the dense expert grid for n = EXPERT_N
        (its size over another box differs)."""
        box = box or SAMPLING_BOX
        check_grid_size(n)
        if n == EXPERT_N:
            return cls.dense_expert(box)
        return cls.uniform(grid_side(n), d_range=box.d_range, v_range=box.v_range, t_range=box.t_range)

    def with_t_range(self, t_range: tuple) -> "SamplingGrid":
        """The same grid over another horizon range [s]."""
        from dataclasses import replace
        return replace(self, t_range=tuple(float(v) for v in t_range))

    # -- axes ---------------------------------------------------------------------------
    def _axis(self, rng: tuple[float, float], n: int) -> np.ndarray:
        lo, hi = rng
        if self.inclusive:
            return np.linspace(lo, hi, n) if n > 1 else np.array([0.5 * (lo + hi)])
        return lo + (hi - lo) * np.arange(n) / n

    def axes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return (self._axis(self.d_range, self.n_d), self._axis(self.v_range, self.n_v),
                self._axis(self.t_range, self.n_t))

    @property
    def size(self) -> int:
        return self.n_d * self.n_v * self.n_t

    @property
    def steps(self) -> np.ndarray:
        """(3,) grid spacing per axis (0 for a single-sample axis)."""
        out = []
        for (lo, hi), n in ((self.d_range, self.n_d), (self.v_range, self.n_v), (self.t_range, self.n_t)):
            if n <= 1:
                out.append(0.0)
            else:
                out.append((hi - lo) / ((n - 1) if self.inclusive else n))
        return np.asarray(out)

    @property
    def lower(self) -> np.ndarray:
        return np.array([self.d_range[0], self.v_range[0], self.t_range[0]])

    @property
    def upper(self) -> np.ndarray:
        return np.array([self.d_range[1], self.v_range[1], self.t_range[1]])

    def candidates(self) -> np.ndarray:
        """(N, 3) float32 [d_f, s_d_f, T], d-major order."""
        d, v, t = self.axes()
        g = np.stack(np.meshgrid(d, v, t, indexing="ij"), axis=-1).reshape(-1, 3)
        return g.astype(np.float32)

    def index_of(self, i_d: int, i_v: int, i_t: int) -> int:
        return (i_d * self.n_v + i_v) * self.n_t + i_t

    def unravel(self, index: int) -> tuple[int, int, int]:
        i_d, rem = divmod(int(index), self.n_v * self.n_t)
        i_v, i_t = divmod(rem, self.n_t)
        return i_d, i_v, i_t


#: The dense expert's grid size over the paper's box (34 x 28 x 20), the one grid size that is not a cube.
EXPERT_N = 19040


def grid_side(n: int) -> "int | None":
    """k if n = k**3 (k >= 1), else None."""
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        return None
    k = round(float(n) ** (1.0 / 3.0))
    for c in (k - 1, k, k + 1):
        if c >= 1 and c ** 3 == n:
            return int(c)
    return None


def is_grid_size(n: int) -> bool:
    """Whether the grid planners (FOP, FISS+) take N = n: a cube k**3 or EXPERT_N."""
    return n == EXPERT_N or grid_side(n) is not None


#: the grid planners' N rule in words (``check_grid_size``)
GRID_SIZES = f"a cube k**3 (125, 216, 343, 512, 729, 1000, ...) or {EXPERT_N}"


def check_grid_size(n: int, of: str = "the grid planners") -> None:
    """The grid planners' N rule, in one place: raises ValueError "<n> is not a grid size of <of>;
    allowed: <GRID_SIZES>"."""
    if not is_grid_size(n):
        raise ValueError(f"{n} is not a grid size of {of}; allowed: {GRID_SIZES}")


#: The paper's sampling box (d in [-1.7, 1.7] m, s_d in [0, 14] m/s, T in [3, 5] s); also the
#: CVAE's normalisation box unless its checkpoint says otherwise.
SAMPLING_BOX = SamplingGrid(1, 1, 1)


#: Defaults of the speed-adaptive sampling box (``adaptive_top_speed``).
SPEED_MARGIN = 1.25
SPEED_CAP = 40.0  # [m/s] below the vehicle's v_max (41.7)


def adaptive_top_speed(v0: float, base_top: float = 14.0, margin: float = SPEED_MARGIN, cap: float = SPEED_CAP) -> float:
    """[m/s] top end speed of the sampling box of a scene whose ego starts at v0.

    The paper's box tops out at 14 m/s, which makes a planner brake on a highway and be
    rear-ended by the recorded (non-reacting) traffic.  The adaptive box keeps the paper's top
    for scenes starting below base_top / margin (11.2 m/s) and widens it to
    min(cap, ceil(margin * v0)) for faster ones."""
    if not math.isfinite(v0):
        return float(base_top)
    return float(max(base_top, min(cap, math.ceil(margin * max(v0, 0.0)))))


def sampling_box(t_range: tuple = (3.0, 5.0), d_range: tuple = (-1.7, 1.7), v_range: tuple = (0.0, 14.0)) -> SamplingGrid:
    """A sampling box (a 1 x 1 x 1 ``SamplingGrid`` that only carries the ranges)."""
    return SamplingGrid(1, 1, 1, d_range=tuple(map(float, d_range)), v_range=tuple(map(float, v_range)),
                        t_range=tuple(map(float, t_range)))


@dataclass(frozen=True)
class EvalConfig:
    """Evaluator settings shared by every planner.  ``weights`` defaults to the project's one cost
    preset, "ours" (``CostWeights()``, the programs' ``--cost`` default too); pass
    ``weights=PAPER_WEIGHTS`` for the paper's Eq. 7."""

    dt: float = 0.1  # [s] trajectory sampling step, t_k = k * dt for t_k < T
    max_horizon: float = 5.0  # [s] largest T the evaluator accepts (sets the step capacity)
    check_curvature: bool = True  # |kappa| <= vehicle.kappa_max as a feasibility check
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    weights: CostWeights = field(default_factory=CostWeights)
    min_speed_for_dprime: float = 0.1  # [m/s] below this, d' = d_d / s_d is taken as 0
    check_road: bool = True  # keep the ego footprint inside the path's corridor (ReferencePath.d_left / d_right)
    #: [m] allowed overhang of the corridor: 0.1 m inside the closed loop's off_road tolerance (0.3 m),
    #: so that a plan at the limit is not failed by the exact check on rounding and model error
    road_tolerance: float = 0.2

    def __post_init__(self) -> None:
        _finite("EvalConfig", self.dt, self.max_horizon, self.min_speed_for_dprime, self.road_tolerance)
        _check(self.dt > 0, "EvalConfig.dt must be > 0")
        _check(self.max_horizon > 0, "EvalConfig.max_horizon must be > 0")
        _check(self.road_tolerance >= 0, "EvalConfig.road_tolerance must be >= 0")

    @property
    def max_steps(self) -> int:
        """Step capacity K_max: the number of points of the longest allowed horizon."""
        return n_steps(self.max_horizon, self.dt)

    @property
    def road_window(self) -> float:
        """[m] half window along s over which the road check takes the tightest corridor bound
        (``ReferencePath.table(window)``): the footprint's half diagonal, as far as its corners
        reach along the path; 0 without the check."""
        return math.hypot(0.5 * self.vehicle.length, 0.5 * self.vehicle.width) if self.check_road else 0.0


def n_steps(T: float, dt: float) -> int:
    """Number of trajectory points t_k = k dt with t_k < T (the end point T is not sampled)."""
    return int(math.ceil(T / dt - 1e-4))
