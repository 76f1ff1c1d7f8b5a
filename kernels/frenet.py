"""Warp kernels of the batched Frenet candidate evaluator, and their host launchers.

Every kernel is a pure function of its arguments; each has exactly one host launcher
(``launch_*``) that owns the launch dimension and names what it writes.  The parameters are
grouped in ``@wp.struct`` s (road, obstacles, start states, ego discs, limits, cost weights,
candidate layout, profile tables, outputs) and the sub-steps are ``@wp.func`` s shared by all
kernels (polynomials, reference-path lookup, Frenet -> Cartesian, disc collision, trajectory
row).  Only the Warp API shared by Warp 1.5 (GPU machine) and the newest Warp (CI, CPU) is used:
plain ``wp.array`` annotations, 32-bit atomics (add / min / max), no tiles; CUDA launch bounds go
through ``set_launch_bounds`` (the newest Warp's kernel option, or a code-generator wrapper on 1.5).

Data layout for a batch of P problems with N candidates each (candidate t = p * N + i):

* lateral profiles (P * N_lat rows): quintic d(t) per (d_f, T); ``Tables.lat[row, k]`` =
  (d, d_d, d_dd, d_ddd);
* longitudinal profiles (P * N_lon rows): quartic s(t) per (s_d_f, T) with the reference-path
  lookup at s(t_k): ``lon_a`` = (s, s_d, s_dd, s_ddd), ``lon_b`` = (x_r, y_r, cos th_r, sin th_r),
  ``lon_c`` = (th_r, kappa_r, dkappa_r, 0), ``lon_d`` = (d_left, d_right) (the drivable corridor);
* a candidate combines lateral row p * N_lat + lat_idx[i] with longitudinal row
  p * N_lon + lon_idx[i]; with ``Layout.identity`` set both indices are i (arbitrary samples).

Two launch shapes compute the same quantities with the same ``wp.func`` s:

* **rows** (the CPU shape): one thread per profile row / candidate walks all its time steps.
  Grids use lateral_rows + longitudinal_rows (with per-point obstacle shortlists) +
  combine_rows; arbitrary samples use one fused kernel, direct_rows, which on the CPU scans each
  step's obstacles in an axis-sorted copy and stops early (``obstacles_near``, same results as
  the full loop).  best_rows is a serial argmin per problem (on a GPU: reset_best, note_costs and
  argmin_cost, in parallel over the candidates).  Tables are row-major (rows, K).
* **steps** (the GPU shape, for latency): one thread per (step, row) / (step, candidate), the step
  being the slow index so that a warp reads one step of 32 rows: profile_steps (both profiles),
  optionally shortlist_steps (per-point obstacle shortlists, for large grid passes), and
  candidate_steps (for large passes on a GPU its twin under launch bounds,
  candidate_steps_bounded; the trajectory rows, where asked for, from candidate_traj); then
  candidate_sums reduces each candidate's steps (in step order, so the
  sums are deterministic) and argmin_cost picks the best with 32-bit atomics (the feasible count
  in FEAS_LANES lanes per problem, so that a warp's atomics never share an address).  Tables and the
  per-step outputs are step-major (K, rows).  The serial chain of one thread (its loads, one
  after the other) is what a small pass waits for, so candidate_sums issues eight steps' loads
  at a time, and best_trajectory reads the pass's tables instead of recomputing the points.

best_trajectory writes the argmin candidate's trajectory and a summary row for every problem.
"""
from __future__ import annotations

import ctypes
import inspect
import operator

import warp as wp

wp.set_module_options({"enable_backward": False})  # forward only: no adjoint code to compile

#: lanes of the feasible count and of the lowest cost per problem: a candidate notes its cost in lane
#: tid % FEAS_LANES, so the 32 threads of a warp never share an address (same-address atomics
#: serialise: one counter per problem took 2.5 ms of a 256 x 19040 batch on an H100)
FEAS_LANES = wp.constant(32)

# Rejection bits (mirrors warp_sp.core.containers.REJECT_*).
SPEED = wp.constant(1)
ACCEL = wp.constant(2)
CURV = wp.constant(4)
OFFPATH = wp.constant(8)
COLLISION = wp.constant(16)
INVALID = wp.constant(32)
OFFROAD = wp.constant(64)

#: lanes of the steps shape's largest |d| per (problem, step), tab.lat_dk: lateral row r takes the max in
#: lane r % DK_LANES.  In one address per step the 19 040-candidate pass's 680 rows met at once: 34 000
#: atomic max on 50 addresses took profile_steps from 6 to 24 us in the pass (H200, 2026-12-23).
DK_LANES = wp.constant(32)
assert DK_LANES % 8 == 0  # lateral_reach reads eight lanes per iteration
N_TERMS = wp.constant(6)  # rows of the (term, N) cost array, warp_sp.core.params.CostTerm order
N_TRAJ = wp.constant(15)  # trajectory fields, see warp_sp.core.containers.TRAJ_FIELDS
#: Columns of Outputs.best_info: cost, the N_TERMS terms, d_f, s_d_f, T, n_steps, feasible candidates
#: of the problem, index (-1: none).
N_BEST = wp.constant(13)
NO_OBSTACLE = wp.constant(1.0e30)


# --- parameter groups -------------------------------------------------------------------------

@wp.struct
class Road:
    """Reference-path tables of P problems, concatenated."""

    table: wp.array2d(dtype=float)  # (sum M_p, 8) [x, y, theta, kappa, dkappa, d_left, d_right, 0]
    first: wp.array(dtype=int)  # (P,) first row of problem p
    rows: wp.array(dtype=int)  # (P,) rows of problem p (>= 2)
    s0: wp.array(dtype=float)  # (P,) [m] arc length of the first row
    ds: wp.array(dtype=float)  # (P,) [m] table spacing


@wp.struct
class Obstacles:
    """Predicted obstacle poses per absolute scenario step and their disc covers."""

    pose: wp.array2d(dtype=wp.vec4)  # (P * S, M) [x, y, cos h, sin h]
    valid: wp.array2d(dtype=int)  # (P * S, M) 1 if present
    geom: wp.array2d(dtype=wp.vec4)  # (P, M) [disc radius, first disc offset, disc spacing, bounding radius]
    count: wp.array(dtype=int)  # (P,) obstacles in use for problem p (<= M)
    steps: int  # S
    # Per-step sorted copy (rows shape on the CPU, ``obstacles_near``); sorted = 0: not built.
    sorted: int
    spose: wp.array2d(dtype=wp.vec4)  # (P * S, M) poses of the present obstacles, ascending along saxis
    sidx: wp.array2d(dtype=int)  # (P * S, M) obstacle index j of each sorted pose
    nsorted: wp.array(dtype=int)  # (P * S,) present obstacles (-1: a pose is not finite, scan them all)
    saxis: wp.array(dtype=int)  # (P * S,) 0: sorted by x, 1: by y
    gmax: wp.array(dtype=float)  # (P,) largest bounding radius geom[p, j][3] (0 if none)


@wp.struct
class Starts:
    """Per-problem start: state[p] = [s, s_d, s_dd, d, d_d, d_dd, v_target, t0] (t0 as float)."""

    state: wp.array2d(dtype=float)  # (P, 8)


@wp.struct
class EgoDiscs:
    radius: float  # [m]
    first: float  # [m] offset of the first disc along the heading
    spacing: float  # [m]
    count: int
    bound: float  # [m] bounding radius of the cover
    half_length: float  # [m] footprint rectangle (road check)
    half_width: float  # [m]
    half_diag: float  # [m] hypot(half_length, half_width)


@wp.struct
class Limits:
    dt: float  # [s]
    k_max: int  # step capacity
    v_max: float  # [m/s] Cartesian speed
    a_max: float  # [m/s^2] |s_dd|
    kappa_max: float  # [1/m]
    check_kappa: int
    min_sd: float  # [m/s] below, d' = d_d / s_d is taken as 0
    v_reverse: float  # [m/s] s_d below -v_reverse is rejected (SPEED)
    check_road: int  # keep the footprint inside the corridor (OFFROAD)
    road_tol: float  # [m] allowed overhang of the corridor


@wp.struct
class Weights:
    """CostWeights (warp_sp.core.params), Eq. 7."""

    w_v: float
    w_a: float
    w_j: float
    w_d: float
    w_dist: float
    w_t: float
    w_lc: float
    t_tail: float  # [s] speed cost-to-go (v_target - s_d(T))^2 held t_tail s; 0 = the paper's Eq. 7


@wp.struct
class Layout:
    """Candidates and their profile rows."""

    cand: wp.array2d(dtype=float)  # (P * N, 3) [d_f, s_d_f, T]
    n: int  # candidates per problem
    identity: int  # 1: profile row = candidate index
    lat_idx: wp.array(dtype=int)  # (N,) lateral profile of candidate i (grids)
    lon_idx: wp.array(dtype=int)  # (N,) longitudinal profile of candidate i (grids)
    n_lat: int  # lateral rows per problem
    n_lon: int  # longitudinal rows per problem
    lat_src: wp.array2d(dtype=float)  # (P * n_lat, 3) rows [d_f, *, T]
    lon_src: wp.array2d(dtype=float)  # (P * n_lon, 3) rows [*, s_d_f, T]
    order: wp.array(dtype=int)  # (N,) candidate of thread slot i of a problem, if ordered (grids)
    ordered: int  # 1: thread slots follow ``order`` (longitudinal-row-major), 0: slot = candidate


