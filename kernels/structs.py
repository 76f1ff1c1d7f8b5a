"""The Warp structs and constants of the batched evaluator: the parameter groups every kernel takes
(road, obstacles, start states, ego discs, limits, cost weights, candidate layout, profile tables,
outputs) and the rejection bits.  Structs only; the kernels are ``kernels.frenet``'s.
"""
from __future__ import annotations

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
    """Per-problem start: state[p] = [s, s_d, s_dd, d, d_d, d_dd, v_target, t0, s_max] (t0 as float;
    s_max: the arc length the footprint's front must not pass, a large value for none)."""

    state: wp.array2d(dtype=float)  # (P, 9)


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
    half_length: float  # [m] the ego's half length: its front lies this far ahead of s along the path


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
