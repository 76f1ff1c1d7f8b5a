"""The drivable corridor along a reference path: lateral free extent of the drivable area.

For every sample i of a ``ReferencePath`` (reference point R_i, left normal n_i) the corridor
is the interval [d_right_i, d_left_i] of lateral offsets d for which R_i + d n_i lies in the
connected piece of (normal line through R_i) ∩ (drivable area) that contains R_i.  The
evaluator (``kernels.frenet``, REJECT_OFF_ROAD) interpolates the bounds at s(t_k) and keeps
the ego footprint inside them.

Algorithm (vectorised, no per-sample Python loop): the normal segments R_i ± reach n_i are
matched with the edges of the drivable area's rings (exterior and holes) through a shapely
STRtree (bounding-box pairs), the exact segment / edge intersections are solved in NumPy, and
the nearest crossing on each side of R_i bounds its piece.  No crossing within ``reach`` on a
side gives ``reach`` there (the road is at least that wide; the evaluator never needs more).

Samples whose reference point lies outside the drivable area (the straight extension beyond
the end of the map, the piece prepended behind the start, a smoothed centre line that cuts a
corner) take the bounds interpolated linearly in s between the nearest inside samples (held
constant beyond the first / last inside sample): the road is assumed to continue as it was, so
plans that look past the end of the map stay possible.  A path with no inside sample at all
gets no constraint (±inf).
"""
from __future__ import annotations

import numpy as np

from ..core.containers import ReferencePath

#: [m] default half-length of the normal segments cast at each sample
DEFAULT_REACH = 10.0


def _ring_edges(geometry) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) (E, 2) float64 end points of every edge of every ring of the (multi)polygon parts."""
    import shapely

    polys = shapely.get_parts(geometry)
    polys = polys[shapely.get_type_id(polys) == 3]  # polygons only (points / lines bound nothing)
    if len(polys) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    rings = shapely.get_rings(polys)  # exteriors and holes
    xy, idx = shapely.get_coordinates(rings, return_index=True)
    same = idx[1:] == idx[:-1]  # consecutive vertices of one ring form an edge (rings are closed)
    return xy[:-1][same], xy[1:][same]


def map_open_ends(lanelet_network):
    """The map's open ends: a shapely MultiLineString of the first edge (left to right vertex) of
    every lanelet without predecessor and the last edge of every lanelet without successor.
    There the drivable area ends because the recording does, not because the road does."""
    import shapely

    segs = []
    for ll in lanelet_network.lanelets:
        lv, rv = np.asarray(ll.left_vertices, float), np.asarray(ll.right_vertices, float)
        if not ll.predecessor:
            segs.append([lv[0], rv[0]])
        if not ll.successor:
            segs.append([lv[-1], rv[-1]])
    return shapely.MultiLineString(segs) if segs else shapely.MultiLineString()


def corridor_bounds(path: ReferencePath, drivable, reach: float = DEFAULT_REACH, open_ends=None,
                    open_tol: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """(d_left, d_right): (M,) float64 [m] lateral free extent of ``drivable`` (a shapely
    (multi)polygon, e.g. ``warp_sp.scenes.scenario.drivable_area(scene)``) about each sample of ``path``,
    d positive to the left; d_right <= 0 <= d_left where the sample lies inside, capped at
    ±reach.  See the module docstring for samples outside the area.

    open_ends: optional line geometry (``map_open_ends``) of boundary pieces that do not bound
    the road; a crossing within ``open_tol`` metres of it is ignored.  Without it, the oblique
    end of a mapped road makes the corridor of the last metres collapse towards the
    reference line (the normal there leaves the area through the end edge)."""
    import shapely

    if not (np.isfinite(reach) and reach > 0):
        raise ValueError(f"corridor_bounds: reach must be a finite number > 0, got {reach!r}")
    M = len(path.s)
    inf = np.full(M, np.inf)
    if drivable is None or shapely.is_empty(drivable):
        return inf, -inf
    A, B = _ring_edges(drivable)
    if len(A) == 0:
        return inf, -inf
    R = path.xy
    n = np.stack([-np.sin(path.theta), np.cos(path.theta)], -1)  # left normal
    inside = shapely.contains_xy(drivable, R[:, 0], R[:, 1])
    if not inside.any():
        return inf, -inf
    # normal segments of the inside samples vs the ring edges: bounding-box candidates, then exact
    rows = np.nonzero(inside)[0]
    segs = shapely.linestrings(np.stack([R[rows] - reach * n[rows], R[rows] + reach * n[rows]], 1))
    tree = shapely.STRtree(shapely.linestrings(np.stack([A, B], 1)))
    li, ei = tree.query(segs)
    P, N = R[rows][li], n[rows][li]
    e = B[ei] - A[ei]
    w = A[ei] - P
    det = e[:, 0] * N[:, 1] - N[:, 0] * e[:, 1]  # solve P + t N = A + u e for (t, u)
    ok = np.abs(det) > 1e-12
    det = np.where(ok, det, 1.0)
    t = (e[:, 0] * w[:, 1] - w[:, 0] * e[:, 1]) / det
    u = (N[:, 0] * w[:, 1] - N[:, 1] * w[:, 0]) / det
    ok &= (u >= -1e-9) & (u <= 1.0 + 1e-9) & (np.abs(t) <= reach)  # a crossing at a vertex counts (rounding)
    if open_ends is not None and not shapely.is_empty(open_ends) and ok.any():
        hit = np.nonzero(ok)[0]
        x = P[hit] + t[hit, None] * N[hit]
        ok[hit[shapely.dwithin(open_ends, shapely.points(x), open_tol)]] = False
    left = np.full(len(rows), reach)
    right = np.full(len(rows), -reach)
    np.minimum.at(left, li[ok & (t >= 0)], t[ok & (t >= 0)])
    np.maximum.at(right, li[ok & (t <= 0)], t[ok & (t <= 0)])
    if len(rows) == M:
        return left, right
    s = path.s
    return np.interp(s, s[rows], left), np.interp(s, s[rows], right)


def map_end_s(path: ReferencePath, drivable) -> float:
    """[m] arc length where the mapped road ends along ``path``: the last sample whose reference point
    lies in ``drivable``, when samples after it lie outside (the path's straight extension beyond the
    end of the map); inf when the last sample is inside or nothing is.  The corridor above assumes
    the road goes on past it; a plan that must not leave the map (while a goal is still to come) is
    held before it (``PlanningProblem.s_max``)."""
    import shapely

    if drivable is None or shapely.is_empty(drivable):
        return float("inf")
    inside = shapely.contains_xy(drivable, path.x, path.y)
    if not inside.any() or inside[-1]:
        return float("inf")
    return float(path.s[np.nonzero(inside)[0][-1]])


__all__ = ["corridor_bounds", "map_end_s", "DEFAULT_REACH"]