@wp.struct
class Tables:
    """Profile tables (intermediate results).  The (rows, K) tables are (K, rows) in the steps shape."""

    lat: wp.array2d(dtype=wp.vec4)  # (P * n_lat, K) (d, d_d, d_dd, d_ddd)
    lat_sum: wp.array(dtype=wp.vec3)  # (P * n_lat,) (sum d_dd^2, sum d_ddd^2, sum d^2)   [rows shape]
    lat_dmax: wp.array(dtype=float)  # (P,) max |d| over all lateral rows              [rows shape]
    lon_a: wp.array2d(dtype=wp.vec4)  # (P * n_lon, K) (s, s_d, s_dd, s_ddd)
    lon_b: wp.array2d(dtype=wp.vec4)  # (x_r, y_r, cos th_r, sin th_r)
    lon_c: wp.array2d(dtype=wp.vec4)  # (th_r, kappa_r, dkappa_r, 0)
    lon_d: wp.array2d(dtype=wp.vec2)  # (d_left, d_right) corridor at s(t_k)
    lon_sum: wp.array(dtype=wp.vec3)  # (P * n_lon,) (sum (v_t - s_d)^2, sum s_dd^2, sum s_ddd^2) [rows shape]
    lon_flag: wp.array(dtype=int)  # (P * n_lon,) rejection bits                        [rows shape]
    lon_kflag: wp.array2d(dtype=int)  # (K, P * n_lon) rejection bits per point          [steps shape]
    # Obstacle shortlists per longitudinal point: rows shape (P * n_lon, K * cap) and (P * n_lon, K);
    # steps shape, where ``shortlist`` != 0, (K, P * n_lon * cap) and (K, P * n_lon).
    near: wp.array2d(dtype=int)  # obstacle indices
    near_n: wp.array2d(dtype=int)  # shortlist length, -1 = all obstacles
    near_cap: int
    shortlist: int  # steps shape: candidate_steps scans the shortlists (else every obstacle)
    lat_dk: wp.array2d(dtype=float)  # (P, K * DK_LANES) max |d| over the lateral rows at step k, in lanes  [steps, shortlist]


@wp.struct
class Outputs:
    cost: wp.array(dtype=float)  # (P * N,) total cost, +inf if infeasible
    total: wp.array(dtype=float)  # (P * N,) raw total cost (the terms summed in term order), also if infeasible
    reasons: wp.array(dtype=int)  # (P * N,) rejection bits
    terms: wp.array2d(dtype=float)  # (N_TERMS, P * N)
    npts: wp.array(dtype=int)  # (P * N,) points per candidate
    want_traj: int
    traj: wp.array3d(dtype=float)  # (P * N, K, N_TRAJ) if want_traj
    kflag: wp.array2d(dtype=int)  # (K, P * N) rejection bits per point        [steps shape]
    kprox: wp.array2d(dtype=float)  # (K, P * N) exp(-w_dist min dist) per point  [steps shape]
    best_cost: wp.array2d(dtype=float)  # (P, FEAS_LANES) lowest feasible cost, in lanes (see note_cost); their min is the minimum
    best_idx: wp.array(dtype=int)  # (P,) argmin, N if none feasible
    n_feas: wp.array2d(dtype=int)  # (P, FEAS_LANES) feasible candidates, in lanes (see note_cost); their sum is the count
    best_info: wp.array2d(dtype=float)  # (P, N_BEST)
    best_traj: wp.array3d(dtype=float)  # (P, K, N_TRAJ)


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
def lon_point_flags(a: wp.vec4, u: float, m: int, lim: Limits) -> int:
    """Longitudinal rejection bits of one point: |s_dd|, reversing, off the path's range."""
    flag = int(0)
    if wp.abs(a[2]) > lim.a_max:
        flag = flag | ACCEL
    if a[1] < -lim.v_reverse:
        flag = flag | SPEED
    if u < 0.0 or u > float(m - 1):
        flag = flag | OFFPATH
    return flag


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
def point_flags(sl: wp.vec4, mo: wp.vec4, lim: Limits) -> int:
    """Per-point rejection bits of the Cartesian point: 1 - kappa_r d <= 0, speed, curvature."""
    flag = int(0)
    if sl[3] <= 1.0e-3:
        flag = flag | OFFPATH
    if mo[1] > lim.v_max:
        flag = flag | SPEED
    if lim.check_kappa != 0 and wp.abs(mo[0]) > lim.kappa_max:
        flag = flag | CURV
    return flag


@wp.func
def frenet_offset(kr: float, l: float, m: float) -> float:
    """Lateral offset d of the point at (l along, m left of) the reference point, measured on the
    osculating circle of curvature kr: d = 1/kr - sign(kr) |P - C|, C = (0, 1/kr), written
    without the cancellation of 1/kr (and equal to m on a straight path)."""
    q = 1.0 - kr * m
    den = q + wp.sqrt(kr * kr * l * l + q * q)
    return m - kr * l * l / wp.max(den, 1.0e-12)


@wp.func
def footprint_extent(d: float, cdt: float, sdt: float, kr: float, ego: EgoDiscs) -> wp.vec2:
    """(highest, lowest) lateral offset over the ego rectangle (half sizes ego.half_length x
    half_width) centred at lateral offset d, heading dth = (cos, sin) off the path heading, on the
    osculating circle of the path (curvature kr).  The offset grows with the distance from the
    circle's centre C, so the extremes are a corner (farthest point) and the rectangle's point
    nearest to C (the clamp of C in the ego frame; C is g (sin dth, cos dth) there)."""
    hl = ego.half_length
    hw = ego.half_width
    hi = float(-1.0e30)
    lo = float(1.0e30)
    for i in range(4):
        ax = hl
        ay = hw
        if i == 1 or i == 2:
            ax = -hl
        if i >= 2:
            ay = -hw
        f = frenet_offset(kr, ax * cdt - ay * sdt, d + ax * sdt + ay * cdt)
        hi = wp.max(hi, f)
        lo = wp.min(lo, f)
    k = wp.max(wp.abs(kr), 1.0e-12)
    g = (1.0 - kr * d) / k
    if kr < 0.0:
        g = -g
    px = wp.clamp(g * sdt, -hl, hl)
    py = wp.clamp(g * cdt, -hw, hw)
    f = frenet_offset(kr, px * cdt - py * sdt, d + px * sdt + py * cdt)
    return wp.vec2(wp.max(hi, f), wp.min(lo, f))


@wp.func
def road_flags(d: float, mo: wp.vec4, kr: float, bnd: wp.vec2, ego: EgoDiscs, lim: Limits) -> int:
    """OFFROAD if the ego footprint reaches beyond the corridor bnd = (d_left, d_right) by more
    than lim.road_tol.  Cheap bounds decide most points: over the rectangle the projected offset
    m = (P - R) . n spans d -/+ e, e = W/2 |cos dth| + L/2 |sin dth|, and the osculating-circle
    offset differs from m by at most c = |kr| h^2 / (2 (1 - |kr| (|d| + h))), h the half
    diagonal; ``footprint_extent`` runs only within c of a bound (or where that bound fails)."""
    flag = int(0)
    if lim.check_road != 0:
        up = bnd[0] + lim.road_tol
        dn = bnd[1] - lim.road_tol
        h = ego.half_diag
        e = ego.half_width * wp.abs(mo[2]) + ego.half_length * wp.abs(mo[3])
        k = wp.abs(kr)
        q = 1.0 - k * (wp.abs(d) + h)
        exact = int(1)
        if q > 0.0:
            c = 0.5 * k * h * h / q
            if d + e + c <= up and d - e - c >= dn:
                exact = 0
            elif d + e - c > up or d - e + c < dn:
                exact = 0
                flag = OFFROAD
        if exact != 0:
            ex = footprint_extent(d, mo[2], mo[3], kr, ego)
            if ex[0] > up or ex[1] < dn:
                flag = OFFROAD
    return flag


@wp.func
def obstacle_discs(g: wp.vec4) -> int:
    """Disc count of an obstacle cover g = (r, first offset o0, spacing ds, bound): the discs sit
    at o0 + i ds, i < n, symmetric about the centre, so n = 1 - 2 o0 / ds (1 when ds = 0)."""
    n = int(1)
    if g[2] > 0.0:
        n = int(1.5 - 2.0 * g[1] / g[2])
    return n


@wp.func
def disc_hits_cover(px: float, py: float, op: wp.vec4, g: wp.vec4, rr: float) -> bool:
    """True if the disc centred at (px, py) overlaps a disc of the obstacle cover g at pose op =
    (x, y, cos h, sin h), i.e. |p - c_i|^2 < rr = (r_ego + r_obs)^2 for some disc centre c_i.
    The centres are equally spaced on the obstacle's axis, so only the one nearest to the
    projection of p can be the closest: one test per ego disc instead of one per disc pair."""
    t = (px - op[0]) * op[2] + (py - op[1]) * op[3]
    n = obstacle_discs(g)
    i = int(0)
    if n > 1:
        i = wp.clamp(int(wp.floor((t - g[1]) / g[2] + 0.5)), 0, n - 1)
    oo = g[1] + float(i) * g[2]
    qx = op[0] + oo * op[2] - px
    qy = op[1] + oo * op[3] - py
    return qx * qx + qy * qy < rr


@wp.func
def ego_hits_obstacle(pose: wp.vec4, op: wp.vec4, g: wp.vec4, d2: float, ego: EgoDiscs) -> int:
    """COLLISION if a disc of the ego cover at pose (x, y, cos th, sin th) overlaps the obstacle's
    cover; d2 = squared centre distance (the bounding-radius test comes first)."""
    reach = ego.bound + g[3]
    hit = int(0)
    if d2 < reach * reach:
        rr = (ego.radius + g[0]) * (ego.radius + g[0])
        for ie in range(ego.count):
            oe = ego.first + float(ie) * ego.spacing
            if disc_hits_cover(pose[0] + oe * pose[2], pose[1] + oe * pose[3], op, g, rr):
                hit = COLLISION
    return hit


@wp.func
def obstacles_at(obs: Obstacles, p: int, step: int, pose: wp.vec4, ego: EgoDiscs, test: int) -> wp.vec2:
    """(min squared centre distance (NO_OBSTACLE if none present), COLLISION bit) of one ego pose
    against every obstacle present at absolute step ``step``; disc tests only when test != 0.
    (A version issuing four obstacles' loads per iteration was 40 % slower on an H200 for
    19040 candidates and no faster for 1000: more registers, fewer threads in flight.)"""
    acc = wp.vec2(NO_OBSTACLE, 0.0)
    if step < obs.steps:
        row = p * obs.steps + step
        for j in range(obs.count[p]):
            if obs.valid[row, j] != 0:
                acc = obstacle_term(obs.pose[row, j], obs.geom[p, j], pose, ego, test, acc)
    return acc


