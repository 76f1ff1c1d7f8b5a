"""Float64 NumPy reference implementation of the candidate evaluator (the test oracle).

Written independently of the Warp kernels: polynomial coefficients come from solving the
boundary-value linear systems with ``numpy.linalg.solve``, the Frenet -> Cartesian transform
uses the trigonometric form of the exact formulas (Apollo's cartesian_frenet_conversion),
and collisions are tested disc by disc in plain loops.  It is slow and meant for tests.
"""
from __future__ import annotations

import numpy as np

from .containers import (CORRIDOR_NONE, REJECT_ACCEL, REJECT_COLLISION, REJECT_CURVATURE, REJECT_INVALID,
                         REJECT_OFF_PATH, REJECT_OFF_ROAD, REJECT_SPEED, TRAJ, TRAJ_FIELDS, PlanningProblem)
from .cost import cost_terms
from .params import CostTerm, EvalConfig, disc_cover, n_steps
from .refpath import interpolate


def quintic_coefficients(d0, v0, a0, d1, T):
    """c0..c5 of d(t) with d(0)=d0, d'(0)=v0, d''(0)=a0, d(T)=d1, d'(T)=0, d''(T)=0."""
    A = np.array([[1, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 0], [0, 0, 2, 0, 0, 0],
                  [1, T, T ** 2, T ** 3, T ** 4, T ** 5], [0, 1, 2 * T, 3 * T ** 2, 4 * T ** 3, 5 * T ** 4],
                  [0, 0, 2, 6 * T, 12 * T ** 2, 20 * T ** 3]], dtype=np.float64)
    return np.linalg.solve(A, np.array([d0, v0, a0, d1, 0.0, 0.0]))


def quartic_coefficients(s0, v0, a0, v1, T):
    """c0..c4 of s(t) with s(0)=s0, s'(0)=v0, s''(0)=a0, s'(T)=v1, s''(T)=0."""
    A = np.array([[1, 0, 0, 0, 0], [0, 1, 0, 0, 0], [0, 0, 2, 0, 0],
                  [0, 1, 2 * T, 3 * T ** 2, 4 * T ** 3], [0, 0, 2, 6 * T, 12 * T ** 2]], dtype=np.float64)
    return np.linalg.solve(A, np.array([s0, v0, a0, v1, 0.0]))


def _poly_derivs(c, t, nder):
    p = np.polynomial.polynomial
    out = [p.polyval(t, c)]
    cc = c
    for _ in range(nder):
        cc = p.polyder(cc)
        out.append(p.polyval(t, cc))
    return out


def covers_overlap(c1, h1: float, cover1, c2, h2: float, cover2) -> bool:
    """True if any disc of footprint 1 overlaps (strictly) any disc of footprint 2.

    c: (2,) [m] footprint centre, h: [rad] heading, cover: (radius, offsets) from
    ``warp_sp.core.params.disc_cover``; disc centres lie at c + offset (cos h, sin h)."""
    r1, o1 = cover1
    r2, o2 = cover2
    o1 = np.asarray(o1, np.float64)
    o2 = np.asarray(o2, np.float64)
    p1 = np.stack([c1[0] + o1 * np.cos(h1), c1[1] + o1 * np.sin(h1)], -1)
    p2 = np.stack([c2[0] + o2 * np.cos(h2), c2[1] + o2 * np.sin(h2)], -1)
    gap = np.linalg.norm(p1[:, None, :] - p2[None, :, :], axis=-1)
    return bool(np.any(gap < r1 + r2))


def _point_rectangle_distance(px, py, cx, cy):
    """(K,) distance from points (px, py) to the convex quadrilaterals with corners (cx, cy)
    (K, 4), 0 inside: the smallest point-segment distance over the 4 edges."""
    best = np.full(len(px), np.inf)
    inside = np.ones(len(px), bool)
    for i in range(4):
        ax, ay = cx[:, i], cy[:, i]
        ex, ey = cx[:, (i + 1) % 4] - ax, cy[:, (i + 1) % 4] - ay
        wx, wy = px - ax, py - ay
        f = np.clip((wx * ex + wy * ey) / (ex * ex + ey * ey), 0.0, 1.0)
        best = np.minimum(best, np.hypot(wx - f * ex, wy - f * ey))
        inside &= ex * wy - ey * wx >= 0  # corners are counter-clockwise
    return np.where(inside, 0.0, best)


