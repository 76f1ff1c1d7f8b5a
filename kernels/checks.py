"""Checks and collision: the sub-steps (``@wp.func``) that flag a trajectory point's limits (speed,
acceleration, curvature, off-path), the road corridor of the ego footprint, and the disc-cover
collision test against the obstacles (with the per-point shortlists).  Functions only.
"""
from __future__ import annotations

import warp as wp

from .structs import (
    ACCEL, COLLISION, CURV, DK_LANES, EgoDiscs, Limits, NO_OBSTACLE, OFFPATH, OFFROAD, Obstacles, SPEED,
    Tables)
from .rollout import frenet_offset

wp.set_module_options({"enable_backward": False})  # forward only: no adjoint code to compile

@wp.func
def lon_point_flags(a: wp.vec4, u: float, m: int, lim: Limits, s_max: float) -> int:
    """Longitudinal rejection bits of one point: |s_dd|, reversing, off the path's range, and (with
    the road check) the footprint's front past the problem's ``s_max`` (OFFROAD: the end of the
    mapped road while a goal is still to come)."""
    flag = int(0)
    if wp.abs(a[2]) > lim.a_max:
        flag = flag | ACCEL
    if a[1] < -lim.v_reverse:
        flag = flag | SPEED
    if u < 0.0 or u > float(m - 1):
        flag = flag | OFFPATH
    if lim.check_road != 0 and a[0] + lim.half_length > s_max + lim.road_tol:
        flag = flag | OFFROAD
    return flag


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