@wp.func
def obstacles_listed(obs: Obstacles, p: int, step: int, pose: wp.vec4, ego: EgoDiscs, test: int,
                     near: wp.array2d(dtype=int), i0: int, i1: int, cnt: int) -> wp.vec2:
    """``obstacles_at`` over a point's shortlist near[i0, i1 + jj], jj < cnt (cnt < 0: every
    obstacle, 0: none); the same result wherever the shortlist holds every obstacle that can be
    the nearest or within collision reach (``point_shortlist``).  (Distances first and the disc
    tests in a second loop, only where an obstacle is within reach, took candidate_steps from
    116 to 104 registers on sm_90 but made one thread's chain longer: a 1000-candidate pass took
    3 us more on an H200, and candidate_walk's batch 0.4 ms more on an H100, 2026-12-23.)"""
    acc = wp.vec2(NO_OBSTACLE, 0.0)
    if cnt < 0:
        acc = obstacles_at(obs, p, step, pose, ego, test)
    elif cnt > 0 and step < obs.steps:
        row = p * obs.steps + step
        for jj in range(cnt):  # a shortlist lists only obstacles present at this step
            j = near[i0, i1 + jj]
            acc = obstacle_term(obs.pose[row, j], obs.geom[p, j], pose, ego, test, acc)
    return acc


@wp.func
def point_shortlist(obs: Obstacles, p: int, step: int, b: wp.vec4, D: float, ego: EgoDiscs,
                    near: wp.array2d(dtype=int), i0: int, i1: int, cap: int) -> int:
    """Obstacle shortlist of one reference point b (x_r, y_r, ...) at absolute step ``step``,
    written to near[i0, i1 + c], c < cap; returns its length (-1: more than cap, scan them all).

    Every ego position at this point is P = R + d n with |d| <= D, so |P - O| lies in
    [|R - O| - D, |R - O| + D].  Kept: the obstacles that can be the nearest
    (|R - O| - D <= min(|R - O'| + D)) and those within collision reach
    (|R - O| <= D + ego bound + obstacle bound)."""
    cnt = int(0)
    m_obs = obs.count[p]
    if step < obs.steps and m_obs > 0:
        row = p * obs.steps + step
        upper = float(1.0e30)
        for j in range(m_obs):
            if obs.valid[row, j] != 0:
                op = obs.pose[row, j]
                upper = wp.min(upper, wp.length(wp.vec2(op[0] - b[0], op[1] - b[1])) + D)
        for j in range(m_obs):
            if obs.valid[row, j] != 0:
                op = obs.pose[row, j]
                dist = wp.length(wp.vec2(op[0] - b[0], op[1] - b[1]))
                if dist - D <= upper or dist <= D + ego.bound + obs.geom[p, j][3]:
                    if cnt >= 0 and cnt < cap:
                        near[i0, i1 + cnt] = j
                        cnt = cnt + 1
                    else:
                        cnt = -1
    return cnt


@wp.func
def obstacle_term(op: wp.vec4, g: wp.vec4, pose: wp.vec4, ego: EgoDiscs, test: int, acc: wp.vec2) -> wp.vec2:
    """acc = (min squared centre distance, COLLISION bit) updated with one present obstacle
    (the loop body of ``obstacles_at``: disc tests only while test != 0 and nothing was hit)."""
    ex = op[0] - pose[0]
    ey = op[1] - pose[1]
    d2 = ex * ex + ey * ey
    best = wp.min(acc[0], d2)
    hit = int(acc[1])
    if test != 0 and hit == 0:
        hit = ego_hits_obstacle(pose, op, g, d2, ego)
    return wp.vec2(best, float(hit))


@wp.func
def obstacles_near(obs: Obstacles, p: int, step: int, pose: wp.vec4, ego: EgoDiscs, test: int, start: int) -> wp.vec3:
    """(min squared centre distance, COLLISION bit, place) = ``obstacles_at`` (the first two bit
    for bit) from the step's present obstacles sorted along one axis (``Obstacles.spose``).  The
    pose's place in that order (first key >= the pose's coordinate) is found by walking from
    ``start`` (the previous step's place, returned as the third value: consecutive poses move
    little), and each side is scanned outwards until the axis gap e alone reaches both the current
    minimum (e^2 >= best) and the largest collision reach (e >= ego.bound + gmax).  Every obstacle
    left out then has d2 >= e^2 >= the minimum and d2 >= reach^2, so it neither lowers the
    (order-independent) minimum nor hits (float products and sums of non-negative terms are
    monotone).  Falls back to the full loop where the sorted copy is missing (CUDA) or a pose is
    not finite.  A NaN pose matches no key and scans every obstacle, as the full loop does."""
    n = int(-1)
    row = int(0)
    if obs.sorted != 0 and step < obs.steps:
        row = p * obs.steps + step
        n = obs.nsorted[row]
    res = wp.vec2(NO_OBSTACLE, 0.0)
    pos = start
    if n < 0:
        res = obstacles_at(obs, p, step, pose, ego, test)
    elif n > 0:
        ax = obs.saxis[row]
        q = pose[ax]
        reach = ego.bound + obs.gmax[p]
        lo = wp.min(wp.max(start, 0), n)
        while lo > 0 and obs.spose[row, lo - 1][ax] >= q:
            lo = lo - 1
        while lo < n and obs.spose[row, lo][ax] < q:
            lo = lo + 1
        i = lo
        while i < n:
            op = obs.spose[row, i]
            e = op[ax] - q
            if e >= reach and e * e >= res[0]:
                break
            res = obstacle_term(op, obs.geom[p, obs.sidx[row, i]], pose, ego, test, res)
            i = i + 1
        i = lo - 1
        while i >= 0:
            op = obs.spose[row, i]
            e = q - op[ax]
            if e >= reach and e * e >= res[0]:
                break
            res = obstacle_term(op, obs.geom[p, obs.sidx[row, i]], pose, ego, test, res)
            i = i - 1
        pos = lo
    return wp.vec3(res[0], res[1], float(pos))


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


@wp.func
def add_step_terms(acc: wp.vec4, la: wp.vec4, a: wp.vec4, vt: float) -> wp.vec4:
    """acc + one point's Eq. 7 integrands: (v_target - s_d)^2, s_dd^2 + d_dd^2, s_ddd^2 + d_ddd^2,
    d^2 (la = (d, d_d, d_dd, d_ddd), a = (s, s_d, s_dd, s_ddd)), each added left to right."""
    e = vt - a[1]
    return wp.vec4(acc[0] + e * e, acc[1] + a[2] * a[2] + la[2] * la[2], acc[2] + a[3] * a[3] + la[3] * la[3],
                   acc[3] + la[0] * la[0])


@wp.func
def write_terms(out: Outputs, tid: int, n: int, T: float, flag: int, w: Weights, dt: float, s_speed: float,
                s_acc: float, s_jerk: float, s_prox: float, s_lat: float, e_end: float) -> float:
    """Weighted Eq. 7 terms (CostTerm order), raw total (their float32 sum in that order, the
    same as numpy's ``terms.sum(0)``), total cost (inf unless feasible; also returned, so that
    the caller need not read it back), bits, points.
    e_end = v_target - s_d(T): the speed cost-to-go w_v t_tail e_end^2 joins the speed term."""
    t_speed = w.w_v * (s_speed * dt + w.t_tail * e_end * e_end)
    t_acc = w.w_a * s_acc * dt
    t_jerk = w.w_j * s_jerk * dt
    t_obs = w.w_d * s_prox * dt
    t_lat = w.w_lc * s_lat * dt
    t_time = w.w_t * T
    if n == 0:
        t_speed = 0.0
        t_acc = 0.0
        t_jerk = 0.0
        t_obs = 0.0
        t_lat = 0.0
        t_time = 0.0
    out.terms[0, tid] = t_speed
    out.terms[1, tid] = t_acc
    out.terms[2, tid] = t_jerk
    out.terms[3, tid] = t_obs
    out.terms[4, tid] = t_lat
    out.terms[5, tid] = t_time
    total = t_speed + t_acc + t_jerk + t_obs + t_lat + t_time
    out.total[tid] = total
    if flag != 0 or not wp.isfinite(total):
        total = wp.inf
    out.cost[tid] = total
    out.reasons[tid] = flag
    out.npts[tid] = n
    return total


# --- rows shape (CPU) ---------------------------------------------------------------------------

@wp.kernel
def lateral_rows(lay: Layout, st: Starts, lim: Limits, tab: Tables):
    r = wp.tid()
    p = r // lay.n_lat
    d1 = lay.lat_src[r, 0]
    T = lay.lat_src[r, 2]
    n = n_points(T, lim.dt, lim.k_max)
    if not wp.isfinite(d1):
        n = 0
    d0 = st.state[p, 3]
    v0 = st.state[p, 4]
    a0 = st.state[p, 5]
    acc = wp.vec3(0.0, 0.0, 0.0)
    dabs = float(0.0)
    if n > 0:
        c = quintic(d0, v0, a0, d1, T)
        for k in range(n):
            la = quintic_point(d0, v0, a0, c, float(k) * lim.dt)
            tab.lat[r, k] = la
            acc = acc + wp.vec3(la[2] * la[2], la[3] * la[3], la[0] * la[0])
            dabs = wp.max(dabs, wp.abs(la[0]))
    tab.lat_sum[r] = acc
    wp.atomic_max(tab.lat_dmax, p, dabs)


