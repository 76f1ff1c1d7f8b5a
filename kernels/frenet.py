"""Warp kernels of the batched Frenet candidate evaluator, and their host launchers.

Every kernel is a pure function of its array arguments.  Each kernel has exactly one host
launcher (``launch_*``) that owns the launch dimension and the device and names the outputs
it writes.  The kernels use only the Warp API subset shared by Warp 1.5 (GPU machine) and the
newest Warp (CI, CPU): plain ``wp.array`` / ``wp.array2d`` / ``wp.array3d`` annotations,
32-bit atomics, no tiles.

Data layout for a batch of P problems with N candidates each (candidate t = p * N + i):

* lateral profiles (P * N_lat): quintic d(t) per (d_f, T); table ``lat_tab[row, k]`` =
  (d, d_d, d_dd, d_ddd) and per-row sums (sum d_dd^2, sum d_ddd^2, sum d^2);
* longitudinal profiles (P * N_lon): quartic s(t) per (s_d_f, T) with the reference-path
  lookup at s(t_k): ``lon_a`` = (s, s_d, s_dd, s_ddd), ``lon_b`` = (x_r, y_r, cos th_r, sin th_r),
  ``lon_c`` = (th_r, kappa_r, dkappa_r, 0); per-row sums and flags;
* a candidate combines lateral row p * N_lat + lat_idx[i] with longitudinal row
  p * N_lon + lon_idx[i]; with ``identity`` set, both indices are i (arbitrary samples).
  For grids the two profile sets are shared by many candidates (the "factorised" path).
"""
from __future__ import annotations

import warp as wp

# Rejection bits (mirrors warp_sp.containers.REJECT_*).
SPEED = wp.constant(1)
ACCEL = wp.constant(2)
CURV = wp.constant(4)
OFFPATH = wp.constant(8)
COLLISION = wp.constant(16)
INVALID = wp.constant(32)

N_TERMS = 6  # rows of the (term, N) cost array: speed, accel, jerk, obstacle, lateral, time
N_TRAJ = 15  # trajectory fields, see warp_sp.containers.TRAJ_FIELDS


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
    ex = px - op[0]
    ey = py - op[1]
    t = ex * op[2] + ey * op[3]
    n = obstacle_discs(g)
    i = int(0)
    if n > 1:
        i = wp.clamp(int(wp.floor((t - g[1]) / g[2] + 0.5)), 0, n - 1)
    oo = g[1] + float(i) * g[2]
    qx = op[0] + oo * op[2] - px
    qy = op[1] + oo * op[3] - py
    return qx * qx + qy * qy < rr


@wp.kernel
def lateral_profiles(
    src: wp.array2d(dtype=float),  # (P*R, 3) rows [d_f, *, T] (column 1 unused)
    rows_per_problem: int,
    ego: wp.array2d(dtype=float),  # (P, 6) [s, s_d, s_dd, d, d_d, d_dd]
    dt: float,
    k_max: int,
    lat_tab: wp.array2d(dtype=wp.vec4),  # out (P*R, K_max) (d, d_d, d_dd, d_ddd)
    lat_sum: wp.array(dtype=wp.vec3),  # out (P*R,) (sum d_dd^2, sum d_ddd^2, sum d^2)
    lat_dmax: wp.array(dtype=float),  # out (P,) max |d| over all rows and points (zeroed by the launcher)
):
    r = wp.tid()
    p = r // rows_per_problem
    d1 = src[r, 0]
    T = src[r, 2]
    n = n_points(T, dt, k_max)
    if not wp.isfinite(d1):
        n = 0
    d0 = ego[p, 3]
    v0 = ego[p, 4]
    a0 = ego[p, 5]
    c2 = 0.5 * a0
    acc = wp.vec3(0.0, 0.0, 0.0)
    dabs = float(0.0)
    if n > 0:
        T2 = T * T
        T3 = T2 * T
        h = d1 - (d0 + v0 * T + c2 * T2)
        b = -(v0 + 2.0 * c2 * T)
        c = -2.0 * c2
        c3 = (10.0 * h - 4.0 * b * T + 0.5 * c * T2) / T3
        c4 = (-15.0 * h + 7.0 * b * T - c * T2) / (T3 * T)
        c5 = (6.0 * h - 3.0 * b * T + 0.5 * c * T2) / (T3 * T2)
        for k in range(n):
            t = float(k) * dt
            d = d0 + t * (v0 + t * (c2 + t * (c3 + t * (c4 + t * c5))))
            dd = v0 + t * (2.0 * c2 + t * (3.0 * c3 + t * (4.0 * c4 + t * 5.0 * c5)))
            ddd = 2.0 * c2 + t * (6.0 * c3 + t * (12.0 * c4 + t * 20.0 * c5))
            dddd = 6.0 * c3 + t * (24.0 * c4 + t * 60.0 * c5)
            lat_tab[r, k] = wp.vec4(d, dd, ddd, dddd)
            acc = acc + wp.vec3(ddd * ddd, dddd * dddd, d * d)
            dabs = wp.max(dabs, wp.abs(d))
    lat_sum[r] = acc
    wp.atomic_max(lat_dmax, p, dabs)


