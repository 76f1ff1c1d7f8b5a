"""Built scenes cached as compact arrays: the closed loop without CommonRoad or shapely.

Building a scene (``warp_sp.scenes.scenario.build_scene``: CommonRoad parsing, routing, the reference
path, the resampled predictions) needs commonroad-io and commonroad-route-planner, which the GPU
machine lacks, and about 0.75 s per file.  ``save_scene`` stores what the closed loop, the
planners and the expert recorder read from a built scene; ``load_scene`` gives it back as a
``CachedScene``, which needs only numpy (and OpenCV for its BEV renderer):

* the reference path table, the obstacle prediction (centres, headings, presence per step,
  sizes, ids), the initial Frenet state and pose, the target speed, the time budget and time
  bases, the route end;
* the CommonRoad goal as arrays (``GoalArrays``: time-step, velocity and orientation intervals
  and the position shapes: rectangles and polygons as vertex rings, circles, shape groups,
  lanelet-based goals as the lanelet polygons CommonRoad makes of them);
* the lanelet outlines near the route, for the off-road check;
* the BEV map arrays of ``warp_sp.scenes.bev.BevScene`` (the obstacle boxes are derived from the
  prediction on load, exactly as ``BevScene.from_commonroad(..., prediction=...)`` does).

``CachedScene`` has the scene attributes the Episode, the planners and the recorder use, and
numpy versions of the closed loop's independent checks as methods (``collides``,
``min_obstacle_distance``, ``off_road``, ``is_goal_reached``, ``reached_path_end``);
``warp_sp.sim.closed_loop`` calls these methods when the scene has them.

Precision (``CacheConfig.precision``):

* ``"exact"``: every float64 array bit for bit; a run on the loaded scene is identical to a run
  on the built one.
* ``"compact"`` (default): float64 arrays quantised (path x / y 1e-5 m, headings and curvature
  1e-7, obstacle centres 1e-4 m, obstacle headings 1e-6 rad, lanelet outlines 1e-4 m), delta
  coded, byte-shuffled and xz-compressed; the initial state and pose, the goal and all scalars
  stay exact.  The errors are far below the recordings' own accuracy, but the evaluator's float32
  inputs can change in the last bit, so a run can differ from the built scene's in rare near-ties.

File format (one ``.npz`` per scene, two members): ``header`` (JSON as uint8: format version,
code key, source SHA-1, library versions, scalars, the array table) and ``payload`` (the arrays'
bytes, xz-compressed).  A cache folder holds ``<scenario_id>.npz`` files and ``index.json``
(one entry per scenario, skipped ones with their reason).  An entry is rebuilt when its source
file's SHA-1, the code key (a hash of the scene-building code: ``CODE_FILES``, ``CODE_CONTAINERS``, ``CODE_PARAMS``) or the library
versions change; ``load_scene`` refuses an entry written by other scene code.

CLI: ``python -m warp_sp.scenes.scene_cache build|pack|export-bev|info`` (``tools/build_scene_cache.py``).
"""
from __future__ import annotations

import argparse
import hashlib
import io
import json
import lzma
import math
import os
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional, Sequence, Union

import numpy as np

from ..core.containers import EgoState, ObstaclePrediction, PlanningProblem, ReferencePath

FORMAT_VERSION = 2  # 2: the drivable corridor (ReferencePath.d_left / d_right)
#: files whose content decides what a built scene contains (their hash is the cache's code key);
#: a change of what this module stores or how it encodes it bumps FORMAT_VERSION instead
CODE_FILES = ("warp_sp/scenes/scenario.py", "warp_sp/core/refpath.py", "warp_sp/scenes/bev.py", "warp_sp/scenes/corridor.py")
#: the containers a scene is made of (hashed by source, so that a change to another container of
#: warp_sp.core.containers, such as the evaluator's results, keeps the built scenes)
CODE_CONTAINERS = ("ReferencePath", "EgoState", "ObstaclePrediction", "PlanningProblem", "ROAD_COLUMNS",
                   "CORRIDOR_NONE")
#: what the scene code takes from warp_sp.core.params (hashed by source or value, so that a change
#: elsewhere in params.py, such as a cost weight, does not invalidate the built scenes)
CODE_PARAMS = ("adaptive_top_speed", "sampling_box", "SamplingGrid", "SAMPLING_BOX", "SPEED_MARGIN", "SPEED_CAP")
#: libraries whose version changes a built scene (checked where they are installed: at build time)
LIBRARIES = ("commonroad-io", "commonroad-route-planner", "scipy", "numpy")
PRECISIONS = ("compact", "exact")
from ..core.paths import CHECKOUT as _PKG_ROOT  # noqa: E402
_TWO_PI = 2.0 * np.pi  # commonroad.TWO_PI

PathLike = Union[str, os.PathLike]


class CacheError(ValueError):
    """A cache file or folder cannot be used; the message names it."""


@dataclass(frozen=True)
class CacheConfig:
    """How scenes are stored.

    precision: "compact" (quantised float64 arrays, see the module docstring) or "exact".
    offroad_margin_m: lanelets whose outline comes within this distance of the reference path
      are kept for the off-road check (the ego stays within |d| <= ~2 m of the path plus its
      half diagonal, so 20 m loses nothing)."""

    precision: str = "compact"
    offroad_margin_m: float = 20.0

    def __post_init__(self) -> None:
        if self.precision not in PRECISIONS:
            raise ValueError(f"CacheConfig.precision must be one of {PRECISIONS}, got {self.precision!r}")
        if not (math.isfinite(self.offroad_margin_m) and self.offroad_margin_m > 0):
            raise ValueError("CacheConfig.offroad_margin_m must be a finite number > 0")


#: quantum [unit of the array] and delta order per float64 array in "compact" precision
_QUANTA = {"path_x": (1e-5, 2), "path_y": (1e-5, 2), "path_theta": (1e-7, 2), "path_kappa": (1e-7, 2),
           "path_dkappa": (1e-6, 1), "path_s": (1e-6, 2), "obs_center": (1e-4, 2), "obs_heading": (1e-5, 1),
           "offroad_left": (1e-4, 1), "offroad_right": (1e-4, 1)}


def code_key() -> str:
    """SHA-1 (16 hex digits) of the scene-building code (``CODE_FILES``, the ``CODE_CONTAINERS`` of
    warp_sp.core.containers, the ``CODE_PARAMS`` of warp_sp.core.params) of this checkout."""
    import inspect

    from ..core import containers

    from ..core import params

    h = hashlib.sha1()
    for rel in CODE_FILES:
        p = _PKG_ROOT / rel
        h.update(rel.encode())
        h.update(p.read_bytes() if p.is_file() else b"<missing>")
    for name in CODE_CONTAINERS:
        obj = getattr(containers, name)
        h.update(f"containers.{name}".encode())
        h.update((inspect.getsource(obj) if isinstance(obj, type) else repr(obj)).encode())
    for name in CODE_PARAMS:
        obj = getattr(params, name)
        h.update(f"params.{name}".encode())
        h.update((inspect.getsource(obj) if callable(obj) else repr(obj)).encode())
    return h.hexdigest()[:16]