@wp.kernel
def longitudinal_rows(lay: Layout, st: Starts, road: Road, obs: Obstacles, ego: EgoDiscs, lim: Limits,
                      tab: Tables):
    r = wp.tid()
    p = r // lay.n_lon
    v1 = lay.lon_src[r, 1]
    T = lay.lon_src[r, 2]
    n = n_points(T, lim.dt, lim.k_max)
    flag = int(0)
    if n == 0 or not wp.isfinite(v1):
        n = 0
        flag = INVALID
    s0 = st.state[p, 0]
    sv0 = st.state[p, 1]
    sa0 = st.state[p, 2]
    vt = st.state[p, 6]
    tstart = int(st.state[p, 7])
    m = road.rows[p]
    D = tab.lat_dmax[p] + 1.0e-3
    m_obs = obs.count[p]
    cap = tab.near_cap
    acc = wp.vec3(0.0, 0.0, 0.0)
    if n > 0:
        c = quartic(sv0, sa0, v1, T)
        for k in range(n):
            a = quartic_point(s0, sv0, sa0, c, float(k) * lim.dt)
            u = path_u(road, p, a[0])
            flag = flag | lon_point_flags(a, u, m, lim)
            b = ref_b(road, p, u)
            tab.lon_a[r, k] = a
            tab.lon_b[r, k] = b
            tab.lon_c[r, k] = ref_c(road, p, u)
            tab.lon_d[r, k] = ref_d(road, p, u)
            # Obstacle shortlist for this point (the criterion of ``point_shortlist``, inline here for
            # the same reason as combine_rows' scan).  Every ego position at this step is
            # P = R + d n with |d| <= D, so |P - O| lies in [|R - O| - D, |R - O| + D].
            # Keep the obstacles that can be the nearest (|R - O| - D <= min(|R - O'| + D))
            # and those within collision reach (|R - O| <= D + ego bound + obstacle bound).
            cnt = int(0)
            step = tstart + k
            if step < obs.steps and m_obs > 0:
                row = p * obs.steps + step
                upper = float(1.0e30)
                for j in range(m_obs):
                    if obs.valid[row, j] != 0:
                        op = obs.pose[row, j]
                        upper = wp.min(upper, wp.length(wp.vec2(op[0] - b[0], op[1] - b[1])) + D)
                for j in range(m_obs):
                    if obs.valid[row, j] != 0:
                        op = obs.pose[row, j]
                        dist = wp.length(wp.vec2(op[0] - b[0], op[1] - b[1]))
                        if dist - D <= upper or dist <= D + ego.bound + obs.geom[p, j][3]:
                            if cnt >= 0 and cnt < cap:
                                tab.near[r, k * cap + cnt] = j
                                cnt = cnt + 1
                            else:
                                cnt = -1
            tab.near_n[r, k] = cnt
            e = vt - a[1]
            acc = acc + wp.vec3(e * e, a[2] * a[2], a[3] * a[3])
    tab.lon_sum[r] = acc
    tab.lon_flag[r] = flag


@wp.kernel
def combine_rows(lay: Layout, st: Starts, obs: Obstacles, ego: EgoDiscs, lim: Limits, w: Weights, tab: Tables,
                 out: Outputs, tid_offset: int):
    """Per candidate (grid profiles): Cartesian transform, limits, collision, cost terms.
    tid_offset: first candidate of this launch (CPU launches split across threads).  The
    shortlist scan stays inline: written with ``obstacles_listed`` this kernel took 30 ms instead
    of 21 ms for 256 x 19040 candidates on an H200 (2026-12-21)."""
    tid = candidate_of(lay, wp.tid() + tid_offset)
    p = tid // lay.n
    lr = lat_row_of(lay, tid)
    orow = lon_row_of(lay, tid)
    T = lay.cand[tid, 2]
    n = candidate_points(lay, tid, lim)
    flag = tab.lon_flag[orow]
    if n == 0:
        flag = flag | INVALID
    tstart = int(st.state[p, 7])
    m_obs = obs.count[p]
    cap = tab.near_cap
    prox = float(0.0)
    for k in range(n):
        la = tab.lat[lr, k]
        a = tab.lon_a[orow, k]
        b = tab.lon_b[orow, k]
        c = tab.lon_c[orow, k]
        sl = frenet_slope(la, a, c[1], lim.min_sd)
        mo = cartesian_motion(la, a, c, sl)
        pose = cartesian_pose(la, b, mo)
        flag = flag | point_flags(sl, mo, lim) | road_flags(la[0], mo, c[1], tab.lon_d[orow, k], ego, lim)
        step = tstart + k
        cnt = tab.near_n[orow, k]
        if step < obs.steps and cnt != 0:
            row = p * obs.steps + step
            best = float(NO_OBSTACLE)
            n_loop = cnt
            if cnt < 0:
                n_loop = m_obs
            for jj in range(n_loop):
                j = jj
                if cnt > 0:  # a shortlist lists only obstacles present at this step
                    j = tab.near[orow, k * cap + jj]
                if cnt > 0 or obs.valid[row, j] != 0:
                    op = obs.pose[row, j]
                    ex = op[0] - pose[0]
                    ey = op[1] - pose[1]
                    d2 = ex * ex + ey * ey
                    best = wp.min(best, d2)
                    if (flag & COLLISION) == 0:
                        flag = flag | ego_hits_obstacle(pose, op, obs.geom[p, j], d2, ego)
            if best < NO_OBSTACLE:
                prox = prox + wp.exp(-w.w_dist * wp.sqrt(best))
        if out.want_traj != 0:
            traj_row(out.traj, tid, k, float(k) * lim.dt, la, a, b, c, sl, mo, pose)
    ls = tab.lat_sum[lr]
    os = tab.lon_sum[orow]
    write_terms(out, tid, n, T, flag, w, lim.dt, os[0], os[1] + ls[0], os[2] + ls[1], prox, ls[2],
                st.state[p, 6] - lay.cand[tid, 1])


@wp.func
def direct_row(lay: Layout, st: Starts, road: Road, obs: Obstacles, ego: EgoDiscs, lim: Limits, w: Weights,
               out: Outputs, tid: int) -> float:
    """Candidate tid (row tid of lay.cand) in one go: both polynomials, the reference-path lookup,
    the Cartesian transform, limits, collision and cost terms, written to row tid of ``out``;
    returns its cost (inf unless feasible)."""
    p = tid // lay.n
    d1 = lay.cand[tid, 0]
    v1 = lay.cand[tid, 1]
    T = lay.cand[tid, 2]
    n = candidate_points(lay, tid, lim)
    flag = int(0)
    if n == 0:
        flag = INVALID
    s0 = st.state[p, 0]
    sv0 = st.state[p, 1]
    sa0 = st.state[p, 2]
    d0 = st.state[p, 3]
    dv0 = st.state[p, 4]
    da0 = st.state[p, 5]
    vt = st.state[p, 6]
    tstart = int(st.state[p, 7])
    m = road.rows[p]
    acc = wp.vec4(0.0, 0.0, 0.0, 0.0)  # add_step_terms
    prox = float(0.0)
    pos = int(0)
    if n > 0:
        cl = quintic(d0, dv0, da0, d1, T)
        co = quartic(sv0, sa0, v1, T)
        for k in range(n):
            t = float(k) * lim.dt
            la = quintic_point(d0, dv0, da0, cl, t)
            a = quartic_point(s0, sv0, sa0, co, t)
            u = path_u(road, p, a[0])
            flag = flag | lon_point_flags(a, u, m, lim)
            b = ref_b(road, p, u)
            c = ref_c(road, p, u)
            sl = frenet_slope(la, a, c[1], lim.min_sd)
            mo = cartesian_motion(la, a, c, sl)
            pose = cartesian_pose(la, b, mo)
            flag = flag | point_flags(sl, mo, lim) | road_flags(la[0], mo, c[1], ref_d(road, p, u), ego, lim)
            test = int(1)
            if (flag & COLLISION) != 0:
                test = 0
            oc = obstacles_near(obs, p, tstart + k, pose, ego, test, pos)
            pos = int(oc[2])
            flag = flag | int(oc[1])
            if oc[0] < NO_OBSTACLE:
                prox = prox + wp.exp(-w.w_dist * wp.sqrt(oc[0]))
            acc = add_step_terms(acc, la, a, vt)
            if out.want_traj != 0:
                traj_row(out.traj, tid, k, t, la, a, b, c, sl, mo, pose)
    return write_terms(out, tid, n, T, flag, w, lim.dt, acc[0], acc[1], acc[2], prox, acc[3], vt - v1)


@wp.kernel
def direct_rows(lay: Layout, st: Starts, road: Road, obs: Obstacles, ego: EgoDiscs, lim: Limits, w: Weights,
                out: Outputs, tid_offset: int):
    """Per arbitrary candidate, everything in one pass (no profile tables): ``direct_row``."""
    direct_row(lay, st, road, obs, ego, lim, w, out, wp.tid() + tid_offset)


@wp.kernel
def best_rows(n_per_problem: int, out: Outputs):
    """Serial argmin of problem p's feasible costs (lowest index on ties; N if none) and their count."""
    p = wp.tid()
    best = float(wp.inf)
    idx = n_per_problem
    cnt = int(0)
    base = p * n_per_problem
    for i in range(n_per_problem):
        c = out.cost[base + i]
        if c < wp.inf:
            cnt = cnt + 1
        if c < best:
            best = c
            idx = i
    out.best_cost[p, 0] = best
    out.best_idx[p] = idx
    out.n_feas[p, 0] = cnt
    for j in range(1, FEAS_LANES):
        out.best_cost[p, j] = wp.inf
        out.n_feas[p, j] = 0


@wp.func
def note_cost(out: Outputs, p: int, tid: int, c: float):
    """Count a feasible cost of problem p and lower the problem's lowest cost to it, both in lane
    tid % FEAS_LANES (32-bit atomics; a plain read first, so most candidates skip the atomic min).
    Atomics on one address run one after the other: one counter per problem cost 2.5 ms of a
    256 x 19040 batch on an H100, and one minimum per problem meets 19 040 atomic mins at once
    right after the reset; in lanes, the 32 threads of a warp never share an address."""
    if c < wp.inf:
        lane = tid % FEAS_LANES
        wp.atomic_add(out.n_feas, p, lane, 1)
        if c < out.best_cost[p, lane]:
            wp.atomic_min(out.best_cost, p, lane, c)


@wp.func
def lowest_cost(out: Outputs, p: int) -> float:
    """Problem p's lowest feasible cost: the minimum over its lanes (inf if none).  Eight lanes'
    loads per iteration (a fixed loop of 4, unrolled), so one thread does not wait for 32 loads
    one after the other."""
    best = float(wp.inf)
    for j in range(0, FEAS_LANES, 8):
        c0 = out.best_cost[p, j]
        c1 = out.best_cost[p, j + 1]
        c2 = out.best_cost[p, j + 2]
        c3 = out.best_cost[p, j + 3]
        c4 = out.best_cost[p, j + 4]
        c5 = out.best_cost[p, j + 5]
        c6 = out.best_cost[p, j + 6]
        c7 = out.best_cost[p, j + 7]
        best = wp.min(best, wp.min(wp.min(wp.min(c0, c1), wp.min(c2, c3)), wp.min(wp.min(c4, c5), wp.min(c6, c7))))
    return best