def footprint_lateral_extent(x, y, theta, xr, yr, thr, kr, length: float, width: float):
    """(highest, lowest) (K,) lateral offset over the ego rectangles (centre (x, y), heading
    theta, length x width) about reference points (xr, yr, heading thr, curvature kr), measured
    on each point's osculating circle: d(P) = 1/kr - sign(kr) |P - C| with C = R + n / kr (the
    projection (P - R) . n where |kr| < 1e-9).  The extremes over a rectangle are a corner (the
    farthest point from C) and the rectangle's point nearest to C."""
    x, y, theta, xr, yr, thr, kr = (np.asarray(a, np.float64).reshape(-1) for a in (x, y, theta, xr, yr, thr, kr))
    ct, st = np.cos(theta), np.sin(theta)
    sx = np.array([1, -1, -1, 1]) * 0.5 * length  # counter-clockwise from the front left
    sy = np.array([1, 1, -1, -1]) * 0.5 * width
    cx = x[:, None] + sx * ct[:, None] - sy * st[:, None]  # (K, 4) corners
    cy = y[:, None] + sx * st[:, None] + sy * ct[:, None]
    nx, ny = -np.sin(thr), np.cos(thr)
    proj = (cx - xr[:, None]) * nx[:, None] + (cy - yr[:, None]) * ny[:, None]
    hi, lo = proj.max(1), proj.min(1)
    curved = np.abs(kr) >= 1e-9
    if curved.any():
        k = kr[curved]
        Cx, Cy = xr[curved] + nx[curved] / k, yr[curved] + ny[curved] / k
        far = np.hypot(cx[curved] - Cx[:, None], cy[curved] - Cy[:, None]).max(1)
        near = _point_rectangle_distance(Cx, Cy, cx[curved], cy[curved])
        left = k > 0  # C to the left: d = 1/k - |P - C|, else d = 1/k + |P - C|
        hi[curved] = np.where(left, 1 / k - near, 1 / k + far)
        lo[curved] = np.where(left, 1 / k - far, 1 / k + near)
    return hi, lo


def eroded_corridor(path, window: float):
    """(d_left, d_right) (M,) of the path with each sample's bound replaced by the tightest one
    within ceil(window / ds) samples (plain loop; infinite bounds clipped to ±CORRIDOR_NONE)."""
    n = int(np.ceil(window / path.ds - 1e-9))
    M = len(path.s)
    left, right = np.empty(M), np.empty(M)
    for i in range(M):
        lo, hi = max(i - n, 0), min(i + n + 1, M)
        left[i] = path.d_left[lo:hi].min()
        right[i] = path.d_right[lo:hi].max()
    return np.clip(left, -CORRIDOR_NONE, CORRIDOR_NONE), np.clip(right, -CORRIDOR_NONE, CORRIDOR_NONE)


