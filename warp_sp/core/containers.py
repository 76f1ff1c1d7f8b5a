"""Typed containers for the planner's inputs and outputs.

Four kinds of data are kept apart:

* ``ReferencePath``    the static road: a fine arc-length table of the reference line;
* ``ObstaclePrediction`` the predicted obstacle footprints per scenario step;
* ``EgoState``          the ego's Frenet start state;
* ``CandidateResults``  the evaluator's outputs for N candidates; ``BestPlan`` its chosen plans.

Shapes and units are written where each field is declared.  Arrays are float32 unless noted
(float64 is accepted and converted where the evaluator uploads them).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

# Rejection-reason bits of CandidateResults.reasons (an int32 bitmask, 0 = feasible).
REJECT_SPEED = 1  # Cartesian speed > v_max
REJECT_ACCEL = 2  # |s_dd| > a_max
REJECT_CURVATURE = 4  # |kappa| > kappa_max (only with EvalConfig.check_curvature)
REJECT_OFF_PATH = 8  # s leaves the reference path's arc-length range, or 1 - kappa_r d <= 0
REJECT_COLLISION = 16  # an ego disc overlaps an obstacle disc at the same step
REJECT_INVALID = 32  # NaN/inf candidate or T outside (0, max_horizon] (only without validation)
REJECT_OFF_ROAD = 64  # the ego footprint leaves the drivable corridor [d_right, d_left] (EvalConfig.check_road)
REJECT_NAMES = {REJECT_SPEED: "speed", REJECT_ACCEL: "accel", REJECT_CURVATURE: "curvature",
                REJECT_OFF_PATH: "off_path", REJECT_COLLISION: "collision", REJECT_INVALID: "invalid",
                REJECT_OFF_ROAD: "off_road"}

# Columns of a trajectory array (…, K, TRAJ_FIELDS).
TRAJ_FIELDS = ("t", "x", "y", "theta", "kappa", "v", "a", "s", "s_d", "s_dd", "d", "d_d", "d_dd",
               "s_ddd", "d_ddd")
TRAJ = {name: i for i, name in enumerate(TRAJ_FIELDS)}

#: Columns of ReferencePath.table() (the evaluator's road table).
ROAD_COLUMNS = 8
#: [m] what an infinite corridor bound becomes in the table: finite, so that interpolating between
#: two unconstrained samples stays finite (inf * 0 would be NaN), and far beyond any footprint.
CORRIDOR_NONE = 1.0e6


@dataclass
class ReferencePath:
    """The reference line as a uniform arc-length table (built by ``warp_sp.core.refpath``).

    Sample i is at arc length s[0] + i * ds.  theta is unwrapped (continuous), so it can be
    interpolated linearly.  d_left / d_right are the drivable corridor (``warp_sp.scenes.corridor``):
    the lateral offsets, along the normal of each sample, between which the road is free;
    None means no constraint (+inf / -inf)."""

    s: np.ndarray  # (M,) [m] arc length, uniform spacing ds, M >= 2
    x: np.ndarray  # (M,) [m] world x
    y: np.ndarray  # (M,) [m] world y
    theta: np.ndarray  # (M,) [rad] tangent heading, unwrapped
    kappa: np.ndarray  # (M,) [1/m] curvature, positive turning left
    dkappa: np.ndarray  # (M,) [1/m^2] d kappa / d s
    ds: float  # [m] table spacing
    d_left: Optional[np.ndarray] = None  # (M,) [m] left corridor bound (+inf: none), d_left >= d_right
    d_right: Optional[np.ndarray] = None  # (M,) [m] right corridor bound (-inf: none)

    def __post_init__(self) -> None:
        arrays = [np.asarray(getattr(self, k), dtype=np.float64) for k in ("s", "x", "y", "theta", "kappa", "dkappa")]
        m = arrays[0].shape
        if len(m) != 1 or m[0] < 2:
            raise ValueError(f"ReferencePath needs at least 2 samples, got shape {m}")
        for k, a in zip(("s", "x", "y", "theta", "kappa", "dkappa"), arrays):
            if a.shape != m:
                raise ValueError(f"ReferencePath.{k} has shape {a.shape}, expected {m}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"ReferencePath.{k} contains NaN or inf")
            setattr(self, k, a)
        if not (self.ds > 0):
            raise ValueError(f"ReferencePath.ds must be > 0, got {self.ds}")
        for k, default in (("d_left", np.inf), ("d_right", -np.inf)):
            v = getattr(self, k)
            a = np.full(m, default) if v is None else np.asarray(v, dtype=np.float64)
            if a.shape != m:
                raise ValueError(f"ReferencePath.{k} has shape {a.shape}, expected {m}")
            if np.isnan(a).any():
                raise ValueError(f"ReferencePath.{k} contains NaN")
            setattr(self, k, a)
        if np.any(self.d_left < self.d_right):
            raise ValueError("ReferencePath: d_left < d_right at some samples (empty corridor)")

    @property
    def length(self) -> float:
        """[m] arc length covered by the table."""
        return float(self.s[-1] - self.s[0])

    @property
    def xy(self) -> np.ndarray:
        return np.stack([self.x, self.y], axis=-1)

    @property
    def has_corridor(self) -> bool:
        """True if some sample has a finite corridor bound."""
        return bool(np.isfinite(self.d_left).any() or np.isfinite(self.d_right).any())

    def with_corridor(self, d_left, d_right) -> "ReferencePath":
        """The same path with the corridor bounds d_left, d_right ((M,) [m])."""
        return ReferencePath(self.s, self.x, self.y, self.theta, self.kappa, self.dkappa, self.ds, d_left, d_right)

    def table(self, window: float = 0.0) -> np.ndarray:
        """(M, ROAD_COLUMNS) float32 [x, y, theta, kappa, dkappa, d_left, d_right, 0] for upload to
        the evaluator.  window [m]: the corridor columns hold the tightest bound within
        ceil(window / ds) samples on either side (the stretch of road a footprint centred at the
        sample covers); infinite bounds are written as ±CORRIDOR_NONE."""
        from scipy.ndimage import maximum_filter1d, minimum_filter1d

        if not (window >= 0 and math.isfinite(window)):
            raise ValueError(f"ReferencePath.table: window must be a finite number >= 0, got {window!r}")
        dl, dr = self.d_left, self.d_right
        n = int(math.ceil(window / self.ds - 1e-9))
        if n > 0:
            dl = minimum_filter1d(dl, 2 * n + 1, mode="nearest")
            dr = maximum_filter1d(dr, 2 * n + 1, mode="nearest")
        t = np.zeros((len(self.s), ROAD_COLUMNS), dtype=np.float32)
        t[:, 0], t[:, 1], t[:, 2], t[:, 3], t[:, 4] = self.x, self.y, self.theta, self.kappa, self.dkappa
        t[:, 5] = np.clip(dl, -CORRIDOR_NONE, CORRIDOR_NONE)
        t[:, 6] = np.clip(dr, -CORRIDOR_NONE, CORRIDOR_NONE)
        return t


@dataclass
class EgoState:
    """Ego Frenet start state along the reference path (d positive to the left)."""

    s: float  # [m]
    s_d: float  # [m/s]
    s_dd: float  # [m/s^2]
    d: float  # [m]
    d_d: float  # [m/s] d d / d t
    d_dd: float  # [m/s^2]

    def as_array(self) -> np.ndarray:
        """(6,) float64 [s, s_d, s_dd, d, d_d, d_dd]."""
        return np.array([self.s, self.s_d, self.s_dd, self.d, self.d_d, self.d_dd], dtype=np.float64)

    @classmethod
    def from_array(cls, a) -> "EgoState":
        a = np.asarray(a, dtype=np.float64).reshape(-1)
        if a.shape != (6,):
            raise ValueError(f"EgoState needs 6 values (s, s_d, s_dd, d, d_d, d_dd), got {a.shape}")
        return cls(*map(float, a))

    def validate(self) -> None:
        if not np.all(np.isfinite(self.as_array())):
            raise ValueError(f"EgoState contains NaN or inf: {self}")


@dataclass
class ObstaclePrediction:
    """Predicted obstacle footprints per scenario step (dt = 0.1 s).

    Step index j is absolute scenario time step j; the evaluator reads steps t0 + k for a plan
    starting at step t0.  Obstacles absent at a step have valid = False there and are skipped.
    Each obstacle footprint is a length x width rectangle centred on center, rotated by heading;
    the evaluator covers it with ``disc_count(length, width)`` discs (see ``warp_sp.core.params.disc_cover``)."""

    center: np.ndarray  # (S, M, 2) [m] footprint centre in world coordinates
    heading: np.ndarray  # (S, M) [rad]
    valid: np.ndarray  # (S, M) bool, obstacle present at that step
    length: np.ndarray  # (M,) [m] footprint length (along heading)
    width: np.ndarray  # (M,) [m] footprint width
    ids: Optional[np.ndarray] = None  # (M,) int CommonRoad obstacle ids, for reports

    def __post_init__(self) -> None:
        self.center = np.asarray(self.center, dtype=np.float64)
        self.heading = np.asarray(self.heading, dtype=np.float64)
        self.valid = np.asarray(self.valid, dtype=bool)
        self.length = np.asarray(self.length, dtype=np.float64).reshape(-1)
        self.width = np.asarray(self.width, dtype=np.float64).reshape(-1)
        if self.center.ndim != 3 or self.center.shape[2] != 2:
            raise ValueError(f"ObstaclePrediction.center must be (S, M, 2), got {self.center.shape}")
        S, M, _ = self.center.shape
        for k, shp in (("heading", (S, M)), ("valid", (S, M)), ("length", (M,)), ("width", (M,))):
            if getattr(self, k).shape != shp:
                raise ValueError(f"ObstaclePrediction.{k} has shape {getattr(self, k).shape}, expected {shp}")
        bad = self.valid & ~(np.isfinite(self.center).all(-1) & np.isfinite(self.heading))
        if bad.any():
            raise ValueError("ObstaclePrediction has NaN/inf poses at valid steps")

    @property
    def n_steps(self) -> int:
        return self.center.shape[0]

    @property
    def n_obstacles(self) -> int:
        return self.center.shape[1]

    @classmethod
    def empty(cls, n_steps: int = 1) -> "ObstaclePrediction":
        return cls(np.zeros((n_steps, 0, 2)), np.zeros((n_steps, 0)), np.zeros((n_steps, 0), bool),
                   np.zeros(0), np.zeros(0))

    @classmethod
    def static(cls, boxes, n_steps: int) -> "ObstaclePrediction":
        """Obstacles that stand still for n_steps steps. boxes: (M, 5) [x, y, heading, length, width]."""
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
        M = len(b)
        center = np.broadcast_to(b[None, :, :2], (n_steps, M, 2)).copy()
        heading = np.broadcast_to(b[None, :, 2], (n_steps, M)).copy()
        return cls(center, heading, np.ones((n_steps, M), bool), b[:, 3], b[:, 4])

    def concat(self, other: "ObstaclePrediction") -> "ObstaclePrediction":
        """Obstacles of both predictions (step counts must match)."""
        if other.n_steps != self.n_steps:
            raise ValueError("ObstaclePrediction.concat: step counts differ")
        ids = None
        if self.ids is not None and other.ids is not None:
            ids = np.concatenate([self.ids, other.ids])
        return ObstaclePrediction(np.concatenate([self.center, other.center], 1),
                                  np.concatenate([self.heading, other.heading], 1),
                                  np.concatenate([self.valid, other.valid], 1),
                                  np.concatenate([self.length, other.length]),
                                  np.concatenate([self.width, other.width]), ids)


@dataclass
class PlanningProblem:
    """One planning problem for the evaluator: static road, predictions, start state, goal speed."""

    path: ReferencePath
    obstacles: ObstaclePrediction
    ego: EgoState
    v_target: float  # [m/s] target speed of the cost's speed term
    t0: int = 0  # absolute scenario step of the plan start (index into obstacles)
    #: [m] the arc length the footprint's front must not pass (with the road check; REJECT_OFF_ROAD):
    #: the end of the mapped road while a goal is still to come (``warp_sp.sim.goal_timing``); inf: none
    s_max: float = math.inf


class CandidateResults:
    """Evaluator outputs for N candidates (per problem when batched: a leading (P,) axis).

    Every field is read lazily, on first access, from the evaluator's reusable buffers: as
    numpy (views on the CPU, a copy from CUDA), torch (views, CPU or CUDA) or Warp arrays
    (whole buffers, not cut to N), as the call's ``output`` asked.  Nothing is read from the
    device before a field is accessed (``best`` reads one int per problem).  The buffers are
    overwritten by the next call; copy what you keep.

    cost     (N,) float32, +inf where infeasible
    feasible (N,) bool
    reasons  (N,) int32 bitmask of REJECT_* (0 = feasible)
    terms    (len(COST_TERMS), N) float32, raw cost per term (feasible or not)
    best     int (or (P,) int64 when batched): argmin of cost, -1 if none feasible
    n_steps  (N,) int32 points per candidate, t_k < T
    traj     (N, K_max, len(TRAJ_FIELDS)) float32 if requested (else None); rows >= n_steps are 0
    """

    _FIELDS = ("cost", "feasible", "reasons", "terms", "best", "n_steps", "traj")

    def __init__(self, reader):
        self._reader = reader  # name -> value, supplied by the evaluator
        self._cache: dict = {}

    def _get(self, name: str):
        if name not in self._cache:
            self._cache[name] = self._reader(name)
        return self._cache[name]

    cost = property(lambda self: self._get("cost"))
    feasible = property(lambda self: self._get("feasible"))
    reasons = property(lambda self: self._get("reasons"))
    terms = property(lambda self: self._get("terms"))
    best = property(lambda self: self._get("best"))
    n_steps = property(lambda self: self._get("n_steps"))
    traj = property(lambda self: self._get("traj"))

    @property
    def total(self):
        """(N,) raw total cost (sum of terms), also for infeasible candidates."""
        return self.terms.sum(0) if self.terms.ndim == 2 else self.terms.sum(-2)

    def __repr__(self) -> str:
        return f"CandidateResults(read={sorted(self._cache)})"


@dataclass
class BestPlan:
    """The cheapest feasible candidate of each of P problems, read from the device in one copy.

    ``index`` is -1 (and cost inf, the rest 0) for a problem without a feasible candidate."""

    index: np.ndarray  # (P,) int64 candidate index, -1 if none feasible
    cost: np.ndarray  # (P,) float64 total cost
    terms: np.ndarray  # (P, len(COST_TERMS)) float64
    end_state: np.ndarray  # (P, 3) float64 [d_f [m], s_d_f [m/s], T [s]]
    n_steps: np.ndarray  # (P,) int64 points of the trajectory
    n_feasible: np.ndarray  # (P,) int64 feasible candidates of the pass
    traj: np.ndarray  # (P, K_max, len(TRAJ_FIELDS)) float64, rows >= n_steps are 0

    def trajectory(self, p: int = 0) -> Optional[np.ndarray]:
        """(n_steps, len(TRAJ_FIELDS)) of problem p, or None if it has no feasible candidate."""
        if self.index[p] < 0:
            return None
        return self.traj[p, : int(self.n_steps[p])]