@wp.func
def feasible_count(out: Outputs, p: int) -> int:
    """Problem p's feasible candidates: the sum of its lanes, loaded as in ``lowest_cost``."""
    n = int(0)
    for j in range(0, FEAS_LANES, 8):
        n0 = out.n_feas[p, j]
        n1 = out.n_feas[p, j + 1]
        n2 = out.n_feas[p, j + 2]
        n3 = out.n_feas[p, j + 3]
        n4 = out.n_feas[p, j + 4]
        n5 = out.n_feas[p, j + 5]
        n6 = out.n_feas[p, j + 6]
        n7 = out.n_feas[p, j + 7]
        n = n + n0 + n1 + n2 + n3 + n4 + n5 + n6 + n7
    return n


@wp.kernel
def reset_best(n_per_problem: int, out: Outputs):
    """Problem p's argmin before a pass: no cost, index N, no feasible candidate."""
    p = wp.tid()
    out.best_idx[p] = n_per_problem
    for j in range(FEAS_LANES):
        out.best_cost[p, j] = wp.inf
        out.n_feas[p, j] = 0


@wp.kernel
def note_costs(n_per_problem: int, out: Outputs):
    """One thread per candidate: ``note_cost`` of its cost (the rows shape's parallel argmin on a
    GPU, with reset_best before and argmin_cost after: the same result as best_rows)."""
    tid = wp.tid()
    note_cost(out, tid // n_per_problem, tid, out.cost[tid])


# --- steps shape (GPU) --------------------------------------------------------------------------
#
# Thread index = k * rows + r (the step k is the slow index): the 32 threads of a warp work on 32
# consecutive rows / candidates at one step, so they read the same obstacle poses (one broadcast
# per load instead of 32 scattered rows) and consecutive entries of the step-major tables
# (Tables.lat etc. and Outputs.kflag / kprox are (K, rows) in this shape).

@wp.kernel
def profile_steps(lay: Layout, st: Starts, road: Road, lim: Limits, tab: Tables, out: Outputs, n_problems: int,
                  lat_rows: int, lon_rows: int):
    """One thread per (profile row, step): the lateral rows 0..lat_rows-1 (quintic; with
    shortlists also the largest |d| per problem and step, tab.lat_dk, zeroed before), then the
    longitudinal rows (quartic, path lookup, longitudinal bits).  Threads 0..P-1 also reset the
    argmin of this pass."""
    gid = wp.tid()
    R = lat_rows + lon_rows
    k = gid // R
    r = gid - k * R
    if gid < n_problems:
        out.best_idx[gid] = lay.n
        for j in range(FEAS_LANES):
            out.best_cost[gid, j] = wp.inf
            out.n_feas[gid, j] = 0
    if k >= lim.k_max:
        return
    t = float(k) * lim.dt
    if r < lat_rows:
        p = r // lay.n_lat
        d1 = lay.lat_src[r, 0]
        T = lay.lat_src[r, 2]
        n = n_points(T, lim.dt, lim.k_max)
        if wp.isfinite(d1) and k < n:
            d0 = st.state[p, 3]
            v0 = st.state[p, 4]
            a0 = st.state[p, 5]
            la = quintic_point(d0, v0, a0, quintic(d0, v0, a0, d1, T), t)
            tab.lat[k, r] = la
            if tab.shortlist != 0:
                wp.atomic_max(tab.lat_dk, p, k * DK_LANES + r % DK_LANES, wp.abs(la[0]))
    else:
        ro = r - lat_rows
        p = ro // lay.n_lon
        v1 = lay.lon_src[ro, 1]
        T = lay.lon_src[ro, 2]
        n = n_points(T, lim.dt, lim.k_max)
        if wp.isfinite(v1) and k < n:
            sv0 = st.state[p, 1]
            sa0 = st.state[p, 2]
            a = quartic_point(st.state[p, 0], sv0, sa0, quartic(sv0, sa0, v1, T), t)
            u = path_u(road, p, a[0])
            tab.lon_kflag[k, ro] = lon_point_flags(a, u, road.rows[p], lim)
            tab.lon_a[k, ro] = a
            tab.lon_b[k, ro] = ref_b(road, p, u)
            tab.lon_c[k, ro] = ref_c(road, p, u)
            tab.lon_d[k, ro] = ref_d(road, p, u)


@wp.func
def lateral_reach(tab: Tables, p: int, k: int) -> float:
    """The largest |d| of problem p's lateral rows at step k: the max over its DK_LANES lanes
    (eight lanes' loads per iteration, as in ``lowest_cost``)."""
    m = float(0.0)
    j0 = k * DK_LANES
    for j in range(0, DK_LANES, 8):
        c0 = tab.lat_dk[p, j0 + j]
        c1 = tab.lat_dk[p, j0 + j + 1]
        c2 = tab.lat_dk[p, j0 + j + 2]
        c3 = tab.lat_dk[p, j0 + j + 3]
        c4 = tab.lat_dk[p, j0 + j + 4]
        c5 = tab.lat_dk[p, j0 + j + 5]
        c6 = tab.lat_dk[p, j0 + j + 6]
        c7 = tab.lat_dk[p, j0 + j + 7]
        m = wp.max(m, wp.max(wp.max(wp.max(c0, c1), wp.max(c2, c3)), wp.max(wp.max(c4, c5), wp.max(c6, c7))))
    return m


@wp.kernel
def shortlist_steps(lay: Layout, st: Starts, obs: Obstacles, ego: EgoDiscs, lim: Limits, tab: Tables, lon_rows: int):
    """One thread per (longitudinal row, step): the obstacle shortlist of the point (after
    profile_steps; D = the problem's largest |d| at that step)."""
    gid = wp.tid()
    k = gid // lon_rows
    r = gid - k * lon_rows
    p = r // lay.n_lon
    n = n_points(lay.lon_src[r, 2], lim.dt, lim.k_max)
    if k < n:
        cap = tab.near_cap
        D = lateral_reach(tab, p, k) + 1.0e-3
        tab.near_n[k, r] = point_shortlist(obs, p, int(st.state[p, 7]) + k, tab.lon_b[k, r], D, ego, tab.near, k,
                                           r * cap, cap)


@wp.func
def candidate_step(lay: Layout, st: Starts, obs: Obstacles, ego: EgoDiscs, lim: Limits, w: Weights, tab: Tables,
                   out: Outputs, n_total: int, gid: int):
    """The work of thread gid = k * n_total + slot of the steps shape: Cartesian point, per-point
    bits, collision and proximity of step k of the slot's candidate (``candidate_steps`` and
    ``candidate_steps_bounded``).  The trajectory rows, where wanted, come from candidate_traj:
    writing them here kept 22 more registers per thread live in every pass."""
    k = gid // n_total
    j = gid - k * n_total  # thread slot: kflag / kprox are (K, slots)
    tid = candidate_of(lay, j)
    n = candidate_points(lay, tid, lim)
    if k < n:
        p = tid // lay.n
        lr = lat_row_of(lay, tid)
        orow = lon_row_of(lay, tid)
        la = tab.lat[k, lr]
        a = tab.lon_a[k, orow]
        b = tab.lon_b[k, orow]
        c = tab.lon_c[k, orow]
        bnd = tab.lon_d[k, orow]
        kf = tab.lon_kflag[k, orow]
        cnt = int(-1)
        if tab.shortlist != 0:
            cnt = tab.near_n[k, orow]
        sl = frenet_slope(la, a, c[1], lim.min_sd)
        mo = cartesian_motion(la, a, c, sl)
        pose = cartesian_pose(la, b, mo)
        flag = point_flags(sl, mo, lim) | kf | road_flags(la[0], mo, c[1], bnd, ego, lim)
        step = int(st.state[p, 7]) + k
        oc = obstacles_listed(obs, p, step, pose, ego, 1, tab.near, k, orow * tab.near_cap, cnt)
        flag = flag | int(oc[1])
        prox = float(0.0)
        if oc[0] < NO_OBSTACLE:
            prox = wp.exp(-w.w_dist * wp.sqrt(oc[0]))
        out.kflag[k, j] = flag
        out.kprox[k, j] = prox


@wp.kernel
def candidate_steps(lay: Layout, st: Starts, obs: Obstacles, ego: EgoDiscs, lim: Limits, w: Weights, tab: Tables,
                    out: Outputs, n_total: int):
    """One thread per (step, candidate): ``candidate_step``, with as many registers as nvcc likes
    (for passes that fit the GPU in one wave, where one thread's chain of loads is the time)."""
    candidate_step(lay, st, obs, ego, lim, w, tab, out, n_total, wp.tid())


@wp.kernel
def candidate_steps_bounded(lay: Layout, st: Starts, obs: Obstacles, ego: EgoDiscs, lim: Limits, w: Weights,
                            tab: Tables, out: Outputs, n_total: int):
    """``candidate_steps`` compiled under launch bounds (``LAUNCH_BOUNDS``): fewer registers, more
    threads per SM, for passes of many waves, where hiding latency is the time."""
    candidate_step(lay, st, obs, ego, lim, w, tab, out, n_total, wp.tid())


@wp.kernel
def candidate_traj(lay: Layout, lim: Limits, tab: Tables, out: Outputs, n_total: int):
    """One thread per (step, candidate): trajectory row out.traj[tid, k] from the step-major
    profile tables, with the functions and inputs candidate_steps uses for the point (so the
    same values bit for bit); rows past a candidate's last point are left as they are (zeroed
    before the pass)."""
    gid = wp.tid()
    k = gid // n_total
    tid = gid - k * n_total
    n = candidate_points(lay, tid, lim)
    if k < n:
        lr = lat_row_of(lay, tid)
        orow = lon_row_of(lay, tid)
        la = tab.lat[k, lr]
        a = tab.lon_a[k, orow]
        b = tab.lon_b[k, orow]
        c = tab.lon_c[k, orow]
        sl = frenet_slope(la, a, c[1], lim.min_sd)
        mo = cartesian_motion(la, a, c, sl)
        traj_row(out.traj, tid, k, float(k) * lim.dt, la, a, b, c, sl, mo, cartesian_pose(la, b, mo))


@wp.kernel
def candidate_sums(lay: Layout, st: Starts, lim: Limits, w: Weights, tab: Tables, out: Outputs):
    """Per candidate: reduce its steps (in step order) to terms, cost and bits; atomic min cost
    and count of the feasible ones.  Eight steps per iteration, their loads issued first (past
    the last point the index is clamped to it and the step is not added), so the sums are those
    of the serial loop, bit for bit: a small pass waits for this thread's chain of loads (N = 1000:
    15.9 us one step at a time and 11.8 us four at a time on an H200; 11.0 us four and 10.0 us
    eight at a time on an H100)."""
    j = wp.tid()  # thread slot, as in candidate_steps
    tid = candidate_of(lay, j)
    p = tid // lay.n
    lr = lat_row_of(lay, tid)
    orow = lon_row_of(lay, tid)
    n = candidate_points(lay, tid, lim)
    flag = int(0)
    if n == 0:
        flag = INVALID
    vt = st.state[p, 6]
    acc = wp.vec4(0.0, 0.0, 0.0, 0.0)  # add_step_terms
    prox = float(0.0)
    last = n - 1
    k = int(0)
    while k < n:
        k1 = wp.min(k + 1, last)
        k2 = wp.min(k + 2, last)
        k3 = wp.min(k + 3, last)
        k4 = wp.min(k + 4, last)
        k5 = wp.min(k + 5, last)
        k6 = wp.min(k + 6, last)
        k7 = wp.min(k + 7, last)
        la0 = tab.lat[k, lr]
        la1 = tab.lat[k1, lr]
        la2 = tab.lat[k2, lr]
        la3 = tab.lat[k3, lr]
        la4 = tab.lat[k4, lr]
        la5 = tab.lat[k5, lr]
        la6 = tab.lat[k6, lr]
        la7 = tab.lat[k7, lr]
        a0 = tab.lon_a[k, orow]
        a1 = tab.lon_a[k1, orow]
        a2 = tab.lon_a[k2, orow]
        a3 = tab.lon_a[k3, orow]
        a4 = tab.lon_a[k4, orow]
        a5 = tab.lon_a[k5, orow]
        a6 = tab.lon_a[k6, orow]
        a7 = tab.lon_a[k7, orow]
        x0 = out.kprox[k, j]
        x1 = out.kprox[k1, j]
        x2 = out.kprox[k2, j]
        x3 = out.kprox[k3, j]
        x4 = out.kprox[k4, j]
        x5 = out.kprox[k5, j]
        x6 = out.kprox[k6, j]
        x7 = out.kprox[k7, j]
        f0 = out.kflag[k, j]
        f1 = out.kflag[k1, j]
        f2 = out.kflag[k2, j]
        f3 = out.kflag[k3, j]
        f4 = out.kflag[k4, j]
        f5 = out.kflag[k5, j]
        f6 = out.kflag[k6, j]
        f7 = out.kflag[k7, j]
        flag = flag | f0 | f1 | f2 | f3 | f4 | f5 | f6 | f7
        acc = add_step_terms(acc, la0, a0, vt)
        prox = prox + x0
        if k + 1 < n:
            acc = add_step_terms(acc, la1, a1, vt)
            prox = prox + x1
        if k + 2 < n:
            acc = add_step_terms(acc, la2, a2, vt)
            prox = prox + x2
        if k + 3 < n:
            acc = add_step_terms(acc, la3, a3, vt)
            prox = prox + x3
        if k + 4 < n:
            acc = add_step_terms(acc, la4, a4, vt)
            prox = prox + x4
        if k + 5 < n:
            acc = add_step_terms(acc, la5, a5, vt)
            prox = prox + x5
        if k + 6 < n:
            acc = add_step_terms(acc, la6, a6, vt)
            prox = prox + x6
        if k + 7 < n:
            acc = add_step_terms(acc, la7, a7, vt)
            prox = prox + x7
        k = k + 8
    c = write_terms(out, tid, n, lay.cand[tid, 2], flag, w, lim.dt, acc[0], acc[1], acc[2], prox, acc[3],
                    vt - lay.cand[tid, 1])
    note_cost(out, p, tid, c)


@wp.kernel
def candidate_walk(lay: Layout, st: Starts, obs: Obstacles, ego: EgoDiscs, lim: Limits, w: Weights, tab: Tables,
                   out: Outputs):
    """The walk shape: one thread per candidate (slot, ``candidate_of``) walks its steps over the
    steps shape's step-major tables (profile_steps, shortlist_steps), doing per step what
    candidate_steps does and summing as candidate_sums does, in step order: the steps shape's
    results bit for bit, without the (K, N) per-point arrays between two kernels.  For large
    passes (many problems), where one thread per (step, candidate) scans 32 different shortlists
    per warp; in longitudinal-row-major slots a warp shares one row's tables and shortlist.
    The disc tests stop at the first collision (the bits and distances stay the same).  The
    shortlist scan is inline, as in combine_rows."""
    tid = candidate_of(lay, wp.tid())
    p = tid // lay.n
    lr = lat_row_of(lay, tid)
    orow = lon_row_of(lay, tid)
    n = candidate_points(lay, tid, lim)
    flag = int(0)
    if n == 0:
        flag = INVALID
    vt = st.state[p, 6]
    tstart = int(st.state[p, 7])
    m_obs = obs.count[p]
    cap = tab.near_cap
    acc = wp.vec4(0.0, 0.0, 0.0, 0.0)  # add_step_terms
    prox = float(0.0)
    for k in range(n):
        la = tab.lat[k, lr]
        a = tab.lon_a[k, orow]
        b = tab.lon_b[k, orow]
        c = tab.lon_c[k, orow]
        sl = frenet_slope(la, a, c[1], lim.min_sd)
        mo = cartesian_motion(la, a, c, sl)
        pose = cartesian_pose(la, b, mo)
        flag = flag | point_flags(sl, mo, lim) | tab.lon_kflag[k, orow] | road_flags(la[0], mo, c[1],
                                                                                      tab.lon_d[k, orow], ego, lim)
        step = tstart + k
        cnt = int(-1)
        if tab.shortlist != 0:
            cnt = tab.near_n[k, orow]
        x = float(0.0)
        if step < obs.steps and cnt != 0:
            row = p * obs.steps + step
            best = float(NO_OBSTACLE)
            n_loop = cnt
            if cnt < 0:
                n_loop = m_obs
            for jj in range(n_loop):
                j = jj
                if cnt > 0:  # a shortlist lists only obstacles present at this step
                    j = tab.near[k, orow * cap + jj]
                if cnt > 0 or obs.valid[row, j] != 0:
                    op = obs.pose[row, j]
                    ex = op[0] - pose[0]
                    ey = op[1] - pose[1]
                    d2 = ex * ex + ey * ey
                    best = wp.min(best, d2)
                    if (flag & COLLISION) == 0:
                        flag = flag | ego_hits_obstacle(pose, op, obs.geom[p, j], d2, ego)
            if best < NO_OBSTACLE:
                x = wp.exp(-w.w_dist * wp.sqrt(best))
        acc = add_step_terms(acc, la, a, vt)
        prox = prox + x
    cost = write_terms(out, tid, n, lay.cand[tid, 2], flag, w, lim.dt, acc[0], acc[1], acc[2], prox, acc[3],
                       vt - lay.cand[tid, 1])
    note_cost(out, p, tid, cost)


@wp.kernel
def argmin_cost(n_per_problem: int, out: Outputs):
    """The lowest index of problem p's minimum cost.  A candidate at the minimum holds its own
    lane's lowest cost, so only those (about one per lane) read all the lanes."""
    tid = wp.tid()
    p = tid // n_per_problem
    c = out.cost[tid]
    if c < wp.inf and c == out.best_cost[p, tid % FEAS_LANES]:
        if c == lowest_cost(out, p):
            wp.atomic_min(out.best_idx, p, tid - p * n_per_problem)


# --- the chosen plan ------------------------------------------------------------------------------

@wp.kernel
def best_trajectory(lay: Layout, st: Starts, road: Road, lim: Limits, tab: Tables, out: Outputs, steps: int):
    """One thread per (problem, step): the argmin candidate's trajectory row (zeros past its last
    point or if none is feasible): after a steps-shape pass (steps = 1) from the pass's own
    step-major profile tables, else recomputed from its end state with the same functions; and
    the problem's summary row best_info[p] = (cost, terms, d_f, s_d_f, T, n_steps, feasible count,
    index or -1)."""
    tid = wp.tid()
    K = lim.k_max
    p = tid // K
    k = tid - p * K
    i = out.best_idx[p]
    n = int(0)
    ci = p * lay.n + i
    if i < lay.n:
        n = candidate_points(lay, ci, lim)
    if k < n:
        t = float(k) * lim.dt
        la = wp.vec4(0.0, 0.0, 0.0, 0.0)
        a = wp.vec4(0.0, 0.0, 0.0, 0.0)
        b = wp.vec4(0.0, 0.0, 0.0, 0.0)
        c = wp.vec4(0.0, 0.0, 0.0, 0.0)
        if steps != 0:  # the tables hold this candidate's points (one chain of loads less to wait for)
            orow = lon_row_of(lay, ci)
            la = tab.lat[k, lat_row_of(lay, ci)]
            a = tab.lon_a[k, orow]
            b = tab.lon_b[k, orow]
            c = tab.lon_c[k, orow]
        else:
            d1 = lay.cand[ci, 0]
            v1 = lay.cand[ci, 1]
            T = lay.cand[ci, 2]
            s0 = st.state[p, 0]
            sv0 = st.state[p, 1]
            sa0 = st.state[p, 2]
            d0 = st.state[p, 3]
            dv0 = st.state[p, 4]
            da0 = st.state[p, 5]
            la = quintic_point(d0, dv0, da0, quintic(d0, dv0, da0, d1, T), t)
            a = quartic_point(s0, sv0, sa0, quartic(sv0, sa0, v1, T), t)
            u = path_u(road, p, a[0])
            b = ref_b(road, p, u)
            c = ref_c(road, p, u)
        sl = frenet_slope(la, a, c[1], lim.min_sd)
        mo = cartesian_motion(la, a, c, sl)
        traj_row(out.best_traj, p, k, t, la, a, b, c, sl, mo, cartesian_pose(la, b, mo))
    else:
        for f in range(N_TRAJ):
            out.best_traj[p, k, f] = 0.0
    if k == 0:
        if i < lay.n:
            out.best_info[p, 0] = out.cost[ci]
            for j in range(N_TERMS):
                out.best_info[p, 1 + j] = out.terms[j, ci]
            out.best_info[p, N_TERMS + 1] = lay.cand[ci, 0]
            out.best_info[p, N_TERMS + 2] = lay.cand[ci, 1]
            out.best_info[p, N_TERMS + 3] = lay.cand[ci, 2]
            out.best_info[p, N_TERMS + 4] = float(n)
            out.best_info[p, N_TERMS + 6] = float(i)
        else:
            out.best_info[p, 0] = wp.inf
            for j in range(N_TERMS + 4):
                out.best_info[p, 1 + j] = 0.0
            out.best_info[p, N_TERMS + 6] = -1.0
        out.best_info[p, N_TERMS + 5] = float(feasible_count(out, p))


# ---------------------------------------------------------------------------------------------
# Host launchers: each owns its kernel's dim and device and names the outputs it writes.
#
# ``LaunchCache`` records each launch once (``record_cmd=True``) and afterwards re-packs only
# the arguments that changed.  Struct arguments: ``pack_arg`` hands a recorded launch the
# struct instance's own ctypes object (Warp 1.5.1 and 1.20 alike), so changing a field of the
# same instance is seen by the next launch without re-packing; a different instance is
# re-packed here.  A captured CUDA graph, however, keeps the values it was captured with.

def set_launch_bounds(kernel, threads: int, blocks: int) -> None:
    """Compile ``kernel`` for CUDA with ``__launch_bounds__(threads, blocks)``: at most ``threads``
    threads per block, and registers few enough for ``blocks`` such blocks per SM (on sm_90,
    65536 / (threads * blocks) per thread).  Without it nvcc gives a kernel as many registers as
    it likes: candidate_steps took 116 on sm_90, so 2 blocks of 256 threads (16 of 64 warps) fit
    on an SM, too few to hide the latency of its chains of loads.  No effect on the CPU.  Call it
    before the module's first launch; every launch of the kernel must use <= ``threads`` threads
    per block.

    Newer Warp has the option itself (``launch_bounds`` of ``wp.kernel``, kept per kernel and
    hashed); Warp 1.5 (the GPU machine's payload) has not, so there the kernel's CUDA source gets
    the attribute through a wrapper of Warp's code generator, and the bounds also go into the
    module options, whose values Warp hashes (a changed bound is then a new module, not a stale
    cached one).  The wrapper is what the GPU machine runs: there the bounds showed as 80
    registers per thread in Nsight Compute for (256, 3), and as the timings of
    results/2026-12-23_gpu_s9/; on the CPU ``bounded_source`` is tested.  A launch of a bounded
    kernel with more threads per block than its bound is refused when it is first recorded
    (``LaunchCache.prepare``): CUDA would not run it, and Warp 1.5 only prints the error."""
    if threads > 0:
        kernel.options["launch_bounds"] = (int(threads), int(blocks))
    else:  # threads <= 0: no bounds
        kernel.options.pop("launch_bounds", None)
    module = kernel.module
    if "launch_bounds" not in inspect.signature(wp.kernel).parameters:
        _bounds_in_codegen()
        ks = module.kernels
        ks = ks.values() if isinstance(ks, dict) else ks
        tags = {k.key: k.options["launch_bounds"] for k in ks if "launch_bounds" in k.options}
        module.options["wp_sp_launch_bounds"] = repr(sorted(tags.items()))
    module.mark_modified()  # rehash (and so rebuild) at the next load, also after an earlier one


def _bounds_in_codegen() -> None:
    """Warp without a ``launch_bounds`` option: wrap ``warp.codegen.codegen_kernel`` (once) so that
    a CUDA kernel with ``options["launch_bounds"]`` is declared ``__launch_bounds__(t, b)``."""
    import warp.codegen as cg

    if getattr(cg.codegen_kernel, "wp_sp_bounds", False):
        return
    plain = cg.codegen_kernel

    def codegen_kernel(kernel, device, options):
        src = plain(kernel, device, options)
        b = kernel.options.get("launch_bounds")
        if device == "cuda" and b:
            src = bounded_source(src, b, kernel.key)
        return src

    codegen_kernel.wp_sp_bounds = True
    cg.codegen_kernel = codegen_kernel


def bounded_source(src: str, bounds: tuple, name: str = "kernel") -> str:
    """A kernel's CUDA source (Warp 1.5's template: ``extern "C" __global__ void <name>_cuda_kernel_forward(``,
    the forward kernel first) with ``__launch_bounds__(threads, blocks)`` on its forward kernel."""
    head = 'extern "C" __global__ void '
    if head not in src:
        raise RuntimeError(f"set_launch_bounds: unexpected CUDA source for {name} in Warp {wp.config.version}")
    return src.replace(head, f"{head}__launch_bounds__({bounds[0]}, {bounds[1]}) ", 1)


class LaunchCache:
    """Recorded launches keyed by (kernel, slot); only changed arguments are re-packed.

    Launches of up to ``SMALL_DIM`` threads keep one recorded launch per dim: small searches
    such as FISS+ alternate between a few sizes, and ``set_dim`` costs about as much as a
    one-row CPU kernel (~2.5 us).  Larger ones share one per (kernel, slot) and are resized.

    On the CPU, a recorded launch that has run once is run again by ``_cpu_call``: the call of
    Warp's own CPU ``invoke`` without its per-launch bookkeeping (2.2 us of 7.7 for a one-row
    direct_rows), where ``cpu_call_supported`` finds that call in the installed Warp."""

    SMALL_DIM = 64

    def __init__(self):
        self._cmds: dict = {}  # key -> [recorded launch, its arguments, dim, CPU call (None: not built yet, False: none)]

    def launch(self, kernel, dim: int, args: list, device, slot=0, block_dim: int = 256) -> None:
        hit = self._entry(kernel, dim, args, device, slot, block_dim)
        call = hit[3]
        if call and call[3]._apic_capture is None:  # (under a CPU graph capture Warp records instead)
            fwd, args_type, params = call[:3]
            fwd(_byref(params[0]), _byref(args_type(*params[1:])))
            return
        hit[0].launch()
        if call is None:
            hit[3] = _cpu_call(hit[0]) or False  # False: Warp's own launch every time (CUDA)

    def prepare(self, kernel, dim: int, args: list, device, slot=0, block_dim: int = 256):
        """The recorded launch for (kernel, slot) with these arguments, not yet run."""
        return self._entry(kernel, dim, args, device, slot, block_dim)[0]

    def _entry(self, kernel, dim: int, args: list, device, slot, block_dim: int) -> list:
        key = (kernel.key, slot, dim if dim <= self.SMALL_DIM else 0, block_dim)
        hit = self._cmds.get(key)
        if hit is None:
            bound = kernel.options.get("launch_bounds")
            if bound and block_dim > bound[0]:  # the kernel's declared contract, on every device
                raise ValueError(f"{kernel.key}: {block_dim} threads per block exceed its launch bounds {bound}")
            cmd = wp.launch(kernel, dim=dim, inputs=args, device=device, record_cmd=True, block_dim=block_dim)
            hit = self._cmds[key] = [cmd, list(args), dim, None]
            return hit
        cmd, old, odim = hit[:3]
        if dim == odim and all(map(operator.is_, args, old)):  # the common case: nothing changed
            return hit
        for i, (new, prev) in enumerate(zip(args, old)):
            if new is prev:
                continue
            if type(new) is type(prev) and isinstance(new, (int, float)) and new == prev:
                continue  # equal scalars (arrays and struct instances are compared by identity)
            cmd.set_param_at_index(i, new)
            old[i] = new
            if hit[3]:
                hit[3] = None  # (the next launch goes through Warp, then the CPU call is rebuilt)
        if dim != odim:
            cmd.set_dim(dim)
            hit[2] = dim
            if hit[3]:
                hit[3] = None
        return hit


_byref = ctypes.byref
_CPU_CALL: list = []  # [bool]: cpu_call_supported's answer, found once


def cpu_call_supported() -> bool:
    """Whether the installed Warp runs a recorded CPU launch as ``_cpu_call`` replays it: Launch.launch
    calls ``invoke(self.kernel, self.hooks, self.params, self.adjoint)``, which packs the parameters
    after the launch bounds into the kernel's cached ``ArgsStruct`` and calls
    ``hooks.forward(ctypes.byref(params[0]), ctypes.byref(args))`` (Warp 1.20; found in the source
    text, so any other Warp falls back to ``Launch.launch``), where the only other step of its CPU
    branch is the CPU graph capture (APIC): while one is active (``runtime._apic_capture``), the
    launch goes through Warp.  Struct parameters are copied into the argument struct at every call,
    as Warp does, so a changed field of the same struct instance is seen."""
    if not _CPU_CALL:
        ok = False
        try:
            from warp._src import context as ctx

            inv, launch = inspect.getsource(ctx.invoke), inspect.getsource(ctx.Launch.launch)
            cpu = launch[launch.index("if self.device.is_cpu:"):launch.index("\n        else:\n")]  # its CPU branch
            ok = ("hooks.forward(ctypes.byref(params[0]), ctypes.byref(args))" in inv
                  and "args = ArgsStruct()" in inv and "setattr(args, field[0], params[1 + i])" in inv
                  and "apic_capture = _get_apic_capture_for_device(self.device)" in launch
                  and cpu.count("invoke(") == 2  # invoke_cpu_blocks (block_dim > 1) and invoke
                  and "invoke(self.kernel, self.hooks, self.params, self.adjoint)" in cpu
                  and hasattr(ctx.runtime, "_apic_capture"))
        except (ImportError, AttributeError, OSError, TypeError, ValueError):
            ok = False
        _CPU_CALL.append(ok)
    return _CPU_CALL[0]


def _cpu_call(cmd):
    """(forward hook, argument struct type, parameter list, Warp's runtime) of a recorded CPU launch that has run
    through Warp once (so that Warp has built and cached its argument struct type), or None."""
    if not (cmd.device.is_cpu and cpu_call_supported()) or cmd.adjoint or cmd.block_dim > 1:
        return None
    params = cmd.params
    cached = getattr(cmd.kernel, "_invoke_cache", {}).get((tuple(type(p) for p in params[1:]), False))
    if cached is None or len(cached) != 2:
        return None
    args_type, fields = cached
    if len(fields) != len(params) - 1:
        return None
    from warp._src import context as ctx
    return cmd.hooks.forward, args_type, params, ctx.runtime


def _launch(kernel, dim, args, device, cache: LaunchCache | None, slot=0, block_dim: int = 256) -> None:
    if dim <= 0:
        return
    if cache is None:
        wp.launch(kernel, dim=dim, inputs=args, device=device, block_dim=block_dim)
    else:
        cache.launch(kernel, dim, args, device, slot, block_dim)


def _chunked(kernel, n_total, args, device, pool, chunks, cache) -> None:
    """args + [tid_offset]; on the CPU with a pool, contiguous ranges run on several threads
    (Warp releases the GIL in CPU kernels); the launches are packed in this thread."""
    if pool is None or chunks <= 1 or not device.is_cpu:
        _launch(kernel, n_total, list(args) + [0], device, cache)
        return
    cache = cache if cache is not None else LaunchCache()
    bounds = [n_total * c // chunks for c in range(chunks + 1)]
    cmds = [cache.prepare(kernel, b - a, list(args) + [a], device, ("chunk", c))
            for c, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])) if b > a]
    futs = [pool.submit(cmd.launch) for cmd in cmds]
    for f in futs:
        f.result()


