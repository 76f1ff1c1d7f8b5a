"""Roll-out and transform: the sub-steps (``@wp.func``) that build a candidate's quintic lateral and
quartic longitudinal profiles, look the reference path up, and map Frenet to Cartesian states
(and write a trajectory row).  Functions only: ``kernels.frenet``'s kernels call them.
"""
from __future__ import annotations

import warp as wp

from .structs import Layout, Limits, Road

wp.set_module_options({"enable_backward": False})  # forward only: no adjoint code to compile

# --- sub-steps ----------------------------------------------------------------------------------

@wp.func
def n_points(T: float, dt: float, k_max: int) -> int:
    """Points t_k = k dt with t_k < T; 0 for invalid T (NaN, <= 0 or beyond capacity)."""
    n = int(0)
    if T > 0.0 and T < 1.0e6:
        n = int(wp.ceil(T / dt - 1.0e-4))
    if n > k_max:
        n = 0
    return n


@wp.func
def quintic(d0: float, v0: float, a0: float, d1: float, T: float) -> wp.vec3:
    """(c3, c4, c5) of d(t) = d0 + v0 t + a0/2 t^2 + c3 t^3 + c4 t^4 + c5 t^5 with
    d(T) = d1, d'(T) = d''(T) = 0."""
    c2 = 0.5 * a0
    T2 = T * T
    T3 = T2 * T
    h = d1 - (d0 + v0 * T + c2 * T2)
    b = -(v0 + 2.0 * c2 * T)
    c = -2.0 * c2
    c3 = (10.0 * h - 4.0 * b * T + 0.5 * c * T2) / T3
    c4 = (-15.0 * h + 7.0 * b * T - c * T2) / (T3 * T)
    c5 = (6.0 * h - 3.0 * b * T + 0.5 * c * T2) / (T3 * T2)
    return wp.vec3(c3, c4, c5)


@wp.func
def quintic_point(d0: float, v0: float, a0: float, c: wp.vec3, t: float) -> wp.vec4:
    """(d, d_d, d_dd, d_ddd) at t."""
    c2 = 0.5 * a0
    d = d0 + t * (v0 + t * (c2 + t * (c[0] + t * (c[1] + t * c[2]))))
    dd = v0 + t * (2.0 * c2 + t * (3.0 * c[0] + t * (4.0 * c[1] + t * 5.0 * c[2])))
    ddd = 2.0 * c2 + t * (6.0 * c[0] + t * (12.0 * c[1] + t * 20.0 * c[2]))
    dddd = 6.0 * c[0] + t * (24.0 * c[1] + t * 60.0 * c[2])
    return wp.vec4(d, dd, ddd, dddd)


@wp.func
def quartic(v0: float, a0: float, v1: float, T: float) -> wp.vec2:
    """(c3, c4) of s(t) = s0 + v0 t + a0/2 t^2 + c3 t^3 + c4 t^4 with s'(T) = v1, s''(T) = 0."""
    A = v1 - v0 - a0 * T
    B = -a0
    c3 = A / (T * T) - B / (3.0 * T)
    c4 = B / (4.0 * T * T) - A / (2.0 * T * T * T)
    return wp.vec2(c3, c4)


@wp.func
def quartic_point(s0: float, v0: float, a0: float, c: wp.vec2, t: float) -> wp.vec4:
    """(s, s_d, s_dd, s_ddd) at t."""
    c2 = 0.5 * a0
    s = s0 + t * (v0 + t * (c2 + t * (c[0] + t * c[1])))
    sv = v0 + t * (2.0 * c2 + t * (3.0 * c[0] + t * 4.0 * c[1]))
    sa = 2.0 * c2 + t * (6.0 * c[0] + t * 12.0 * c[1])
    sj = 6.0 * c[0] + t * 24.0 * c[1]
    return wp.vec4(s, sv, sa, sj)


@wp.func
def path_u(road: Road, p: int, s: float) -> float:
    """Fractional table row of arc length s (outside [0, rows - 1] when off the path)."""
    return (s - road.s0[p]) / road.ds[p]


@wp.func
def path_row(road: Road, p: int, u: float, col: int) -> float:
    """Column col of problem p's table, linearly interpolated at the clamped row u."""
    m = road.rows[p]
    uc = wp.clamp(u, 0.0, float(m - 1))
    i = wp.min(int(uc), m - 2)
    f = uc - float(i)
    j = road.first[p] + i
    return (1.0 - f) * road.table[j, col] + f * road.table[j + 1, col]


@wp.func
def frenet_slope(la: wp.vec4, a: wp.vec4, kr: float, min_sd: float) -> wp.vec4:
    """(q, d', d'', q_raw): q = 1 - kappa_r d (clamped to >= 1e-3), d' = dd/ds, d'' = d^2 d/ds^2."""
    q_raw = 1.0 - kr * la[0]
    q = q_raw
    if q <= 1.0e-3:
        q = 1.0e-3
    dp = float(0.0)
    dpp = float(0.0)
    sd = a[1]
    if wp.abs(sd) > min_sd:
        dp = la[1] / sd
        dpp = (la[2] - dp * a[2]) / (sd * sd)
    return wp.vec4(q, dp, dpp, q_raw)