def library_versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version
    out = {}
    for name in LIBRARIES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def file_sha1(path: PathLike) -> str:
    return hashlib.sha1(Path(path).read_bytes()).hexdigest()


# ---------------------------------------------------------------------------------------------
# array codec: a scene is one JSON header + one compressed byte payload
# ---------------------------------------------------------------------------------------------
def _small_int(i: np.ndarray) -> np.ndarray:
    lo, hi = (int(i.min()), int(i.max())) if i.size else (0, 0)
    for dt in (np.int8, np.int16, np.int32):
        info = np.iinfo(dt)
        if info.min <= lo and hi <= info.max:
            return i.astype(dt)
    return i.astype(np.int64)


class _Writer:
    def __init__(self, precision: str):
        self.precision = precision
        self.table: dict = {}
        self.parts: list = []
        self.offset = 0

    def _raw(self, name: str, a: np.ndarray, **info) -> None:
        a = np.ascontiguousarray(a)
        if a.dtype.byteorder == ">":
            a = a.astype(a.dtype.newbyteorder("<"))
        b = a.tobytes()
        if a.dtype.itemsize > 1 and a.size > 1:  # byte shuffle: plane k holds byte k of every element
            b = np.frombuffer(b, np.uint8).reshape(-1, a.dtype.itemsize).T.tobytes()
            info["shuffle"] = True
        self.table[name] = {"dtype": a.dtype.str, "shape": list(a.shape), "offset": self.offset, "nbytes": len(b),
                            **info}
        self.parts.append(b)
        self.offset += len(b)

    def array(self, name: str, a) -> None:
        """Stored exactly (any dtype)."""
        self._raw(name, np.asarray(a))

    def floats(self, name: str, a, key: Optional[str] = None) -> None:
        """A float64 array: exact, or quantised + delta coded in "compact" precision."""
        a = np.asarray(a, dtype=np.float64)
        q = _QUANTA.get(key or name) if self.precision == "compact" else None
        if q is None or a.size == 0:
            self._raw(name, a)
            return
        quantum, order = q
        r = np.rint(a / quantum)
        if not (np.isfinite(r).all() and (np.abs(r) < 2.0 ** 62).all()):
            self._raw(name, a)  # out of the quantiser's range: keep exact
            return
        i = (r.T if r.ndim == 2 else r).astype(np.int64).reshape(-1)  # (K, 2): x column, then y column
        for _ in range(order):
            i = np.diff(i, prepend=np.int64(0))
        self._raw(name, _small_int(i), quantum=quantum, order=order, fshape=list(a.shape))

    def finish(self) -> bytes:
        return lzma.compress(b"".join(self.parts), preset=9 | lzma.PRESET_EXTREME)


class _Reader:
    def __init__(self, table: dict, payload: bytes, name: str):
        self.table = table
        self.payload = payload
        self.name = name

    def __contains__(self, key: str) -> bool:
        return key in self.table

    def get(self, key: str) -> np.ndarray:
        e = self.table.get(key)
        if e is None:
            raise CacheError(f"{self.name}: array {key!r} missing")
        b = self.payload[e["offset"]: e["offset"] + e["nbytes"]]
        dt = np.dtype(e["dtype"])
        if e.get("shuffle"):
            b = np.frombuffer(b, np.uint8).reshape(dt.itemsize, -1).T.tobytes()
        a = np.frombuffer(b, dtype=dt).reshape(e["shape"]).copy()
        if "quantum" in e:
            i = a.astype(np.int64)
            for _ in range(int(e["order"])):
                i = np.cumsum(i)
            shape = e["fshape"]
            a = i * float(e["quantum"])
            a = a.reshape(shape[::-1]).T.copy() if len(shape) == 2 else a.reshape(shape)
        return a


# ---------------------------------------------------------------------------------------------
# geometry (numpy only)
# ---------------------------------------------------------------------------------------------
def _corners(x, y, heading, length, width) -> np.ndarray:
    """(..., 4, 2) corners of oriented rectangles (``warp_sp.scenes.bev.box_corners``'s convention)."""
    x, y, heading, length, width = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64)
                                                         for a in (x, y, heading, length, width)))
    c, s = np.cos(heading), np.sin(heading)
    dx = np.array([0.5, 0.5, -0.5, -0.5]) * length[..., None]
    dy = np.array([0.5, -0.5, -0.5, 0.5]) * width[..., None]
    return np.stack([x[..., None] + c[..., None] * dx - s[..., None] * dy,
                     y[..., None] + s[..., None] * dx + c[..., None] * dy], axis=-1)


def rects_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether closed oriented rectangles intersect (touching counts), by the separating-axis test.

    a, b: (..., 5) [x, y, heading, length, width], broadcast against each other -> (...,) bool.
    The four candidate axes are the rectangles' own; on an axis of a the projection radius of b is
    hb |cos(tb - ta)| + wb |sin(tb - ta)| (hb, wb: half length and width), and the same for b."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    ca, sa, cb, sb = np.cos(a[..., 2]), np.sin(a[..., 2]), np.cos(b[..., 2]), np.sin(b[..., 2])
    ha, wa, hb, wb = 0.5 * a[..., 3], 0.5 * a[..., 4], 0.5 * b[..., 3], 0.5 * b[..., 4]
    c = np.abs(ca * cb + sa * sb)  # |cos(tb - ta)|
    s = np.abs(ca * sb - sa * cb)  # |sin(tb - ta)|
    sep = np.abs(dx * ca + dy * sa) > ha + hb * c + wb * s
    sep |= np.abs(dy * ca - dx * sa) > wa + hb * s + wb * c
    sep |= np.abs(dx * cb + dy * sb) > hb + ha * c + wa * s
    sep |= np.abs(dy * cb - dx * sb) > wb + ha * s + wa * c
    return ~sep


def _point_segment_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of points p (..., 2) to segments a-b (..., 2) (broadcast)."""
    ax, ay = a[..., 0], a[..., 1]
    abx, aby = b[..., 0] - ax, b[..., 1] - ay
    px, py = p[..., 0] - ax, p[..., 1] - ay
    den = abx * abx + aby * aby
    t = np.clip((px * abx + py * aby) / np.where(den > 0, den, 1.0), 0.0, 1.0)
    return np.hypot(px - t * abx, py - t * aby)


def rect_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[m] distance between closed oriented rectangles a (5,) and b (M, 5): 0 where they
    intersect, else the smallest corner-to-edge distance either way (exact for convex shapes)."""
    a = np.asarray(a, dtype=np.float64).reshape(5)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 5)
    ca = _corners(*a)  # (4, 2)
    cb = _corners(b[:, 0], b[:, 1], b[:, 2], b[:, 3], b[:, 4])  # (M, 4, 2)
    ea0, ea1 = ca, np.roll(ca, -1, axis=0)  # (4, 2) edges of a
    eb0, eb1 = cb, np.roll(cb, -1, axis=1)  # (M, 4, 2) edges of b
    # corners of b against edges of a: (M, 4 corners, 4 edges)
    d1 = _point_segment_dist(cb[:, :, None, :], ea0[None, None], ea1[None, None]).min(axis=(1, 2))
    # corners of a against edges of b
    d2 = _point_segment_dist(ca[None, :, None, :], eb0[:, None], eb1[:, None]).min(axis=(1, 2))
    d = np.minimum(d1, d2)
    return np.where(rects_overlap(a[None], b), 0.0, d)