#: CUDA launch bounds (threads per block, blocks per SM) of the kernels whose registers limited how
#: many threads an SM holds: ``set_launch_bounds``.  Every launch of these uses <= 256 threads.
LAUNCH_BOUNDS = {"candidate_steps_bounded": (256, 4), "candidate_walk": (256, 4)}
for _name, _bounds in LAUNCH_BOUNDS.items():
    set_launch_bounds(globals()[_name], *_bounds)

#: threads per block of candidate_walk (Warp's default is 256).  256 x 19040 on an H100
#: (2026-12-22, results/2026-12-22_gpu_h100_s7/call4_*): 64: 9.70 ms, 128: 10.00, 256: 10.96, 512: 12.06
WALK_BLOCK_DIM = 64


def launch_lateral_rows(n_rows, lay, st, lim, tab, *, device, cache=None):
    """Writes tab.lat, tab.lat_sum for n_rows lateral rows and tab.lat_dmax (zeroed here)."""
    tab.lat_dmax.zero_()
    _launch(lateral_rows, n_rows, [lay, st, lim, tab], device, cache)


def launch_longitudinal_rows(n_rows, lay, st, road, obs, ego, lim, tab, *, device, cache=None):
    """Writes tab.lon_a/b/c/d, lon_sum, lon_flag and the shortlists near / near_n (needs lat_dmax)."""
    _launch(longitudinal_rows, n_rows, [lay, st, road, obs, ego, lim, tab], device, cache)


