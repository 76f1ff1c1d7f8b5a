"""A CommonRoad goal as arrays (``GoalArrays``), and the goal's time windows in planner steps.

``GoalArrays.is_reached`` mirrors commonroad-io's ``GoalRegion.is_reached`` with NumPy only, so a
scene can be checked on a machine without CommonRoad (the scene cache, the GPU machine); the
tests hold it against CommonRoad's own test on the bundled scenarios.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from .geometry import points_in_polygon

_TWO_PI = 2.0 * np.pi  # commonroad.TWO_PI


#: CommonRoad's AngleInterval asserts on an orientation interval wider than pi; so do our goal tests
ANGLE_INTERVAL_ERROR = "goal orientation interval wider than pi (CommonRoad's AngleInterval asserts)"


class GoalShapeError(ValueError):
    """A goal position shape that ``GoalArrays`` cannot represent."""


def step_windows(intervals: Sequence[Optional[tuple]], dt: float, dt_source: float) -> list:
    """The goal states' time-step intervals [(t_lo, t_hi) in the file's time base, or None] as
    intervals of planner steps of ``dt`` s: [(k_lo, k_hi)], k_lo rounded up and k_hi down (an
    open end is 10**9); None where a goal state has no time interval."""
    f = dt_source / dt
    return [None if iv is None else (int(math.ceil(iv[0] * f - 1e-6)),
                                     int(math.floor(iv[1] * f + 1e-6)) if math.isfinite(iv[1]) else 10 ** 9)
            for iv in intervals]


@dataclass
class GoalArrays:
    """A CommonRoad ``GoalRegion`` as arrays; ``is_reached`` mirrors ``GoalRegion.is_reached``.

    intervals: (G, 6) float64 [t_lo, t_hi, v_lo, v_hi, o_lo, o_hi] per goal state (NaN = not
      constrained; the orientation interval as CommonRoad normalised it);
    ring_xy / ring_offsets / ring_state: closed vertex rings of the position shapes (rectangles,
      polygons, lanelet polygons) and the goal state each belongs to;
    circles: (C, 4) [state, cx, cy, r];
    has_position: (G,) bool."""

    intervals: np.ndarray
    ring_xy: np.ndarray
    ring_offsets: np.ndarray
    ring_state: np.ndarray
    circles: np.ndarray
    has_position: np.ndarray

    @property
    def n_states(self) -> int:
        return len(self.intervals)

    def time_intervals(self) -> list:
        """[(t_lo, t_hi)] per goal state in the file's time base, None where it has none."""
        return [None if math.isnan(t_lo) else (float(t_lo), float(t_hi)) for t_lo, t_hi in self.intervals[:, :2]]

    def rings_of(self, g: int) -> list:
        return [self.ring_xy[self.ring_offsets[k]: self.ring_offsets[k + 1]]
                for k in np.nonzero(self.ring_state == g)[0]]

    @classmethod
    def from_commonroad(cls, goal) -> "GoalArrays":
        from commonroad.geometry.shape import Circle, Polygon, Rectangle, ShapeGroup

        rows, rings, ring_state, circles, has_pos = [], [], [], [], []

        def add_shape(sh, g: int) -> None:
            if isinstance(sh, ShapeGroup):
                for s in sh.shapes:
                    add_shape(s, g)
            elif isinstance(sh, Circle):
                c = np.asarray(sh.center, dtype=np.float64).reshape(2)
                circles.append([g, c[0], c[1], float(sh.radius)])
            elif isinstance(sh, (Rectangle, Polygon)):
                rings.append(np.asarray(sh.vertices, dtype=np.float64).reshape(-1, 2))
                ring_state.append(g)
            else:
                raise GoalShapeError(f"goal position shape {type(sh).__name__} is not supported")

        for g, st in enumerate(goal.state_list):
            row = [np.nan] * 6
            for j, attr in enumerate(("time_step", "velocity", "orientation")):
                iv = getattr(st, attr, None) if st.has_value(attr) else None
                if iv is not None:
                    row[2 * j], row[2 * j + 1] = float(iv.start), float(iv.end)
            rows.append(row)
            pos = st.has_value("position")
            has_pos.append(bool(pos))
            if pos:
                add_shape(st.position, g)
        offs = np.zeros(len(rings) + 1, np.int64)
        offs[1:] = np.cumsum([len(r) for r in rings]) if rings else []
        return cls(np.asarray(rows, np.float64).reshape(-1, 6),
                   np.concatenate(rings) if rings else np.zeros((0, 2)), offs,
                   np.asarray(ring_state, np.int64), np.asarray(circles, np.float64).reshape(-1, 4),
                   np.asarray(has_pos, bool))

    @staticmethod
    def _angle_diff(lhs: float, rhs: float) -> float:
        d = math.fmod(lhs - rhs, _TWO_PI)  # commonroad.common.util.vectorized_angle_difference
        return np.arctan2(np.sin(d), np.cos(d))

    def _angle_in(self, value: float, lo: float, hi: float) -> bool:
        width = self._angle_diff(hi, lo)
        if not width >= 0:
            raise AssertionError(ANGLE_INTERVAL_ERROR)
        d = self._angle_diff(value, lo)
        return bool(0 <= d <= width)

    def _position_in(self, g: int, x: float, y: float) -> bool:
        p = np.array([[x, y]])
        for ring in self.rings_of(g):
            if points_in_polygon(p, ring)[0]:
                return True
        for row in self.circles[self.circles[:, 0] == g]:
            if np.greater_equal(row[3], np.linalg.norm(np.array([x, y]) - row[1:3])):
                return True
        return False

    def pose_in(self, g: int, x: float, y: float, orientation: float) -> bool:
        """Whether goal state ``g`` holds the position and orientation (time and speed not checked)."""
        if self.has_position[g] and not self._position_in(g, x, y):
            return False
        o_lo, o_hi = self.intervals[g, 4:6]
        return bool(math.isnan(o_lo) or self._angle_in(orientation, o_lo, o_hi))

    def time_ok(self, time_step) -> bool:
        """Whether some goal state's time-step interval holds ``time_step``."""
        t = self.intervals[:, :2]
        return bool(np.any(np.isnan(t[:, 0]) | ((t[:, 0] <= time_step) & (time_step <= t[:, 1]))))

    def is_reached(self, x: float, y: float, orientation: float, velocity: float, time_step) -> bool:
        for g in range(self.n_states):
            t_lo, t_hi, v_lo, v_hi = self.intervals[g, :4]
            if not math.isnan(t_lo) and not (t_lo <= time_step <= t_hi):
                continue
            if self.pose_in(g, x, y, orientation) and (math.isnan(v_lo) or v_lo <= velocity <= v_hi):
                return True
        return False


__all__ = ["GoalArrays", "GoalShapeError", "step_windows", "ANGLE_INTERVAL_ERROR"]