@wp.kernel
def longitudinal_profiles(
    src: wp.array2d(dtype=float),  # (P*R, 3) rows [*, s_d_f, T] (column 0 unused)
    rows_per_problem: int,
    ego: wp.array2d(dtype=float),  # (P, 6)
    v_target: wp.array(dtype=float),  # (P,) [m/s]
    path: wp.array2d(dtype=float),  # (sum M_p, 6) [x, y, theta, kappa, dkappa, 0]
    path_off: wp.array(dtype=int),  # (P,) first row of problem p's table
    path_len: wp.array(dtype=int),  # (P,) rows of problem p's table (>= 2)
    path_s0: wp.array(dtype=float),  # (P,) [m] arc length of the first row
    path_ds: wp.array(dtype=float),  # (P,) [m] table spacing
    dt: float,
    k_max: int,
    a_max: float,
    v_reverse: float,  # [m/s] s_d below -v_reverse is rejected (SPEED)
    lat_dmax: wp.array(dtype=float),  # (P,) bound on |d| of every lateral profile
    t0: wp.array(dtype=int),  # (P,) absolute scenario step of the plan start
    obs_pose: wp.array2d(dtype=wp.vec4),  # (P*S, M) [x, y, cos h, sin h]
    obs_valid: wp.array2d(dtype=int),  # (P*S, M)
    obs_geom: wp.array2d(dtype=wp.vec4),  # (P, M) [disc r, first offset, spacing, bounding r]
    obs_steps: int,
    n_obs: wp.array(dtype=int),  # (P,)
    ego_bound: float,  # [m] ego bounding radius
    list_cap: int,  # L, shortlist capacity per point
    lon_a: wp.array2d(dtype=wp.vec4),  # out (P*R, K_max) (s, s_d, s_dd, s_ddd)
    lon_b: wp.array2d(dtype=wp.vec4),  # out (x_r, y_r, cos th_r, sin th_r)
    lon_c: wp.array2d(dtype=wp.vec4),  # out (th_r, kappa_r, dkappa_r, 0)
    lon_sum: wp.array(dtype=wp.vec3),  # out (P*R,) (sum (v_t - s_d)^2, sum s_dd^2, sum s_ddd^2)
    lon_flag: wp.array(dtype=int),  # out (P*R,) rejection bits
    lon_list: wp.array2d(dtype=int),  # out (P*R, K_max*L) obstacle shortlist per point
    lon_cnt: wp.array2d(dtype=int),  # out (P*R, K_max) shortlist length, -1 = use all obstacles
):
    r = wp.tid()
    p = r // rows_per_problem
    v1 = src[r, 1]
    T = src[r, 2]
    n = n_points(T, dt, k_max)
    flag = int(0)
    if n == 0 or not wp.isfinite(v1):
        n = 0
        flag = INVALID
    s0 = ego[p, 0]
    sv0 = ego[p, 1]
    sa0 = ego[p, 2]
    vt = v_target[p]
    off = path_off[p]
    m = path_len[p]
    ps0 = path_s0[p]
    ds = path_ds[p]
    D = lat_dmax[p] + 1.0e-3
    tstart = t0[p]
    m_obs = n_obs[p]
    c2 = 0.5 * sa0
    acc = wp.vec3(0.0, 0.0, 0.0)
    if n > 0:
        A = v1 - sv0 - sa0 * T
        B = -sa0
        c3 = A / (T * T) - B / (3.0 * T)
        c4 = B / (4.0 * T * T) - A / (2.0 * T * T * T)
        for k in range(n):
            t = float(k) * dt
            s = s0 + t * (sv0 + t * (c2 + t * (c3 + t * c4)))
            sv = sv0 + t * (2.0 * c2 + t * (3.0 * c3 + t * 4.0 * c4))
            sa = 2.0 * c2 + t * (6.0 * c3 + t * 12.0 * c4)
            sj = 6.0 * c3 + t * 24.0 * c4
            if wp.abs(sa) > a_max:
                flag = flag | ACCEL
            if sv < -v_reverse:
                flag = flag | SPEED
            u = (s - ps0) / ds
            if u < 0.0 or u > float(m - 1):
                flag = flag | OFFPATH
            u = wp.clamp(u, 0.0, float(m - 1))
            i = wp.min(int(u), m - 2)
            f = u - float(i)
            g = 1.0 - f
            j = off + i
            xr = g * path[j, 0] + f * path[j + 1, 0]
            yr = g * path[j, 1] + f * path[j + 1, 1]
            th = g * path[j, 2] + f * path[j + 1, 2]
            kr = g * path[j, 3] + f * path[j + 1, 3]
            dkr = g * path[j, 4] + f * path[j + 1, 4]
            lon_a[r, k] = wp.vec4(s, sv, sa, sj)
            lon_b[r, k] = wp.vec4(xr, yr, wp.cos(th), wp.sin(th))
            lon_c[r, k] = wp.vec4(th, kr, dkr, 0.0)
            # Obstacle shortlist for this point.  Every ego position at this step is
            # P = R + d n with |d| <= D, so |P - O| lies in [|R - O| - D, |R - O| + D].
            # Keep the obstacles that can be the nearest (|R - O| - D <= min(|R - O'| + D))
            # and those within collision reach (|R - O| <= D + ego_bound + obstacle bound).
            cnt = int(0)
            step = tstart + k
            if step < obs_steps and m_obs > 0:
                row = p * obs_steps + step
                upper = float(1.0e30)
                for j in range(m_obs):
                    if obs_valid[row, j] != 0:
                        op = obs_pose[row, j]
                        upper = wp.min(upper, wp.length(wp.vec2(op[0] - xr, op[1] - yr)) + D)
                for j in range(m_obs):
                    if obs_valid[row, j] != 0:
                        op = obs_pose[row, j]
                        dist = wp.length(wp.vec2(op[0] - xr, op[1] - yr))
                        if dist - D <= upper or dist <= D + ego_bound + obs_geom[p, j][3]:
                            if cnt >= 0 and cnt < list_cap:
                                lon_list[r, k * list_cap + cnt] = j
                                cnt = cnt + 1
                            else:
                                cnt = -1
            lon_cnt[r, k] = cnt
            e = vt - sv
            acc = acc + wp.vec3(e * e, sa * sa, sj * sj)
    lon_sum[r] = acc
    lon_flag[r] = flag