def launch_combine_rows(n_total, lay, st, obs, ego, lim, w, tab, out, *, device, pool=None, chunks=1, cache=None):
    """Writes out.cost, reasons, terms, npts (and traj if out.want_traj) from the profile tables."""
    _chunked(combine_rows, n_total, [lay, st, obs, ego, lim, w, tab, out], device, pool, chunks, cache)


def launch_direct_rows(n_total, lay, st, road, obs, ego, lim, w, out, *, device, pool=None, chunks=1, cache=None):
    """Writes out.cost, reasons, terms, npts (and traj) for arbitrary candidates, no tables."""
    _chunked(direct_rows, n_total, [lay, st, road, obs, ego, lim, w, out], device, pool, chunks, cache)


def launch_best_rows(n_problems, n_per_problem, out, *, device, cache=None):
    """Writes out.best_cost, out.best_idx and out.n_feas (serial argmin and count per problem)."""
    _launch(best_rows, n_problems, [n_per_problem, out], device, cache)


def launch_reset_best(n_problems, n_per_problem, out, *, device, cache=None):
    """Writes out.best_cost = inf, out.best_idx = N and out.n_feas = 0 for every problem."""
    _launch(reset_best, n_problems, [n_per_problem, out], device, cache)


def launch_note_costs(n_total, n_per_problem, out, *, device, cache=None):
    """Atomic min of out.cost into out.best_cost and count into out.n_feas (after launch_reset_best)."""
    _launch(note_costs, n_total, [n_per_problem, out], device, cache)