@wp.func
def cartesian_motion(la: wp.vec4, a: wp.vec4, c: wp.vec4, sl: wp.vec4) -> wp.vec4:
    """(kappa, v, cos dth, sin dth) of the Cartesian point, dth = atan2(d', q) (exact Frenet formulas)."""
    d = la[0]
    q = sl[0]
    dp = sl[1]
    kr = c[1]
    dkr = c[2]
    hyp = wp.sqrt(q * q + dp * dp)
    cdt = q / hyp
    sdt = dp / hyp
    tdt = dp / q
    kappa = ((sl[2] + (dkr * d + kr * dp) * tdt) * cdt * cdt / q + kr) * cdt / q
    v = wp.sqrt(q * q * a[1] * a[1] + la[1] * la[1])
    return wp.vec4(kappa, v, cdt, sdt)


@wp.func
def cartesian_pose(la: wp.vec4, b: wp.vec4, mo: wp.vec4) -> wp.vec4:
    """(x, y, cos theta, sin theta): position d to the left of the reference point, heading th_r + dth."""
    d = la[0]
    return wp.vec4(b[0] - d * b[3], b[1] + d * b[2], b[2] * mo[2] - b[3] * mo[3], b[3] * mo[2] + b[2] * mo[3])


@wp.func
def frenet_offset(kr: float, l: float, m: float) -> float:
    """Lateral offset d of the point at (l along, m left of) the reference point, measured on the
    osculating circle of curvature kr: d = 1/kr - sign(kr) |P - C|, C = (0, 1/kr), written
    without the cancellation of 1/kr (and equal to m on a straight path)."""
    q = 1.0 - kr * m
    den = q + wp.sqrt(kr * kr * l * l + q * q)
    return m - kr * l * l / wp.max(den, 1.0e-12)


@wp.func
def traj_row(traj: wp.array3d(dtype=float), r: int, k: int, t: float, la: wp.vec4, a: wp.vec4, b: wp.vec4,
             c: wp.vec4, sl: wp.vec4, mo: wp.vec4, pose: wp.vec4):
    """Write trajectory row traj[r, k, :] (warp_sp.core.containers.TRAJ_FIELDS)."""
    d = la[0]
    sd = a[1]
    q = sl[0]
    dp = sl[1]
    kr = c[1]
    dkr = c[2]
    cdt = mo[2]
    kappa = mo[0]
    ac = a[2] * q / cdt + sd * sd / cdt * (dp * (q * kappa / cdt - kr) - (dkr * d + kr * dp))
    traj[r, k, 0] = t
    traj[r, k, 1] = pose[0]
    traj[r, k, 2] = pose[1]
    traj[r, k, 3] = c[0] + wp.atan2(dp, q)
    traj[r, k, 4] = kappa
    traj[r, k, 5] = mo[1]
    traj[r, k, 6] = ac
    traj[r, k, 7] = a[0]
    traj[r, k, 8] = sd
    traj[r, k, 9] = a[2]
    traj[r, k, 10] = d
    traj[r, k, 11] = la[1]
    traj[r, k, 12] = la[2]
    traj[r, k, 13] = a[3]
    traj[r, k, 14] = la[3]


@wp.func
def candidate_of(lay: Layout, slot: int) -> int:
    """The candidate that thread slot ``slot`` (of P * N) evaluates.  Ordered, the slots of a
    problem run through its candidates longitudinal row by longitudinal row, so the 32 threads
    of a warp share one row's tables, obstacle shortlist and loop count (broadcast loads, no
    divergence in the obstacle scan) instead of reading 32 rows.  Results do not depend on it."""
    c = slot
    if lay.ordered != 0:
        p = slot // lay.n
        c = p * lay.n + lay.order[slot - p * lay.n]
    return c


@wp.func
def lat_row_of(lay: Layout, tid: int) -> int:
    p = tid // lay.n
    i = tid - p * lay.n
    li = i
    if lay.identity == 0:
        li = lay.lat_idx[i]
    return p * lay.n_lat + li


@wp.func
def lon_row_of(lay: Layout, tid: int) -> int:
    p = tid // lay.n
    i = tid - p * lay.n
    lo = i
    if lay.identity == 0:
        lo = lay.lon_idx[i]
    return p * lay.n_lon + lo


@wp.func
def candidate_points(lay: Layout, tid: int, lim: Limits) -> int:
    """Points of candidate tid (0 if its row is not finite or T is out of range)."""
    n = n_points(lay.cand[tid, 2], lim.dt, lim.k_max)
    if not (wp.isfinite(lay.cand[tid, 0]) and wp.isfinite(lay.cand[tid, 1])):
        n = 0
    return n


@wp.func
def ref_b(road: Road, p: int, u: float) -> wp.vec4:
    th = path_row(road, p, u, 2)
    return wp.vec4(path_row(road, p, u, 0), path_row(road, p, u, 1), wp.cos(th), wp.sin(th))


@wp.func
def ref_c(road: Road, p: int, u: float) -> wp.vec4:
    return wp.vec4(path_row(road, p, u, 2), path_row(road, p, u, 3), path_row(road, p, u, 4), 0.0)


@wp.func
def ref_d(road: Road, p: int, u: float) -> wp.vec2:
    """Corridor (d_left, d_right) at fractional row u."""
    return wp.vec2(path_row(road, p, u, 5), path_row(road, p, u, 6))