def points_in_polygon(pts: np.ndarray, ring: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Closed point-in-polygon test (boundary included, as shapely's ``intersects``): even-odd
    ray crossing, plus points within ``tol`` of an edge.  pts (n, 2), ring (K, 2) (closed or not)."""
    p = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    r = np.asarray(ring, dtype=np.float64).reshape(-1, 2)
    if len(r) and np.array_equal(r[0], r[-1]):
        r = r[:-1]
    if len(r) < 2:
        return np.zeros(len(p), bool)
    a, b = r, np.roll(r, -1, axis=0)
    px, py = p[:, 0:1], p[:, 1:2]
    ax, ay, bx, by = a[None, :, 0], a[None, :, 1], b[None, :, 0], b[None, :, 1]
    straddle = (ay > py) != (by > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = ax + (py - ay) * (bx - ax) / (by - ay)
    cross = straddle & (px < xint)
    inside = (np.count_nonzero(cross, axis=1) % 2) == 1
    on_edge = (_point_segment_dist(p[:, None, :], a[None], b[None]) <= tol).any(axis=1)
    return inside | on_edge


def _segment_params(p0: np.ndarray, p1: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Parameters t in (0, 1) along p0->p1 where it crosses the segments a-b (m, 2)."""
    r = p1 - p0
    s = b - a
    den = r[0] * s[:, 1] - r[1] * s[:, 0]
    qp = a - p0
    ok = np.abs(den) > 1e-15
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (qp[:, 0] * s[:, 1] - qp[:, 1] * s[:, 0]) / den
        u = (qp[:, 0] * r[1] - qp[:, 1] * r[0]) / den
    hit = ok & (t > 0) & (t < 1) & (u >= 0) & (u <= 1)
    return t[hit]


#: [m] a footprint point within this distance of a lanelet counts as on the road: closes the
#: millimetre gaps between neighbouring lanelets of converted maps and tolerates a centimetre at the edge
OFFROAD_TOL_M = 0.3  # [m] the same tolerance as warp_sp.scenes.scenario.off_road (a kerb overhang; coarse lanelet outlines)


class LaneletArea:
    """The lanelet polygons of a scene, prepared for footprint tests (``off_road``)."""

    def __init__(self, rings: Sequence[np.ndarray]):
        self.rings = [np.asarray(r, dtype=np.float64).reshape(-1, 2) for r in rings]
        rs = [r[:-1] if len(r) > 1 and np.array_equal(r[0], r[-1]) else r for r in self.rings]
        lens = np.array([len(r) for r in rs], np.int64)
        self.n = len(rs)
        self.ea = np.concatenate(rs) if rs else np.zeros((0, 2))
        self.eb = np.concatenate([np.roll(r, -1, axis=0) for r in rs]) if rs else np.zeros((0, 2))
        self.poly = np.repeat(np.arange(self.n), lens)
        self.ebox = np.concatenate([np.minimum(self.ea, self.eb), np.maximum(self.ea, self.eb)], 1)
        self.pbox = np.array([[*r.min(0), *r.max(0)] for r in rs]).reshape(-1, 4)

    def _inside(self, pts: np.ndarray, edges: np.ndarray) -> np.ndarray:
        """(m,) whether each point lies inside (even-odd) at least one of the polygons whose edges
        are ``edges`` (indices into ea/eb, grouped by polygon)."""
        a, b = self.ea[edges], self.eb[edges]
        py, px = pts[:, 1:2], pts[:, 0:1]
        straddle = (a[None, :, 1] > py) != (b[None, :, 1] > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            xint = a[None, :, 0] + (py - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / (b[None, :, 1] - a[None, :, 1])
        cross = (straddle & (px < xint)).astype(np.int64)
        poly = self.poly[edges]
        starts = np.r_[0, np.nonzero(np.diff(poly))[0] + 1]
        return ((np.add.reduceat(cross, starts, axis=1) % 2) == 1).any(axis=1)

    def off_road(self, corners: np.ndarray, tol: float = OFFROAD_TOL_M, min_piece_m: float = 1e-3,
                 spacing_m: float = 0.05) -> bool:
        """Whether the closed rectangle ``corners`` (4, 2) leaves the union of the polygons by more than
        ``tol``: some point of it lies farther than ``tol`` from every polygon.

        Each footprint edge is cut where it crosses a polygon edge; inside one piece the containment
        in every polygon is constant, so the corners and one point per piece longer than
        ``min_piece_m`` decide what is covered.  Uncovered pieces are sampled every ``spacing_m``
        and compared with ``tol``.  A part of the footprint that leaves the road therefore shows on
        its edges (a hole of the road wholly inside the footprint is not looked for)."""
        c = np.asarray(corners, dtype=np.float64)
        lo, hi = c.min(0) - tol, c.max(0) + tol
        pb = self.pbox
        near = (pb[:, 0] <= hi[0]) & (pb[:, 2] >= lo[0]) & (pb[:, 1] <= hi[1]) & (pb[:, 3] >= lo[1])
        if not near.any():
            return True
        edges = np.nonzero(near[self.poly])[0]
        eb = self.ebox[edges]
        hit = edges[(eb[:, 0] <= hi[0]) & (eb[:, 2] >= lo[0]) & (eb[:, 1] <= hi[1]) & (eb[:, 3] >= lo[1])]
        pts, pieces = [c, c.mean(0, keepdims=True)], []
        for k in range(4):
            p0, p1 = c[k], c[(k + 1) % 4]
            t = np.unique(np.r_[0.0, _segment_params(p0, p1, self.ea[hit], self.eb[hit]), 1.0])
            L = float(np.hypot(*(p1 - p0)))
            keep = np.diff(t) * L > min_piece_m
            mid = 0.5 * (t[:-1] + t[1:])
            pts.append(p0 + mid[keep, None] * (p1 - p0))
            pieces += [(p0, p1, t0, t1, L) for t0, t1 in zip(t[:-1][keep], t[1:][keep])]
        pts = np.concatenate(pts)
        covered = self._inside(pts, edges)
        if covered.all():
            return False
        probe = [pts[:5][~covered[:5]]]  # uncovered corners / centre
        for (p0, p1, t0, t1, L), cov in zip(pieces, covered[5:]):
            if not cov:
                m = max(int(math.ceil((t1 - t0) * L / spacing_m)), 1)
                f = t0 + (t1 - t0) * (np.arange(m) + 0.5) / m
                probe.append(p0 + f[:, None] * (p1 - p0))
        probe = np.concatenate(probe)
        d = _point_segment_dist(probe[:, None, :], self.ea[edges][None], self.eb[edges][None]).min(axis=1)
        return bool((d > tol).any())


def footprint_off_road(corners: np.ndarray, area: LaneletArea, tol: float = OFFROAD_TOL_M) -> bool:
    """``LaneletArea.off_road`` (the function form)."""
    return area.off_road(corners, tol)


# ---------------------------------------------------------------------------------------------
# the goal
# ---------------------------------------------------------------------------------------------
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
                raise CacheError(f"goal position shape {type(sh).__name__} is not supported")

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
            raise AssertionError("goal orientation interval wider than pi (CommonRoad's AngleInterval asserts)")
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


# ---------------------------------------------------------------------------------------------
# the cached scene
# ---------------------------------------------------------------------------------------------
class CachedScene:
    """A planner-ready scene loaded from the cache (the attributes of ``warp_sp.scenes.scenario.Scene``
    that the closed loop, the planners and the recorder use, without the CommonRoad objects).

    Checks (numpy only; ``warp_sp.sim.closed_loop`` calls them instead of the module functions):
    ``collides`` / ``min_obstacle_distance`` (exact oriented rectangles), ``off_road`` (footprint
    against the lanelet outlines), ``is_goal_reached`` (``GoalArrays``), ``reached_path_end``."""

    def __init__(self, *, scenario_id: str, path: ReferencePath, obstacles: ObstaclePrediction,
                 initial_state: EgoState, initial_pose: tuple, v_target: float, n_steps: int, t_start: int,
                 dt: float, dt_source: float, dt_header: float, capped: bool, s_route_end: float,
                 path_length_m: float, goal: GoalArrays, goal_reachable: Optional[bool],
                 route_lanelet_ids: list, goal_lanelet_ids: list, ego_duplicate_ids: list,
                 offroad_bounds: list, bev_arrays: Optional[dict], origin, source: str = "", source_sha1: str = "",
                 precision: str = "exact", meta: Optional[dict] = None):
        self.scenario_id = scenario_id
        self.path = path
        self.obstacles = obstacles
        self.initial_state = initial_state
        self.initial_pose = tuple(float(v) for v in initial_pose)
        self.v_target = float(v_target)
        self.n_steps = int(n_steps)
        self.t_start = int(t_start)
        self.dt = float(dt)
        self.dt_source = float(dt_source)
        self.dt_header = float(dt_header)
        self.capped = bool(capped)
        self.s_route_end = float(s_route_end)
        self.path_length_m = float(path_length_m)
        self.goal = goal
        self.goal_reachable = goal_reachable
        self.route_lanelet_ids = list(route_lanelet_ids)
        self.goal_lanelet_ids = list(goal_lanelet_ids)
        self.ego_duplicate_ids = list(ego_duplicate_ids)
        self.offroad_bounds = [(np.asarray(lb, dtype=np.float64).reshape(-1, 2),
                                np.asarray(rb, dtype=np.float64).reshape(-1, 2)) for lb, rb in offroad_bounds]
        self.offroad_rings = [ring_of_bounds(lb, rb) for lb, rb in self.offroad_bounds]
        self.lanelet_area = LaneletArea(self.offroad_rings)
        self._step_boxes: tuple = (None, None, None)  # (step, boxes (k, 5), half diagonals (k,))
        self.bev_arrays = bev_arrays  # BevScene.to_arrays() without the obstacle boxes (None: dropped)
        self.origin = np.asarray(origin, dtype=np.float64).reshape(2)  # [m] world position of the stored (0, 0)
        self.source = source
        self.source_sha1 = source_sha1
        self.precision = precision
        self.meta = meta or {}
        self._bev = None
        self._ob_boxes = None

    # -- Scene interface -------------------------------------------------------------------------
    def problem(self, ego: EgoState, t0: int) -> PlanningProblem:
        return PlanningProblem(path=self.path, obstacles=self.obstacles, ego=ego, v_target=float(self.v_target),
                               t0=int(t0))

    @property
    def n_obstacles(self) -> int:
        return self.obstacles.n_obstacles

    @property
    def bev_scene(self):
        """The ``warp_sp.scenes.bev.BevScene`` (map arrays + the prediction's boxes), built on first use."""
        if self._bev is None:
            from .bev import BevScene

            if self.bev_arrays is None:
                raise CacheError(f"{self.scenario_id}: this cache entry was packed without its BEV arrays "
                                 f"(pack --drop-bev); use the full cache")

            boxes = BevScene.from_prediction([], [], np.zeros((0, 2)), self.obstacles, origin=self.origin)
            self._bev = BevScene.from_arrays({**self.bev_arrays, "obstacle_boxes": boxes.obstacle_boxes,
                                              "obstacle_valid": boxes.obstacle_valid})
        return self._bev

    # -- checks ----------------------------------------------------------------------------------
    def _boxes_at(self, step: int) -> tuple:
        """(boxes (k, 5) [x, y, heading, length, width], half diagonals (k,)) of the obstacles present
        at ``step`` (the last step's are kept: the closed loop checks one step several times)."""
        if self._step_boxes[0] == step:
            return self._step_boxes[1:]
        ob = self.obstacles
        if step < 0 or step >= ob.n_steps:
            b = np.zeros((0, 5))
        else:
            idx = np.nonzero(ob.valid[step])[0]
            b = np.empty((len(idx), 5))
            b[:, :2] = ob.center[step, idx]
            b[:, 2] = ob.heading[step, idx]
            b[:, 3] = ob.length[idx]
            b[:, 4] = ob.width[idx]
        r = 0.5 * np.hypot(b[:, 3], b[:, 4])
        self._step_boxes = (step, b, r)
        return b, r

    def collides(self, x: float, y: float, heading: float, step: int, ego_length: float, ego_width: float) -> bool:
        b, r = self._boxes_at(step)
        if len(b) == 0:
            return False
        reach = r + 0.5 * math.hypot(ego_length, ego_width)  # bounding circles first
        near = (b[:, 0] - x) ** 2 + (b[:, 1] - y) ** 2 <= reach * reach * (1 + 1e-9) + 1e-9
        if not near.any():
            return False
        return bool(rects_overlap(np.array([x, y, heading, ego_length, ego_width]), b[near]).any())

    def min_obstacle_distance(self, x: float, y: float, heading: float, step: int, ego_length: float,
                              ego_width: float) -> float:
        b, r = self._boxes_at(step)
        if len(b) == 0:
            return float("inf")
        cd = np.hypot(b[:, 0] - x, b[:, 1] - y)  # the rectangle distance lies in [cd - r_ego - r, cd]
        near = cd - r - 0.5 * math.hypot(ego_length, ego_width) <= cd.min() + 1e-9
        return float(rect_distance(np.array([x, y, heading, ego_length, ego_width]), b[near]).min())

    def off_road(self, x: float, y: float, heading: float, ego_length: float, ego_width: float) -> bool:
        return self.lanelet_area.off_road(_corners(x, y, heading, ego_length, ego_width))

    def is_goal_reached(self, x: float, y: float, heading: float, speed: float, step: int) -> bool:
        """As ``warp_sp.scenes.scenario.is_goal_reached``: the step in the file's time base, the heading
        wrapped to (-pi, pi] and shifted by +-2 pi."""
        ts = step * self.dt / self.dt_source
        if abs(ts - round(ts)) < 1e-6:
            ts = int(round(ts))
        if not self.goal.time_ok(ts):  # CommonRoad tests the time step first
            return False
        h = (heading + math.pi) % (2 * math.pi) - math.pi
        for hh in (h, h + 2 * math.pi, h - 2 * math.pi):
            if self.goal.is_reached(float(x), float(y), float(hh), float(speed), ts):
                return True
        return False

    def reached_path_end(self, s: float, tol: Optional[float] = None) -> bool:
        from .scenario import PATH_END_TOL
        return bool(s >= self.s_route_end - (PATH_END_TOL if tol is None else tol))

    def __repr__(self) -> str:
        return (f"CachedScene({self.scenario_id!r}, steps {self.t_start}..{self.n_steps}, "
                f"{self.n_obstacles} obstacles, {self.precision})")


# ---------------------------------------------------------------------------------------------
# scene -> arrays -> scene
# ---------------------------------------------------------------------------------------------
def _lanelet_bounds(scene, margin: float) -> list:
    """World (left, right) bound vertices of the lanelets within ``margin`` of the reference path
    (bounding-box test against path points every ~1 m).  The outline of a lanelet is the left bound
    followed by the reversed right bound (``ring_of_bounds``)."""
    net = scene.scenario.lanelet_network
    pts = scene.path.xy[:: max(int(round(1.0 / scene.path.ds)), 1)]
    out = []
    for ll in net.lanelets:
        left = np.asarray(ll.left_vertices, dtype=np.float64).reshape(-1, 2)
        right = np.asarray(ll.right_vertices, dtype=np.float64).reshape(-1, 2)
        both = np.vstack([left, right])
        lo, hi = both.min(0) - margin, both.max(0) + margin
        if np.any((pts[:, 0] >= lo[0]) & (pts[:, 0] <= hi[0]) & (pts[:, 1] >= lo[1]) & (pts[:, 1] <= hi[1])):
            out.append((left, right))
    return out


def ring_of_bounds(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """A lanelet's outline: left bound + reversed right bound (as ``warp_sp.scenes.bev`` draws it)."""
    return np.vstack([left, right[::-1]])


def _pack_polys(polys: list) -> tuple:
    offs = np.zeros(len(polys) + 1, np.int64)
    if polys:
        offs[1:] = np.cumsum([len(p) for p in polys])
    return (np.concatenate(polys) if polys else np.zeros((0, 2))), offs


def _unpack_polys(xy: np.ndarray, offs: np.ndarray) -> list:
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    return [xy[a:b] for a, b in zip(offs[:-1], offs[1:])]


def _goal_reachable_of(scene) -> Optional[bool]:
    v = getattr(scene, "goal_reachable", None)
    if v is None:
        from . import scenario as _scenario
        fn = getattr(_scenario, "goal_reachable", None)
        if callable(fn):
            v = fn(scene)
    return None if v is None else bool(v)


def cache_scene(scene, config: CacheConfig = CacheConfig()) -> CachedScene:
    """A ``CachedScene`` of a built ``warp_sp.scenes.scenario.Scene`` (CommonRoad needed), as ``save_scene``
    would store it (so that a saved and reloaded scene equals it; "compact" quantises here)."""
    buf = io.BytesIO()
    _write(buf, scene, config)
    buf.seek(0)
    return _read(buf, "<memory>", None)


def _write(f, scene, config: CacheConfig, source_sha1: str = "", drop_bev: bool = False) -> None:
    from ..planners.sparse import bev_scene_of

    if isinstance(scene, CachedScene):
        goal, bounds, bev_arrays, origin = scene.goal, scene.offroad_bounds, scene.bev_arrays, scene.origin
        goal_reachable = scene.goal_reachable
        source_sha1 = source_sha1 or scene.source_sha1
        libs = scene.meta.get("libraries", {})
        key = scene.meta.get("code_key", code_key())
    else:
        goal = GoalArrays.from_commonroad(scene.goal)
        bounds = _lanelet_bounds(scene, config.offroad_margin_m)
        bs = bev_scene_of(scene)
        bev_arrays = {k: v for k, v in bs.to_arrays().items() if k not in ("obstacle_boxes", "obstacle_valid")}
        origin = bev_arrays["origin"]
        goal_reachable = _goal_reachable_of(scene)
        libs = library_versions()
        key = code_key()
    w = _Writer(config.precision)
    p = scene.path
    uniform = bool(np.array_equal(p.s, np.arange(len(p.s)) * p.ds))
    if not uniform:
        w.floats("path_s", p.s)
    for k in ("x", "y", "theta", "kappa", "dkappa"):
        w.floats(f"path_{k}", getattr(p, k))
    for k in ("d_left", "d_right"):  # the corridor, stored as float32 (inf where unconstrained)
        w.array(f"path_{k}", np.asarray(getattr(p, k), dtype=np.float32))
    ob = scene.obstacles
    v = ob.valid
    vt = v.T  # obstacle-major: each obstacle's steps are consecutive (small deltas)
    zeros_elsewhere = not (ob.center[~v].any() or ob.heading[~v].any())
    w.array("obs_valid", np.packbits(vt.reshape(-1)))
    if zeros_elsewhere:
        w.floats("obs_center", ob.center.transpose(1, 0, 2)[vt])
        w.floats("obs_heading", ob.heading.T[vt])
    else:
        w.floats("obs_center_full", ob.center, key="obs_center")
        w.floats("obs_heading_full", ob.heading, key="obs_heading")
    w.array("obs_length", ob.length)
    w.array("obs_width", ob.width)
    if ob.ids is not None:
        w.array("obs_ids", np.asarray(ob.ids, np.int64))
    w.array("initial_state", scene.initial_state.as_array())
    w.array("initial_pose", np.asarray(scene.initial_pose, np.float64))
    w.array("goal_intervals", goal.intervals)
    w.array("goal_ring_xy", goal.ring_xy)
    w.array("goal_ring_offsets", goal.ring_offsets)
    w.array("goal_ring_state", goal.ring_state)
    w.array("goal_circles", goal.circles)
    w.array("goal_has_position", goal.has_position)
    o = np.asarray(origin, np.float64)
    w.array("origin", o)
    for j, side in enumerate(("left", "right")):  # bounds shared by neighbouring lanelets repeat exactly
        xy, offs = _pack_polys([b[j] - o for b in bounds])
        w.floats(f"offroad_{side}", xy)
        w.array(f"offroad_{side}_offsets", offs)
    if bev_arrays is not None and not drop_bev:
        for k, a in bev_arrays.items():
            if k != "origin":
                w.array(f"bev_{k}", a)
    header = {
        "format": FORMAT_VERSION, "code_key": key, "precision": config.precision,
        "offroad_margin_m": config.offroad_margin_m, "source": Path(getattr(scene, "source", "") or "").name,
        "source_sha1": source_sha1, "libraries": libs, "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "scenario_id": scene.scenario_id, "path_ds": float(p.ds), "path_n": int(len(p.s)), "path_uniform": uniform,
        "obs_shape": [int(ob.n_steps), int(ob.n_obstacles)], "obs_zeros_elsewhere": bool(zeros_elsewhere),
        "v_target": float(scene.v_target), "n_steps": int(scene.n_steps), "t_start": int(scene.t_start),
        "dt": float(scene.dt), "dt_source": float(scene.dt_source), "dt_header": float(getattr(scene, "dt_header", scene.dt_source)),
        "capped": bool(scene.capped), "s_route_end": float(scene.s_route_end),
        "path_length_m": float(getattr(scene, "path_length_m", 0.0)), "goal_reachable": goal_reachable,
        "route_lanelet_ids": [int(i) for i in getattr(scene, "route_lanelet_ids", [])],
        "goal_lanelet_ids": [int(i) for i in getattr(scene, "goal_lanelet_ids", [])],
        "ego_duplicate_ids": [int(i) for i in getattr(scene, "ego_duplicate_ids", [])],
        "arrays": w.table,
    }
    payload = w.finish()
    np.savez(f, header=np.frombuffer(zlib.compress(json.dumps(header).encode(), 9), np.uint8),
             payload=np.frombuffer(payload, np.uint8))


def save_scene(scene, path: PathLike, config: CacheConfig = CacheConfig(), source_sha1: Optional[str] = None,
               drop_bev: bool = False) -> int:
    """Write a built ``Scene`` (or a ``CachedScene``) to ``path`` (.npz); returns the file size [B].

    source_sha1: SHA-1 of the scenario file (default: computed from ``scene.source``).
    drop_bev: leave out the BEV map arrays (the expert recorder on the GPU does not render BEVs;
      ``export_bev`` writes the dataset's scenes/ from the full cache)."""
    path = Path(path)
    if source_sha1 is None:
        src = getattr(scene, "source", "")
        source_sha1 = file_sha1(src) if (src and Path(src).is_file()) else getattr(scene, "source_sha1", "")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        _write(f, scene, config, source_sha1, drop_bev)
    os.replace(tmp, path)
    return path.stat().st_size


def read_header(path: PathLike) -> dict:
    """The JSON header of a cache file (format, code key, source SHA-1, ...)."""
    try:
        with np.load(path) as d:
            return json.loads(zlib.decompress(bytes(d["header"])).decode())
    except (OSError, ValueError, KeyError, json.JSONDecodeError, zlib.error) as e:
        raise CacheError(f"{path}: not a scene cache file ({type(e).__name__}: {e})") from None


def load_scene(path: PathLike, code: Optional[str] = "current") -> CachedScene:
    """Load a cache file.  Raises CacheError (naming the file) for another format version, or, unless
    ``code`` is None, for an entry written by other scene code than ``code`` ("current": this
    checkout's ``code_key()``)."""
    try:
        with open(path, "rb") as f:
            return _read(f, str(path), code_key() if code == "current" else code)
    except OSError as e:
        raise CacheError(f"{path}: cannot read ({e})") from None


def _read(f, name: str, code: Optional[str]) -> CachedScene:
    try:
        with np.load(f) as d:
            header = json.loads(zlib.decompress(bytes(d["header"])).decode())
            payload = lzma.decompress(bytes(d["payload"]))
    except (OSError, ValueError, KeyError, lzma.LZMAError, json.JSONDecodeError, zlib.error) as e:
        raise CacheError(f"{name}: not a scene cache file ({type(e).__name__}: {e})") from None
    if header.get("format") != FORMAT_VERSION:
        raise CacheError(f"{name}: cache format {header.get('format')} (this code reads {FORMAT_VERSION}); rebuild it")
    if code is not None and header.get("code_key") != code:
        raise CacheError(f"{name}: built by other scene code (key {header.get('code_key')}, this checkout {code}); "
                         f"rebuild the cache (python -m warp_sp.scenes.scene_cache build ...)")
    r = _Reader(header["arrays"], payload, name)
    ds, n = float(header["path_ds"]), int(header["path_n"])
    s = np.arange(n) * ds if header["path_uniform"] else r.get("path_s")
    path = ReferencePath(s=s, x=r.get("path_x"), y=r.get("path_y"), theta=r.get("path_theta"),
                         kappa=r.get("path_kappa"), dkappa=r.get("path_dkappa"), ds=ds,
                         d_left=r.get("path_d_left").astype(np.float64), d_right=r.get("path_d_right").astype(np.float64))
    S, M = header["obs_shape"]
    vt = np.unpackbits(r.get("obs_valid"))[: S * M].astype(bool).reshape(M, S)
    if header["obs_zeros_elsewhere"]:
        c = np.zeros((M, S, 2))
        h = np.zeros((M, S))
        c[vt] = r.get("obs_center").reshape(-1, 2)
        h[vt] = r.get("obs_heading").reshape(-1)
        center, heading = c.transpose(1, 0, 2), h.T
    else:
        center, heading = r.get("obs_center_full"), r.get("obs_heading_full")
    obstacles = ObstaclePrediction(np.ascontiguousarray(center), np.ascontiguousarray(heading),
                                   np.ascontiguousarray(vt.T), r.get("obs_length"), r.get("obs_width"),
                                   r.get("obs_ids") if "obs_ids" in r else None)
    goal = GoalArrays(r.get("goal_intervals"), r.get("goal_ring_xy"), r.get("goal_ring_offsets"),
                      r.get("goal_ring_state"), r.get("goal_circles"), r.get("goal_has_position"))
    o = r.get("origin")
    bev = {k[len("bev_"):]: r.get(k) for k in header["arrays"] if k.startswith("bev_")}
    bev = {**bev, "origin": o} if bev else None
    lefts = _unpack_polys(r.get("offroad_left"), r.get("offroad_left_offsets"))
    rights = _unpack_polys(r.get("offroad_right"), r.get("offroad_right_offsets"))
    bounds = [(lb + o, rb + o) for lb, rb in zip(lefts, rights)]
    pose = r.get("initial_pose")
    return CachedScene(
        scenario_id=header["scenario_id"], path=path, obstacles=obstacles,
        initial_state=EgoState.from_array(r.get("initial_state")), initial_pose=tuple(float(v) for v in pose),
        v_target=header["v_target"], n_steps=header["n_steps"], t_start=header["t_start"], dt=header["dt"],
        dt_source=header["dt_source"], dt_header=header["dt_header"], capped=header["capped"],
        s_route_end=header["s_route_end"], path_length_m=header["path_length_m"], goal=goal,
        goal_reachable=header["goal_reachable"], route_lanelet_ids=header["route_lanelet_ids"],
        goal_lanelet_ids=header["goal_lanelet_ids"], ego_duplicate_ids=header["ego_duplicate_ids"],
        offroad_bounds=bounds, bev_arrays=bev, origin=o, source=header["source"], source_sha1=header["source_sha1"],
        precision=header["precision"], meta={k: header[k] for k in ("code_key", "libraries", "created", "format")})


# ---------------------------------------------------------------------------------------------
# cache folders
# ---------------------------------------------------------------------------------------------
INDEX = "index.json"


class SceneCache:
    """A cache folder: ``index.json`` + ``<scenario_id>.npz`` per built scene.

    ``index.json``: {"format", "code_key", "precision", "entries": {scenario_id: {"file", "status"
    ("ok" | "skipped"), "reason", "bytes", "source_sha1", "split"}}}."""

    def __init__(self, folder: PathLike, code: Optional[str] = "current"):
        self.folder = Path(folder)
        ip = self.folder / INDEX
        if not ip.is_file():
            raise CacheError(f"{self.folder}: no {INDEX} (not a scene cache folder)")
        try:
            self.index = json.loads(ip.read_text(encoding="utf-8"))
        except json.JSONDecodeError as e:
            raise CacheError(f"{ip}: invalid JSON ({e})") from None
        if self.index.get("format") != FORMAT_VERSION:
            raise CacheError(f"{self.folder}: cache format {self.index.get('format')} (this code reads "
                             f"{FORMAT_VERSION}); rebuild it")
        self.code = code_key() if code == "current" else code
        if self.code is not None and self.index.get("code_key") != self.code:
            raise CacheError(f"{self.folder}: built by other scene code (key {self.index.get('code_key')}, this "
                             f"checkout {self.code}); rebuild the cache (python -m warp_sp.scenes.scene_cache build ...)")
        self.entries: dict = self.index.get("entries", {})

    @property
    def ids(self) -> list:
        return sorted(self.entries)

    def __contains__(self, sid: str) -> bool:
        return sid in self.entries

    def __len__(self) -> int:
        return len(self.entries)

    def load(self, sid: str) -> CachedScene:
        """The cached scene; raises ``warp_sp.scenes.scenario.ScenarioError`` with the build's reason for a
        scenario that was skipped when the cache was built, CacheError for an unknown id."""
        e = self.entries.get(sid)
        if e is None:
            raise CacheError(f"{self.folder}: no entry for scenario {sid!r}")
        if e.get("status") != "ok":
            from .scenario import ScenarioError
            raise ScenarioError(e.get("reason", "skipped when the cache was built"))
        return load_scene(self.folder / e["file"], code=self.code)

    def nbytes(self) -> int:
        return sum(int(e.get("bytes", 0)) for e in self.entries.values())


def _write_index(folder: Path, entries: dict, precision: str) -> None:
    idx = {"format": FORMAT_VERSION, "code_key": code_key(), "precision": precision, "libraries": library_versions(),
           "updated": time.strftime("%Y-%m-%dT%H:%M:%S"), "entries": dict(sorted(entries.items()))}
    tmp = folder / (INDEX + ".tmp")
    tmp.write_text(json.dumps(idx, indent=1), encoding="utf-8")
    os.replace(tmp, folder / INDEX)


def entry_is_fresh(folder: Path, entry: Optional[dict], source: PathLike, precision: str,
                   sha1: Optional[str] = None) -> bool:
    """Whether a cache entry still matches its source file, this checkout's scene code, the
    installed libraries and the precision."""
    if not entry:
        return False
    sha1 = sha1 or file_sha1(source)
    if entry.get("source_sha1") != sha1 or entry.get("code_key") != code_key() or \
            entry.get("precision") != precision or entry.get("libraries") != library_versions():
        return False
    return entry.get("status") != "ok" or (folder / entry["file"]).is_file()


def _build_one(args):
    src, folder, config = args
    from .scenario import build_scene, scenario_id_of

    sid = scenario_id_of(src)
    t = time.perf_counter()
    sha1 = file_sha1(src)
    base = {"source": Path(src).name, "source_sha1": sha1, "code_key": code_key(), "precision": config.precision,
            "libraries": library_versions()}
    try:
        scene = build_scene(src)
        nbytes = save_scene(scene, Path(folder) / f"{sid}.npz", config, source_sha1=sha1)
    except Exception as e:  # noqa: BLE001 - a file that cannot be built is an index entry, never fatal
        msg = str(e)
        reason = f"{type(e).__name__}: {msg.split(': ', 1)[1] if msg.startswith(str(src)) else msg}"
        return sid, {**base, "status": "skipped", "reason": reason[:300], "build_s": time.perf_counter() - t}
    return sid, {**base, "status": "ok", "file": f"{sid}.npz", "bytes": nbytes, "build_s": time.perf_counter() - t}


def build_cache(files: Sequence[PathLike], folder: PathLike, config: CacheConfig = CacheConfig(),
                workers: int = 1, progress: bool = True, splits: Optional[dict] = None) -> dict:
    """Build (or refresh) the cache entries of ``files`` in ``folder``; entries whose source, scene
    code, libraries and precision are unchanged are kept.  Returns a summary (counts, bytes, seconds)."""
    from tqdm import tqdm

    from .scenario import scenario_id_of

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    old = {}
    if (folder / INDEX).is_file():
        try:
            old = json.loads((folder / INDEX).read_text(encoding="utf-8")).get("entries", {})
        except json.JSONDecodeError:
            old = {}
    entries = dict(old)
    todo = []
    for f in files:
        sid = scenario_id_of(f)
        if not entry_is_fresh(folder, old.get(sid), f, config.precision):
            todo.append(f)
    t0 = time.perf_counter()
    n_new = 0
    jobs = [(str(f), str(folder), config) for f in todo]
    pool = None
    try:
        if workers > 1 and len(jobs) > 1:
            import multiprocessing as mp
            pool = mp.get_context("spawn").Pool(workers, maxtasksperchild=100)
            it = pool.imap_unordered(_build_one, jobs)
        else:
            it = map(_build_one, jobs)
        bar = tqdm(it, total=len(jobs), desc="scene cache", unit="scn", disable=not progress)
        for i, (sid, entry) in enumerate(bar):
            if splits is not None:
                entry["split"] = splits.get(entry["source"])
            entries[sid] = entry
            n_new += 1
            if i % 50 == 49:
                _write_index(folder, entries, config.precision)
            size = sum(int(e.get("bytes", 0)) for e in entries.values())
            bar.set_postfix(MiB=f"{size / 2 ** 20:.1f}")
        if pool is not None:
            pool.close()
            pool.join()
            pool = None
    finally:
        if pool is not None:
            pool.terminate()
        _write_index(folder, entries, config.precision)
    wanted = {scenario_id_of(f) for f in files}
    sel = [e for sid, e in entries.items() if sid in wanted]
    return {"folder": str(folder), "n_files": len(files), "n_built": n_new, "n_ok": sum(e["status"] == "ok" for e in sel),
            "n_skipped": sum(e["status"] != "ok" for e in sel), "bytes": sum(int(e.get("bytes", 0)) for e in sel),
            "build_s": time.perf_counter() - t0, "precision": config.precision}


def pack_chunks(folder: PathLike, out: PathLike, chunk_mib: float, ids: Optional[Iterable[str]] = None,
                drop_bev: bool = False) -> list:
    """Split a cache folder into chunk folders ``out/chunk-NN`` of at most ``chunk_mib`` MiB each
    (hard links where possible, else copies; with ``drop_bev`` re-written without the BEV map
    arrays), each with its own ``index.json``; skipped entries go into the first chunk.  Returns
    [(chunk folder, n entries, bytes)]."""
    import shutil

    cache = SceneCache(folder)
    out = Path(out)
    sel = cache.ids if ids is None else [i for i in ids if i in cache]
    limit = int(chunk_mib * 2 ** 20)
    if drop_bev:  # sizes without the BEV arrays decide the chunks
        slim = out / "_slim"
        slim.mkdir(parents=True, exist_ok=True)
        entries = {}
        for sid in sel:
            e = dict(cache.entries[sid])
            if e.get("status") == "ok":
                cs = load_scene(cache.folder / e["file"])
                e["bytes"] = save_scene(cs, slim / e["file"], CacheConfig(precision=cs.precision), drop_bev=True)
            entries[sid] = e
        _write_index(slim, entries, cache.index.get("precision", "compact"))
        cache = SceneCache(slim)
    chunks, cur, size = [], {}, 0
    skipped = {sid: cache.entries[sid] for sid in sel if cache.entries[sid].get("status") != "ok"}
    for sid in sel:
        e = cache.entries[sid]
        if e.get("status") != "ok":
            continue
        b = int(e["bytes"])
        if cur and size + b > limit:
            chunks.append(cur)
            cur, size = {}, 0
        cur[sid] = e
        size += b
    if cur or not chunks:
        chunks.append(cur)
    chunks[0].update(skipped)
    result = []
    for k, entries in enumerate(chunks):
        d = out / f"chunk-{k:02d}"
        if d.exists():
            shutil.rmtree(d)
        d.mkdir(parents=True)
        for sid, e in entries.items():
            if e.get("status") == "ok":
                src, dst = cache.folder / e["file"], d / e["file"]
                try:
                    os.link(src, dst)
                except OSError:
                    shutil.copy2(src, dst)
        _write_index(d, entries, cache.index.get("precision", "compact"))
        result.append((str(d), len(entries), sum(int(e.get("bytes", 0)) for e in entries.values())))
    return result


def export_bev(folder: PathLike, out: PathLike, ids: Optional[Iterable[str]] = None) -> int:
    """Write ``out/<id>.npz`` BevScene arrays (``BevScene.save``, as the expert recorder stores them)
    for the cached scenes; returns the number written."""
    cache = SceneCache(folder)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n = 0
    for sid in (cache.ids if ids is None else ids):
        e = cache.entries.get(sid)
        if e is None or e.get("status") != "ok":
            continue
        cache.load(sid).bev_scene.save(out / f"{sid}.npz")
        n += 1
    return n


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------
def _select_files(args) -> list:
    from .splits import SHARED_SCENARIOS, load_split

    if args.files:
        missing = [f for f in args.files if not Path(f).is_file()]
        if missing:
            raise CacheError(f"--files: no such file: {missing[0]}")
        return list(args.files)
    root = Path(args.scenarios) if args.scenarios else SHARED_SCENARIOS
    if not root.is_dir():
        raise CacheError(f"--scenarios: no such folder: {root}")
    files = []
    for sp in [s.strip() for s in args.splits.split(",") if s.strip()]:
        names = load_split(sp, usable_only=not args.all)
        if args.limit:
            names = names[: args.limit]
        files += [str(root / n) for n in names]
    return files


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m warp_sp.scenes.scene_cache",
                                 description="Cache built scenes as compact arrays (closed loop without CommonRoad).")
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="build / refresh the cache entries of a split or of files")
    b.add_argument("--out", required=True, metavar="DIR", help="cache folder")
    b.add_argument("--splits", default="train,val", metavar="LIST", help="splits (default train,val)")
    b.add_argument("--scenarios", default=None, metavar="DIR", help="scenario folder (default: the shared collection)")
    b.add_argument("--files", nargs="*", metavar="FILE", help="explicit scenario files instead of --splits")
    b.add_argument("--limit", type=int, default=None, metavar="K", help="at most K files per split")
    b.add_argument("--all", action="store_true", help="also the files data/usable.csv marks unusable")
    b.add_argument("--precision", choices=PRECISIONS, default="compact")
    b.add_argument("--workers", type=int, default=1, metavar="K")
    b.add_argument("--chunk-mib", type=float, default=None, metavar="MiB",
                   help="afterwards split the cache into chunk folders of at most this size (DIR/chunks/chunk-NN)")
    b.add_argument("--drop-bev", action="store_true", help="chunks without the BEV map arrays (see pack)")
    p = sub.add_parser("pack", help="split a cache folder into chunk folders")
    p.add_argument("cache", metavar="DIR")
    p.add_argument("--out", default=None, metavar="DIR", help="default: DIR/chunks")
    p.add_argument("--chunk-mib", type=float, required=True, metavar="MiB")
    p.add_argument("--drop-bev", action="store_true",
                   help="leave out the BEV map arrays (enough for the expert recorder; export-bev needs the full cache)")
    e = sub.add_parser("export-bev", help="write <id>.npz BevScene arrays of the cached scenes (recorder layout)")
    e.add_argument("cache", metavar="DIR")
    e.add_argument("--out", required=True, metavar="DIR")
    i = sub.add_parser("info", help="counts and sizes of a cache folder")
    i.add_argument("cache", metavar="DIR")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "build":
            if args.workers < 1:
                ap.error("--workers must be >= 1")
            from .splits import split_of_files
            files = _select_files(args)
            t = time.perf_counter()
            res = build_cache(files, args.out, CacheConfig(precision=args.precision), workers=args.workers,
                              splits=split_of_files())
            res["MiB"] = res["bytes"] / 2 ** 20
            if args.chunk_mib:
                from .scenario import scenario_id_of
                res["chunks"] = pack_chunks(args.out, Path(args.out) / "chunks", args.chunk_mib,
                                            ids=[scenario_id_of(f) for f in files], drop_bev=args.drop_bev)
            res["wall_s"] = time.perf_counter() - t
            print(json.dumps(res, indent=1))
        elif args.cmd == "pack":
            res = pack_chunks(args.cache, args.out or Path(args.cache) / "chunks", args.chunk_mib,
                              drop_bev=args.drop_bev)
            print(json.dumps([{"folder": f, "entries": n, "MiB": b / 2 ** 20} for f, n, b in res], indent=1))
        elif args.cmd == "export-bev":
            print(json.dumps({"written": export_bev(args.cache, args.out)}))
        else:
            c = SceneCache(args.cache, code=None)
            ok = [e for e in c.entries.values() if e.get("status") == "ok"]
            print(json.dumps({"folder": str(c.folder), "entries": len(c), "ok": len(ok), "skipped": len(c) - len(ok),
                              "MiB": c.nbytes() / 2 ** 20, "code_key": c.index.get("code_key"),
                              "this_checkout": code_key(), "precision": c.index.get("precision")}, indent=1))
    except CacheError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


__all__ = ["CacheConfig", "CacheError", "CachedScene", "GoalArrays", "SceneCache", "cache_scene", "save_scene",
           "load_scene", "read_header", "build_cache", "pack_chunks", "export_bev", "code_key", "rects_overlap",
           "rect_distance", "points_in_polygon", "footprint_off_road", "LaneletArea", "OFFROAD_TOL_M", "FORMAT_VERSION", "CODE_FILES", "CODE_CONTAINERS", "CODE_PARAMS"]

if __name__ == "__main__":
    sys.exit(main())