def launch_parallel_argmin(n_problems, n_per_problem, out, *, device, cache=None):
    """Writes out.best_cost, out.best_idx and out.n_feas as launch_best_rows does, in parallel over
    the candidates (reset, note, argmin): for GPUs, where the serial scan of best_rows is one
    thread per problem."""
    launch_reset_best(n_problems, n_per_problem, out, device=device, cache=cache)
    launch_note_costs(n_problems * n_per_problem, n_per_problem, out, device=device, cache=cache)
    launch_argmin(n_problems * n_per_problem, n_per_problem, out, device=device, cache=cache)


def launch_profile_steps(lat_rows, lon_rows, n_problems, lay, st, road, lim, tab, out, *, device, cache=None):
    """Writes tab.lat (lat_rows lateral rows) and tab.lon_a/b/c/d, lon_kflag (lon_rows rows), each
    (K, rows), and with tab.shortlist set tab.lat_dk (zeroed here); resets out.best_cost / best_idx /
    n_feas."""
    if tab.shortlist != 0:
        tab.lat_dk.zero_()
    dim = max((lat_rows + lon_rows) * lim.k_max, n_problems)
    _launch(profile_steps, dim, [lay, st, road, lim, tab, out, n_problems, lat_rows, lon_rows], device, cache)


def launch_shortlist_steps(lon_rows, lay, st, obs, ego, lim, tab, *, device, cache=None):
    """Writes tab.near and tab.near_n ((K, ...) each) for lon_rows longitudinal rows (needs tab.lat_dk)."""
    _launch(shortlist_steps, lon_rows * lim.k_max, [lay, st, obs, ego, lim, tab, lon_rows], device, cache)


#: passes of at least this many candidates are "large" on a GPU: candidate_steps_bounded (64 registers)
#: with 256 threads per block; smaller ones run candidate_steps (94 registers, one wave: one thread's
#: chain is the time) with SMALL_STEPS_BLOCK_DIM and candidate_sums with SMALL_SUMS_BLOCK_DIM threads per
#: block, so that their few blocks spread over more SMs.  Measured (results/2026-12-23_gpu_s9/): at 64
#: registers an early version took 18.2 us for 1 000 candidates against 15.7 unbounded (H200), and
#: 42.4 us for 19 040 against 57.7 (H100); the small blocks took a 1 000-candidate pass from 50.6 to
#: 48.6 us (H100, three rounds each).
#: (Warp 1.5 rebuilds or reloads a module whenever a launch's block size differs from its last one, so
#: a small pass's first launches, at 256, 128 and 64 threads, load kernels.frenet three times, and a
#: new kernel cache builds it three times; the recorded launches then keep their own builds.)
STEPS_BOUNDED_MIN = 4096
SMALL_STEPS_BLOCK_DIM = 128
SMALL_SUMS_BLOCK_DIM = 64


def _small_gpu_pass(n_total, device) -> bool:
    """A steps-shape pass of fewer than STEPS_BOUNDED_MIN candidates on a GPU: candidate_steps and
    candidate_sums with the small block sizes (elsewhere Warp's 256 threads per block)."""
    return device.is_cuda and n_total < STEPS_BOUNDED_MIN


def launch_candidate_steps(n_total, lay, st, obs, ego, lim, w, tab, out, *, device, cache=None):
    """Writes out.kflag, out.kprox ((K, n_total) each, by thread slot: ``candidate_of``) for n_total
    candidates x K steps: ``candidate_steps``, or for STEPS_BOUNDED_MIN candidates and more on a
    GPU the same work under launch bounds (``candidate_steps_bounded``).  Block sizes: see
    STEPS_BOUNDED_MIN (the CPU keeps Warp's default)."""
    small = _small_gpu_pass(n_total, device)
    kern = candidate_steps_bounded if (device.is_cuda and not small) else candidate_steps
    _launch(kern, n_total * lim.k_max, [lay, st, obs, ego, lim, w, tab, out, n_total], device, cache,
            block_dim=SMALL_STEPS_BLOCK_DIM if small else 256)


def launch_candidate_traj(n_total, lay, lim, tab, out, *, device, cache=None):
    """Writes out.traj (n_total candidates x K steps, from the step-major tables; zeroed before)."""
    _launch(candidate_traj, n_total * lim.k_max, [lay, lim, tab, out, n_total], device, cache)


def launch_candidate_sums(n_total, lay, st, lim, w, tab, out, *, device, cache=None):
    """Writes out.cost, reasons, terms, npts; atomic min into out.best_cost, atomic count into out.n_feas."""
    _launch(candidate_sums, n_total, [lay, st, lim, w, tab, out], device, cache,
            block_dim=SMALL_SUMS_BLOCK_DIM if _small_gpu_pass(n_total, device) else 256)


def launch_candidate_walk(n_total, lay, st, obs, ego, lim, w, tab, out, *, device, cache=None):
    """Writes out.cost / total / reasons / terms / npts of n_total candidates and notes
    their costs for argmin_cost (after profile_steps and, with tab.shortlist set, shortlist_steps).
    Threads per block: ``WALK_BLOCK_DIM``, read at each launch."""
    _launch(candidate_walk, n_total, [lay, st, obs, ego, lim, w, tab, out], device, cache, block_dim=WALK_BLOCK_DIM)


def launch_argmin(n_total, n_per_problem, out, *, device, cache=None):
    """Writes out.best_idx (lowest index of the minimum cost; needs out.best_cost)."""
    _launch(argmin_cost, n_total, [n_per_problem, out], device, cache)


def launch_best_trajectory(n_problems, lay, st, road, lim, tab, out, steps, *, device, cache=None):
    """Writes out.best_traj (P, K, N_TRAJ) and out.best_info (P, N_BEST) from out.best_idx (steps:
    the pass was a steps-shape one, whose tables it reads)."""
    _launch(best_trajectory, n_problems * lim.k_max, [lay, st, road, lim, tab, out, int(steps)], device, cache)
