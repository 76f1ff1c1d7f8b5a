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

This module holds the evaluator's kernels (the passes) and their host launchers, and is compiled as
one Warp module.  Their sub-steps live by stage: ``kernels.structs`` (the parameter groups and
constants), ``kernels.rollout`` (roll-out and transform), ``kernels.checks`` (checks and collision),
``kernels.cost`` (Eq. 7's terms), ``kernels.select`` (argmin and readback); ``kernels.launch`` holds
the launch plumbing.  The names of those modules are also reachable from here.
"""
from __future__ import annotations

import warp as wp

from .structs import (  # noqa: F401
    ACCEL, COLLISION, CURV, DK_LANES, EgoDiscs, FEAS_LANES, INVALID, Layout, Limits, NO_OBSTACLE, N_BEST,
    N_TERMS, N_TRAJ, OFFPATH, OFFROAD, Obstacles, Outputs, Road, SPEED, Starts, Tables, Weights)
from .launch import (  # noqa: F401
    LaunchCache, _chunked, _launch, bounded_source, cpu_call_supported, set_launch_bounds)
from .rollout import (  # noqa: F401
    candidate_of, candidate_points, cartesian_motion, cartesian_pose, frenet_offset, frenet_slope, lat_row_of,
    lon_row_of, n_points, path_row, path_u, quartic, quartic_point, quintic, quintic_point, ref_b, ref_c,
    ref_d, traj_row)
from .checks import (  # noqa: F401
    disc_hits_cover, ego_hits_obstacle, footprint_extent, lateral_reach, lon_point_flags, obstacle_discs,
    obstacle_term, obstacles_at, obstacles_listed, obstacles_near, point_flags, point_shortlist, road_flags)
from .cost import (add_step_terms, write_terms)  # noqa: F401
from .select import (feasible_count, lowest_cost, note_cost)  # noqa: F401

wp.set_module_options({"enable_backward": False})  # forward only: no adjoint code to compile

assert DK_LANES % 8 == 0  # lateral_reach reads eight lanes per iteration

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
            flag = flag | lon_point_flags(a, u, m, lim, st.state[p, 8])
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
            flag = flag | lon_point_flags(a, u, m, lim, st.state[p, 8])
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
            tab.lon_kflag[k, ro] = lon_point_flags(a, u, road.rows[p], lim, st.state[p, 8])
            tab.lon_a[k, ro] = a
            tab.lon_b[k, ro] = ref_b(road, p, u)
            tab.lon_c[k, ro] = ref_c(road, p, u)
            tab.lon_d[k, ro] = ref_d(road, p, u)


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


# --- the input check ------------------------------------------------------------------------------

@wp.kernel
def candidate_stats(cand: wp.array2d(dtype=float), stats: wp.array(dtype=float)):
    """stats = [1 if every value of every row is finite (else 0), min T, max T] of the (rows, 3)
    candidates (stats reset to [1, +big, -big] before): the validation of a host array after its
    upload, on the device, instead of NumPy passes over it on the host."""
    r = wp.tid()
    d = cand[r, 0]
    v = cand[r, 1]
    T = cand[r, 2]
    if not (wp.isfinite(d) and wp.isfinite(v) and wp.isfinite(T)):
        wp.atomic_min(stats, 0, 0.0)
    else:
        wp.atomic_min(stats, 1, T)
        wp.atomic_max(stats, 2, T)


# ---------------------------------------------------------------------------------------------
# Host launchers: each owns its kernel's dim and device and names the outputs it writes
# (``kernels.launch`` records and replays the launches).

#: CUDA launch bounds (threads per block, blocks per SM) of the kernels whose registers limited how
#: many threads an SM holds: ``set_launch_bounds``.  Every launch of these uses <= 256 threads.
LAUNCH_BOUNDS = {"candidate_steps_bounded": (256, 4), "candidate_walk": (256, 4)}
for _name, _bounds in LAUNCH_BOUNDS.items():
    set_launch_bounds(globals()[_name], *_bounds)

#: threads per block of candidate_walk (Warp's default is 256).  256 x 19040 on an H100
#: (2026-12-22, results/2026-12-22_gpu_h100_latency/call4_*): 64: 9.70 ms, 128: 10.00, 256: 10.96, 512: 12.06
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
#: block, so that their few blocks spread over more SMs.  Measured (results/2026-12-23_gpu_latency/): at 64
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


def launch_candidate_stats(n_rows, cand, stats, *, device, cache=None):
    """Writes stats[0:3] (finite flag, min T, max T) of the first n_rows rows of cand; stats must be
    [1, +big, -big] before."""
    _launch(candidate_stats, n_rows, [cand, stats], device, cache)


def launch_argmin(n_total, n_per_problem, out, *, device, cache=None):
    """Writes out.best_idx (lowest index of the minimum cost; needs out.best_cost)."""
    _launch(argmin_cost, n_total, [n_per_problem, out], device, cache)


def launch_best_trajectory(n_problems, lay, st, road, lim, tab, out, steps, *, device, cache=None):
    """Writes out.best_traj (P, K, N_TRAJ) and out.best_info (P, N_BEST) from out.best_idx (steps:
    the pass was a steps-shape one, whose tables it reads)."""
    _launch(best_trajectory, n_problems * lim.k_max, [lay, st, road, lim, tab, out, int(steps)], device, cache)
