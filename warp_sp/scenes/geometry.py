"""Exact planar geometry of the closed loop's checks, in NumPy (float64): oriented rectangles
(corners, overlap, distance), points in polygons and the lanelet area's footprint test.

One implementation of each, shared by the scenes built from CommonRoad (``warp_sp.scenes.scenario``),
the cached scenes (``warp_sp.scenes.scene_cache``), the BEV rasteriser and the plots.  A rectangle is
(x, y, heading, length, width) [m, m, rad, m, m]: centred at (x, y), its length along the heading.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

#: [m] a footprint point within this distance of a lanelet counts as on the road: closes the
#: millimetre gaps between neighbouring lanelets of converted maps and tolerates a kerb overhang
OFFROAD_TOL_M = 0.3


def rect_corners(x, y, heading, length, width) -> np.ndarray:
    """(..., 4, 2) float64 corners of oriented rectangles (broadcast over the inputs): in the
    rectangle's own frame (+l/2, +w/2), (+l/2, -w/2), (-l/2, -w/2), (-l/2, +w/2), i.e. front-left,
    front-right, rear-right, rear-left."""
    x, y, heading, length, width = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64)
                                                         for a in (x, y, heading, length, width)))
    c, s = np.cos(heading), np.sin(heading)
    dx = np.array([0.5, 0.5, -0.5, -0.5]) * length[..., None]
    dy = np.array([0.5, -0.5, -0.5, 0.5]) * width[..., None]
    return np.stack([x[..., None] + c[..., None] * dx - s[..., None] * dy,
                     y[..., None] + s[..., None] * dx + c[..., None] * dy], axis=-1)


def rect_overlap(x, y, heading, length, width, ox, oy, oheading, olength, owidth) -> np.ndarray:
    """Whether closed oriented rectangles intersect (touching counts, as shapely's ``intersects``),
    by the separating-axis test, broadcast over the inputs -> bool array.

    Rectangle 1: centre (x, y) [m], heading [rad], length along the heading and width [m]; rectangle
    2 likewise (o*).  Two convex polygons are disjoint iff one of their edge normals separates them;
    for rectangles these are the axes u = (cos, sin) and w = (-sin, cos) of both headings, and on an
    axis n they are separated iff |(c2 - c1) . n| > r1(n) + r2(n), r = l/2 |u . n| + w/2 |w . n|."""
    x, y, h, L, W, ox, oy, oh, oL, oW = np.broadcast_arrays(
        *(np.asarray(a, dtype=np.float64) for a in (x, y, heading, length, width, ox, oy, oheading, olength, owidth)))
    c1, s1, c2, s2 = np.cos(h), np.sin(h), np.cos(oh), np.sin(oh)
    dx, dy = ox - x, oy - y
    cc = np.abs(c1 * c2 + s1 * s2)  # |u1 . u2| = |w1 . w2|
    cs = np.abs(c1 * s2 - s1 * c2)  # |u1 . w2| = |w1 . u2|
    sep = np.abs(dx * c1 + dy * s1) > 0.5 * L + 0.5 * (oL * cc + oW * cs)
    sep |= np.abs(-dx * s1 + dy * c1) > 0.5 * W + 0.5 * (oL * cs + oW * cc)
    sep |= np.abs(dx * c2 + dy * s2) > 0.5 * oL + 0.5 * (L * cc + W * cs)
    sep |= np.abs(-dx * s2 + dy * c2) > 0.5 * oW + 0.5 * (L * cs + W * cc)
    return ~sep


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``rect_overlap`` of rectangles given as (..., 5) [x, y, heading, length, width] arrays, broadcast."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return rect_overlap(*(a[..., i] for i in range(5)), *(b[..., i] for i in range(5)))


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
    ca = rect_corners(*a)  # (4, 2)
    cb = rect_corners(b[:, 0], b[:, 1], b[:, 2], b[:, 3], b[:, 4])  # (M, 4, 2)
    ea0, ea1 = ca, np.roll(ca, -1, axis=0)  # (4, 2) edges of a
    eb0, eb1 = cb, np.roll(cb, -1, axis=1)  # (M, 4, 2) edges of b
    # corners of b against edges of a: (M, 4 corners, 4 edges)
    d1 = _point_segment_dist(cb[:, :, None, :], ea0[None, None], ea1[None, None]).min(axis=(1, 2))
    # corners of a against edges of b
    d2 = _point_segment_dist(ca[None, :, None, :], eb0[:, None], eb1[:, None]).min(axis=(1, 2))
    d = np.minimum(d1, d2)
    return np.where(boxes_overlap(a[None], b), 0.0, d)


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


def ring_of_bounds(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """A lanelet's outline: left bound + reversed right bound (as ``warp_sp.scenes.bev`` draws it)."""
    return np.vstack([left, right[::-1]])


def min_center_distance(obstacles, x: float, y: float, step: int) -> float:
    """[m] smallest centre distance ego - obstacle of an ``ObstaclePrediction`` at ``step`` (inf when no
    obstacle is present): the distance of the cost's proximity term (Eq. 7)."""
    ob = obstacles
    if step < 0 or step >= ob.n_steps:
        return float("inf")
    v = ob.valid[step]
    if not v.any():
        return float("inf")
    d = ob.center[step, v] - np.array([x, y])
    return float(np.sqrt(np.min(np.sum(d * d, axis=1))))




#: [s] the horizon and step of ``time_to_collision``'s constant-velocity look-ahead
TTC_HORIZON_S = 5.0
TTC_STEP_S = 0.1
#: [m/s] below this the ego stands: no time-to-collision is defined
TTC_MIN_SPEED = 0.5


def time_to_collision(obstacles, step: int, x: float, y: float, heading: float, speed: float, ego_length: float,
                      ego_width: float, dt: float = 0.1, horizon: float = TTC_HORIZON_S,
                      tau_step: float = TTC_STEP_S) -> float:
    """[s] the ego's time to collision at absolute step ``step``: the first tau in (0, horizon] (on a
    ``tau_step`` grid) at which the ego rectangle, moving on at ``speed`` along ``heading``, overlaps
    an obstacle of the ``ObstaclePrediction`` moving on at its own velocity (its positions at
    ``step`` and ``step + 1``, ``dt`` apart; 0 without a next position): the constant-velocity
    TTC.  inf when nothing is hit within the horizon or the ego stands (speed < TTC_MIN_SPEED)."""
    ob = obstacles
    if speed < TTC_MIN_SPEED or step < 0 or step >= ob.n_steps:
        return float("inf")
    idx = np.nonzero(ob.valid[step])[0]
    if len(idx) == 0:
        return float("inf")
    c = ob.center[step, idx]
    vel = np.zeros_like(c)
    if step + 1 < ob.n_steps:
        nxt = ob.valid[step + 1, idx]
        vel[nxt] = (ob.center[step + 1, idx[nxt]] - c[nxt]) / dt
    ev = np.array([math.cos(heading), math.sin(heading)]) * float(speed)
    r = 0.5 * np.hypot(ob.length[idx], ob.width[idx]) + 0.5 * math.hypot(ego_length, ego_width)
    rel = c - np.array([x, y])
    reach = np.hypot(*(vel - ev).T) * horizon + r  # the relative motion's bound
    near = np.hypot(rel[:, 0], rel[:, 1]) <= reach
    if not near.any():
        return float("inf")
    j = idx[near]
    taus = tau_step * np.arange(1, int(round(horizon / tau_step)) + 1)  # (T,)
    ex = x + ev[0] * taus[:, None]
    ey = y + ev[1] * taus[:, None]
    ox = c[near, 0][None] + vel[near, 0][None] * taus[:, None]
    oy = c[near, 1][None] + vel[near, 1][None] * taus[:, None]
    hit = rect_overlap(ex, ey, heading, ego_length, ego_width, ox, oy, ob.heading[step, j][None],
                       ob.length[j][None], ob.width[j][None]).any(axis=1)
    return float(taus[np.argmax(hit)]) if hit.any() else float("inf")

__all__ = ["OFFROAD_TOL_M", "rect_corners", "rect_overlap", "boxes_overlap", "rect_distance", "points_in_polygon",
           "LaneletArea", "footprint_off_road", "ring_of_bounds", "min_center_distance", "time_to_collision",
           "TTC_HORIZON_S", "TTC_STEP_S", "TTC_MIN_SPEED"]