@wp.kernel
def combine_candidates(
    cand: wp.array2d(dtype=float),  # (P*N, 3) [d_f, s_d_f, T]
    n_per_problem: int,
    identity: int,  # 1: lateral/longitudinal row = candidate index
    lat_idx: wp.array(dtype=int),  # (N,) lateral profile of candidate i (grids)
    lon_idx: wp.array(dtype=int),  # (N,) longitudinal profile of candidate i (grids)
    n_lat: int,  # lateral rows per problem
    n_lon: int,  # longitudinal rows per problem
    lat_tab: wp.array2d(dtype=wp.vec4),
    lat_sum: wp.array(dtype=wp.vec3),
    lon_a: wp.array2d(dtype=wp.vec4),
    lon_b: wp.array2d(dtype=wp.vec4),
    lon_c: wp.array2d(dtype=wp.vec4),
    lon_sum: wp.array(dtype=wp.vec3),
    lon_flag: wp.array(dtype=int),
    lon_list: wp.array2d(dtype=int),
    lon_cnt: wp.array2d(dtype=int),
    list_cap: int,
    t0: wp.array(dtype=int),  # (P,) absolute scenario step of the plan start
    obs_pose: wp.array2d(dtype=wp.vec4),  # (P*S, M) [x, y, cos h, sin h] at absolute step
    obs_valid: wp.array2d(dtype=int),  # (P*S, M) 1 if present
    obs_geom: wp.array2d(dtype=wp.vec4),  # (P, M) [disc radius, first disc offset, disc spacing, bounding radius]
    obs_steps: int,  # S
    n_obs: wp.array(dtype=int),  # (P,) obstacles in use for problem p (<= M)
    ego_r: float,  # ego disc radius
    ego_o0: float,  # ego first disc offset
    ego_do: float,  # ego disc spacing
    n_ego_discs: int,
    ego_bound: float,  # ego bounding radius
    dt: float,
    k_max: int,
    v_max: float,
    kappa_max: float,
    check_kappa: int,
    min_sd: float,
    w_v: float,
    w_a: float,
    w_j: float,
    w_d: float,
    w_dist: float,
    w_t: float,
    w_lc: float,
    want_traj: int,
    cost: wp.array(dtype=float),  # out (P*N,) total cost, +inf if infeasible
    reasons: wp.array(dtype=int),  # out (P*N,) rejection bits
    terms: wp.array2d(dtype=float),  # out (6, P*N) per-term cost
    npts: wp.array(dtype=int),  # out (P*N,) points per candidate
    traj: wp.array3d(dtype=float),  # out (P*N or 1, K_max, 15) if want_traj
    tid_offset: int,  # first candidate of this launch (CPU launches split across threads)
):
    tid = wp.tid() + tid_offset
    p = tid // n_per_problem
    i = tid - p * n_per_problem
    li = i
    lo = i
    if identity == 0:
        li = lat_idx[i]
        lo = lon_idx[i]
    lr = p * n_lat + li
    orow = p * n_lon + lo
    T = cand[tid, 2]
    n = n_points(T, dt, k_max)
    flag = lon_flag[orow]
    if n == 0 or not (wp.isfinite(cand[tid, 0]) and wp.isfinite(cand[tid, 1])):
        n = 0
        flag = flag | INVALID
    tstart = t0[p]
    m_obs = n_obs[p]
    obs_acc = float(0.0)
    for k in range(n):
        la = lat_tab[lr, k]
        a = lon_a[orow, k]
        b = lon_b[orow, k]
        c = lon_c[orow, k]
        d = la[0]
        dd = la[1]
        ddd = la[2]
        sd = a[1]
        sdd = a[2]
        kr = c[1]
        dkr = c[2]
        x = b[0] - d * b[3]
        y = b[1] + d * b[2]
        q = 1.0 - kr * d
        if q <= 1.0e-3:
            flag = flag | OFFPATH
            q = 1.0e-3
        dp = float(0.0)
        dpp = float(0.0)
        if wp.abs(sd) > min_sd:
            dp = dd / sd
            dpp = (ddd - dp * sdd) / (sd * sd)
        # Heading offset dth = atan2(dp, q) without trigonometry.
        hyp = wp.sqrt(q * q + dp * dp)
        cdt = q / hyp
        sdt = dp / hyp
        tdt = dp / q
        kappa = ((dpp + (dkr * d + kr * dp) * tdt) * cdt * cdt / q + kr) * cdt / q
        v = wp.sqrt(q * q * sd * sd + dd * dd)
        if v > v_max:
            flag = flag | SPEED
        if check_kappa != 0 and wp.abs(kappa) > kappa_max:
            flag = flag | CURV
        # Ego heading direction = rotate (cos th_r, sin th_r) by dth.
        hx = b[2] * cdt - b[3] * sdt
        hy = b[3] * cdt + b[2] * sdt
        step = tstart + k
        cnt = lon_cnt[orow, k]
        if step < obs_steps and cnt != 0:
            row = p * obs_steps + step
            best = float(1.0e30)
            n_loop = cnt
            if cnt < 0:
                n_loop = m_obs
            for jj in range(n_loop):
                j = jj
                if cnt > 0:
                    j = lon_list[orow, k * list_cap + jj]
                if obs_valid[row, j] != 0:
                    op = obs_pose[row, j]
                    ex = op[0] - x
                    ey = op[1] - y
                    d2 = ex * ex + ey * ey
                    best = wp.min(best, d2)
                    g = obs_geom[p, j]
                    reach = ego_bound + g[3]
                    if d2 < reach * reach and (flag & COLLISION) == 0:
                        rr = (ego_r + g[0]) * (ego_r + g[0])
                        for ie in range(n_ego_discs):
                            oe = ego_o0 + float(ie) * ego_do
                            if disc_hits_cover(x + oe * hx, y + oe * hy, op, g, rr):
                                flag = flag | COLLISION
            if best < 1.0e29:
                obs_acc = obs_acc + wp.exp(-w_dist * wp.sqrt(best))
        if want_traj != 0:
            ac = sdd * q / cdt + sd * sd / cdt * (dp * (q * kappa / cdt - kr) - (dkr * d + kr * dp))
            tr = tid
            traj[tr, k, 0] = float(k) * dt
            traj[tr, k, 1] = x
            traj[tr, k, 2] = y
            traj[tr, k, 3] = c[0] + wp.atan2(dp, q)
            traj[tr, k, 4] = kappa
            traj[tr, k, 5] = v
            traj[tr, k, 6] = ac
            traj[tr, k, 7] = a[0]
            traj[tr, k, 8] = sd
            traj[tr, k, 9] = sdd
            traj[tr, k, 10] = d
            traj[tr, k, 11] = dd
            traj[tr, k, 12] = ddd
            traj[tr, k, 13] = a[3]
            traj[tr, k, 14] = la[3]
    ls = lat_sum[lr]
    os = lon_sum[orow]
    t_speed = w_v * os[0] * dt
    t_acc = w_a * (os[1] + ls[0]) * dt
    t_jerk = w_j * (os[2] + ls[1]) * dt
    t_obs = w_d * obs_acc * dt
    t_lat = w_lc * ls[2] * dt
    t_time = w_t * T
    if n == 0:
        t_speed = 0.0
        t_acc = 0.0
        t_jerk = 0.0
        t_obs = 0.0
        t_lat = 0.0
        t_time = 0.0
    terms[0, tid] = t_speed
    terms[1, tid] = t_acc
    terms[2, tid] = t_jerk
    terms[3, tid] = t_obs
    terms[4, tid] = t_lat
    terms[5, tid] = t_time
    total = t_speed + t_acc + t_jerk + t_obs + t_lat + t_time
    if flag != 0 or not wp.isfinite(total):
        total = wp.inf
    cost[tid] = total
    reasons[tid] = flag
    npts[tid] = n