def evaluate_reference(problem: PlanningProblem, candidates, config: EvalConfig = EvalConfig(),
                       v_reverse: float = 0.1) -> dict:
    """Evaluate (N, 3) candidates for one problem in float64.

    Returns dict(cost (N,), reasons (N,), terms (len(CostTerm), N) by ``warp_sp.core.cost.cost_terms``,
    n_steps (N,), traj list of (K, F), best)."""
    cand = np.asarray(candidates, dtype=np.float64).reshape(-1, 3)
    e = problem.ego.as_array()
    path = problem.path
    obs = problem.obstacles
    veh = config.vehicle
    w = config.weights
    dt = config.dt
    er, eoff = veh.cover()
    geoms = [disc_cover(float(l), float(wd)) for l, wd in zip(obs.length, obs.width)]
    N = len(cand)
    cost = np.full(N, np.inf)
    reasons = np.zeros(N, np.int64)
    terms = np.zeros((len(CostTerm), N))
    npts = np.zeros(N, np.int64)
    trajs = []
    s_lo, s_hi = path.s[0], path.s[-1]
    if config.check_road and path.has_corridor:
        corridor_l, corridor_r = eroded_corridor(path, config.road_window)
    for i, (d1, v1, T) in enumerate(cand):
        if not (np.isfinite(cand[i]).all() and 0 < T <= config.max_horizon + 1e-6):
            reasons[i] = REJECT_INVALID
            trajs.append(np.zeros((0, len(TRAJ_FIELDS))))
            continue
        K = n_steps(T, dt)
        t = np.arange(K) * dt
        cd = quintic_coefficients(e[3], e[4], e[5], d1, T)
        cs = quartic_coefficients(e[0], e[1], e[2], v1, T)
        d, dd, ddd, dddd = _poly_derivs(cd, t, 3)
        s, sd, sdd, sddd = _poly_derivs(cs, t, 3)
        flag = 0
        if np.any(np.abs(sdd) > veh.a_max):
            flag |= REJECT_ACCEL
        if np.any(sd < -v_reverse):
            flag |= REJECT_SPEED
        if np.any(s < s_lo) or np.any(s > s_hi):
            flag |= REJECT_OFF_PATH
        r = interpolate(path, s)
        thr, kr, dkr = r["theta"], r["kappa"], r["dkappa"]
        q = 1.0 - kr * d
        if np.any(q <= 1e-3):
            flag |= REJECT_OFF_PATH
            q = np.maximum(q, 1e-3)
        x = r["x"] - d * np.sin(thr)
        y = r["y"] + d * np.cos(thr)
        moving = np.abs(sd) > config.min_speed_for_dprime
        dp = np.where(moving, dd / np.where(moving, sd, 1.0), 0.0)
        dpp = np.where(moving, (ddd - dp * sdd) / np.where(moving, sd, 1.0) ** 2, 0.0)
        dth = np.arctan2(dp, q)
        theta = thr + dth
        kappa = ((dpp + (dkr * d + kr * dp) * np.tan(dth)) * np.cos(dth) ** 2 / q + kr) * np.cos(dth) / q
        v = np.sqrt((q * sd) ** 2 + dd ** 2)
        a = sdd * q / np.cos(dth) + sd ** 2 / np.cos(dth) * (dp * (q * kappa / np.cos(dth) - kr)
                                                             - (dkr * d + kr * dp))
        if np.any(v > veh.v_max):
            flag |= REJECT_SPEED
        if config.check_curvature and np.any(np.abs(kappa) > veh.kappa_max):
            flag |= REJECT_CURVATURE
        if config.check_road and path.has_corridor:
            hi, lo = footprint_lateral_extent(x, y, theta, r["x"], r["y"], thr, kr, veh.length, veh.width)
            left = np.interp(s, path.s, corridor_l)
            right = np.interp(s, path.s, corridor_r)
            tol = config.road_tolerance
            if np.any(hi > left + tol) or np.any(lo < right - tol):
                flag |= REJECT_OFF_ROAD
        if config.check_road and np.any(s + 0.5 * veh.length > problem.s_max + config.road_tolerance):
            flag |= REJECT_OFF_ROAD  # the footprint's front past the problem's s_max
        min_dist = np.full(K, np.inf)
        for k in range(K):
            step = problem.t0 + k
            if step >= obs.n_steps:
                continue
            present = np.nonzero(obs.valid[step])[0]
            if len(present) == 0:
                continue
            min_dist[k] = np.hypot(obs.center[step, present, 0] - x[k], obs.center[step, present, 1] - y[k]).min()
            for j in present:
                if covers_overlap((x[k], y[k]), theta[k], (er, eoff), obs.center[step, j], obs.heading[step, j],
                                  geoms[j]):
                    flag |= REJECT_COLLISION
        terms[:, i] = cost_terms(sd, sdd, d, ddd, sddd, dddd, min_dist, problem.v_target, w, dt, horizon=T,
                                 end_speed=v1)
        reasons[i] = flag
        npts[i] = K
        if flag == 0:
            cost[i] = terms[:, i].sum()
        tr = np.zeros((K, len(TRAJ_FIELDS)))
        for name, val in (("t", t), ("x", x), ("y", y), ("theta", theta), ("kappa", kappa), ("v", v), ("a", a),
                          ("s", s), ("s_d", sd), ("s_dd", sdd), ("d", d), ("d_d", dd), ("d_dd", ddd),
                          ("s_ddd", sddd), ("d_ddd", dddd)):
            tr[:, TRAJ[name]] = val
        trajs.append(tr)
    best = int(np.argmin(cost)) if np.isfinite(cost).any() else -1
    return {"cost": cost, "reasons": reasons, "terms": terms, "n_steps": npts, "traj": trajs, "best": best}