@wp.kernel
def reset_best(n_per_problem: int, best_cost: wp.array(dtype=float), best_idx: wp.array(dtype=int)):
    p = wp.tid()
    best_cost[p] = wp.inf
    best_idx[p] = n_per_problem


@wp.kernel
def min_cost(cost: wp.array(dtype=float), n_per_problem: int, best_cost: wp.array(dtype=float)):
    tid = wp.tid()
    c = cost[tid]
    if c < wp.inf:
        wp.atomic_min(best_cost, tid // n_per_problem, c)


@wp.kernel
def argmin_cost(cost: wp.array(dtype=float), n_per_problem: int, best_cost: wp.array(dtype=float),
                best_idx: wp.array(dtype=int)):
    tid = wp.tid()
    p = tid // n_per_problem
    c = cost[tid]
    if c < wp.inf and c == best_cost[p]:
        wp.atomic_min(best_idx, p, tid - p * n_per_problem)


# ---------------------------------------------------------------------------------------------
# Host launchers: each owns its kernel's dim and device and names the outputs it writes.
#
# Packing ~50 kernel arguments costs ~1 ms of Python per wp.launch on a small CPU, more than
# the kernels themselves for small N.  ``LaunchCache`` records each launch once
# (``record_cmd=True``) and afterwards re-packs only the arguments that changed.

class LaunchCache:
    """Recorded launches keyed by (kernel, slot); only changed arguments are re-packed."""

    def __init__(self):
        self._cmds: dict = {}

    def launch(self, kernel, dim: int, args: list, device, slot=0) -> None:
        self.prepare(kernel, dim, args, device, slot).launch()

    def prepare(self, kernel, dim: int, args: list, device, slot=0):
        """The recorded launch for (kernel, slot) with these arguments, not yet run."""
        key = (kernel.key, slot)
        hit = self._cmds.get(key)
        if hit is None:
            cmd = wp.launch(kernel, dim=dim, inputs=args, device=device, record_cmd=True)
            self._cmds[key] = [cmd, list(args), dim]
            return cmd
        cmd, old, odim = hit
        for i, (new, prev) in enumerate(zip(args, old)):
            if new is prev:
                continue
            if isinstance(new, wp.array) or isinstance(prev, wp.array) or new != prev:
                cmd.set_param_at_index(i, new)
                old[i] = new
        if dim != odim:
            cmd.set_dim(dim)
            hit[2] = dim
        return cmd


def _launch(kernel, dim, args, device, cache: LaunchCache | None, slot=0) -> None:
    if cache is None:
        wp.launch(kernel, dim=dim, inputs=args, device=device)
    else:
        cache.launch(kernel, dim, args, device, slot)


def launch_lateral_profiles(n_rows, src, rows_per_problem, ego, dt, k_max, *, lat_tab, lat_sum, lat_dmax, device,
                            cache=None):
    """Writes lat_tab (P*R, K_max), lat_sum (P*R,) and lat_dmax (P,) for the first n_rows rows of src."""
    lat_dmax.zero_()
    _launch(lateral_profiles, n_rows, [src, rows_per_problem, ego, dt, k_max, lat_tab, lat_sum, lat_dmax], device,
            cache)


def launch_longitudinal_profiles(n_rows, inputs, *, lon_a, lon_b, lon_c, lon_sum, lon_flag, lon_list, lon_cnt,
                                 device, cache=None):
    """Writes lon_a/lon_b/lon_c (P*R, K_max), lon_sum, lon_flag (P*R,), and the obstacle
    shortlists lon_list (P*R, K_max*L) / lon_cnt (P*R, K_max) for the first n_rows rows.

    ``inputs`` is the ordered argument list of ``longitudinal_profiles`` up to ``list_cap``."""
    _launch(longitudinal_profiles, n_rows, list(inputs) + [lon_a, lon_b, lon_c, lon_sum, lon_flag, lon_list, lon_cnt],
            device, cache)


def launch_combine_candidates(n_total, inputs, *, cost, reasons, terms, npts, traj, device, pool=None, chunks=1,
                              cache=None):
    """Writes cost, reasons, terms (6, n_total), npts and (if requested) traj for n_total candidates.

    ``inputs`` is the ordered argument list of ``combine_candidates`` up to ``want_traj``.
    On the CPU, ``pool`` (a ThreadPoolExecutor) and ``chunks`` > 1 split the launch into
    contiguous candidate ranges run on several threads (Warp releases the GIL in CPU kernels)."""
    outputs = [cost, reasons, terms, npts, traj]
    if pool is None or chunks <= 1 or not device.is_cpu:
        _launch(combine_candidates, n_total, list(inputs) + outputs + [0], device, cache)
        return
    bounds = [n_total * c // chunks for c in range(chunks + 1)]
    cache = cache if cache is not None else LaunchCache()
    # Pack every chunk's launch in this thread; only the native kernel calls run concurrently.
    cmds = [cache.prepare(combine_candidates, b - a, list(inputs) + outputs + [a], device, ("chunk", c))
            for c, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])) if b > a]
    futs = [pool.submit(cmd.launch) for cmd in cmds]
    for f in futs:
        f.result()


def launch_best(n_total, cost, n_per_problem, n_problems, *, best_cost, best_idx, device, cache=None):
    """Writes best_cost (P,) and best_idx (P,): argmin over the first n_total entries of cost
    (feasible candidates only; best_idx = N if none)."""
    _launch(reset_best, n_problems, [n_per_problem, best_cost, best_idx], device, cache)
    _launch(min_cost, n_total, [cost, n_per_problem, best_cost], device, cache)
    _launch(argmin_cost, n_total, [cost, n_per_problem, best_cost, best_idx], device, cache)
