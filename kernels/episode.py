"""The closed loop's exact checks of executed poses, in float64, for P scenario slots in one launch.

What ``warp_sp.sim.closed_loop.Episode`` asks of a cached scene after every executed 0.1 s step:
the exact rectangle collision test, the smallest rectangle and centre distances to the obstacles,
the constant-velocity time to collision, the footprint's road test (the lanelet area, 0.3 m
tolerance) and CommonRoad's goal test (position, orientation, speed, time window).  Each is a
``@wp.func`` that computes what the NumPy functions of ``warp_sp.scenes.geometry`` and
``warp_sp.scenes.goal`` compute, operation for operation in float64; those NumPy functions are the
reference the tests hold these kernels against (``tests/test_episode_checks.py``).

The scenes' tables (``EpisodeTables``) are concatenated over the slots; per slot, ``slot_i`` holds
where its rows start and how many there are (the ``SLOT_*`` columns) and ``slot_f`` its scalars
(the ``SLOTF_*`` columns).  ``warp_sp.sim.step_checks`` packs them and launches the kernels; the same
kernels run on the CPU (the per-scenario loop, one slot) and on CUDA (the lockstep loop, P slots).

The API is the one Warp 1.5 and the newest Warp share (no tiles, no 64-bit atomics).
"""
from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})

f64 = wp.float64

# columns of EpisodeTables.slot_i (int per slot)
SLOT_OB_FIRST = wp.constant(0)  # first row of the slot's (step, obstacle) table
SLOT_OB_M = wp.constant(1)  # obstacles (columns)
SLOT_OB_STEPS = wp.constant(2)  # steps (rows per obstacle column)
SLOT_DIM_FIRST = wp.constant(3)  # first row of the slot's obstacle sizes
SLOT_POLY_FIRST = wp.constant(4)  # first lanelet polygon
SLOT_POLY_N = wp.constant(5)
SLOT_GOAL_FIRST = wp.constant(6)  # first goal state row
SLOT_GOAL_N = wp.constant(7)
SLOT_RING_FIRST = wp.constant(8)  # first goal ring
SLOT_RING_N = wp.constant(9)
SLOT_CIRC_FIRST = wp.constant(10)  # first goal circle
SLOT_CIRC_N = wp.constant(11)
N_SLOT_I = 12
# columns of EpisodeTables.slot_f (float64 per slot)
SLOTF_DT = wp.constant(0)  # [s] the planner's step
SLOTF_DT_RATIO = wp.constant(1)  # dt / dt_source: planner steps -> the file's time steps
SLOTF_EGO_L = wp.constant(2)  # [m] ego length
SLOTF_EGO_W = wp.constant(3)  # [m] ego width
N_SLOT_F = 4

# the checks' constants (warp_sp.scenes.geometry): OFFROAD_TOL_M, the footprint pieces, the TTC grid
OFFROAD_TOL = wp.constant(wp.float64(0.3))
MIN_PIECE = wp.constant(wp.float64(1.0e-3))
PIECE_SPACING = wp.constant(wp.float64(0.05))
TTC_HORIZON = wp.constant(wp.float64(5.0))
TTC_STEP = wp.constant(wp.float64(0.1))
TTC_MIN_SPEED = wp.constant(wp.float64(0.5))
TWO_PI = wp.constant(wp.float64(6.283185307179586))
PI = wp.constant(wp.float64(3.141592653589793))
BIG = wp.constant(wp.float64(1.0e300))  # "inf" of the outputs (the host maps it back to inf)

# bits of Checks.flags
HIT = wp.constant(1)  # the ego rectangle overlaps an obstacle
OFF_ROAD = wp.constant(2)  # the footprint leaves the lanelet area
GOAL = wp.constant(4)  # CommonRoad's goal test holds
GOAL_ERROR = wp.constant(8)  # a goal orientation interval wider than pi (CommonRoad asserts)
OVERFLOW = wp.constant(16)  # the road test needed more crossing slots than the scratch row has


@wp.struct
class EpisodeTables:
    """The scenes of P slots: obstacles, lanelet area and goal, concatenated (float64)."""

    slot_i: wp.array2d(dtype=int)  # (P, N_SLOT_I)
    slot_f: wp.array2d(dtype=wp.float64)  # (P, N_SLOT_F)
    ob_pose: wp.array(dtype=wp.vec3d)  # (sum S_p M_p,) [x, y, heading], row first + step * M + j
    ob_valid: wp.array(dtype=int)  # (sum S_p M_p,) 1: present
    ob_dim: wp.array(dtype=wp.vec2d)  # (sum M_p,) [length, width]
    poly_edge: wp.array(dtype=wp.vec2i)  # (polygons,) [first edge, edges]
    poly_box: wp.array(dtype=wp.vec4d)  # (polygons,) [x_lo, y_lo, x_hi, y_hi]
    edge_a: wp.array(dtype=wp.vec2d)  # (edges,) start point
    edge_b: wp.array(dtype=wp.vec2d)  # (edges,) end point
    edge_box: wp.array(dtype=wp.vec4d)  # (edges,) [x_lo, y_lo, x_hi, y_hi]
    goal_iv: wp.array2d(dtype=wp.float64)  # (goal states, 6) [t_lo, t_hi, v_lo, v_hi, o_lo, o_hi], NaN: none
    goal_has_pos: wp.array(dtype=int)  # (goal states,)
    ring_span: wp.array(dtype=wp.vec3i)  # (rings,) [first vertex, vertices (closing one dropped), goal row]
    ring_xy: wp.array(dtype=wp.vec2d)  # (ring vertices,)
    circle: wp.array(dtype=wp.vec4d)  # (circles,) [goal row, cx, cy, r]


# columns of check_poses' input rows (float64)
IN_X = wp.constant(0)
IN_Y = wp.constant(1)
IN_H = wp.constant(2)
IN_V = wp.constant(3)
IN_X0 = wp.constant(4)  # row 0 of the plan: its centre distance is taken at step - 1
IN_Y0 = wp.constant(5)
IN_STEP = wp.constant(6)  # absolute step of the pose
IN_ACTIVE = wp.constant(7)  # 0: skip the slot
N_IN = 8
# columns of check_poses' output rows (float64; the flags are small integers)
OUT_FLAGS = wp.constant(0)  # HIT | OFF_ROAD | GOAL | GOAL_ERROR | OVERFLOW
OUT_MIN_RECT = wp.constant(1)  # [m] smallest rectangle distance (BIG: no obstacle)
OUT_TTC = wp.constant(2)  # [s] time to collision (BIG: none)
OUT_CENTER = wp.constant(3)  # [m] row 0's smallest centre distance (BIG: none)
N_OUT = 4


# --- rectangles ---------------------------------------------------------------------------------

@wp.func
def corner(x: f64, y: f64, h: f64, length: f64, width: f64, k: int) -> wp.vec2d:
    """Corner k of a rectangle (``geometry.rect_corners``: front-left, front-right, rear-right, rear-left)."""
    c = wp.cos(h)
    s = wp.sin(h)
    fx = f64(0.5)
    fy = f64(0.5)
    if k >= 2:
        fx = f64(-0.5)
    if k == 1 or k == 2:
        fy = f64(-0.5)
    dx = fx * length
    dy = fy * width
    return wp.vec2d(x + c * dx - s * dy, y + s * dx + c * dy)


@wp.func
def rect_overlap(x: f64, y: f64, h: f64, L: f64, W: f64, ox: f64, oy: f64, oh: f64, oL: f64, oW: f64) -> bool:
    """Closed rectangles intersect: the separating-axis test of ``geometry.rect_overlap``."""
    c1 = wp.cos(h)
    s1 = wp.sin(h)
    c2 = wp.cos(oh)
    s2 = wp.sin(oh)
    dx = ox - x
    dy = oy - y
    half = f64(0.5)
    cc = wp.abs(c1 * c2 + s1 * s2)
    cs = wp.abs(c1 * s2 - s1 * c2)
    sep = wp.abs(dx * c1 + dy * s1) > half * L + half * (oL * cc + oW * cs)
    sep = sep or wp.abs(-dx * s1 + dy * c1) > half * W + half * (oL * cs + oW * cc)
    sep = sep or wp.abs(dx * c2 + dy * s2) > half * oL + half * (L * cc + W * cs)
    sep = sep or wp.abs(-dx * s2 + dy * c2) > half * oW + half * (L * cs + W * cc)
    return not sep


@wp.func
def hypot(a: f64, b: f64) -> f64:
    return wp.sqrt(a * a + b * b)


@wp.func
def point_segment_dist(p: wp.vec2d, a: wp.vec2d, b: wp.vec2d) -> f64:
    """``geometry._point_segment_dist``."""
    abx = b[0] - a[0]
    aby = b[1] - a[1]
    px = p[0] - a[0]
    py = p[1] - a[1]
    den = abx * abx + aby * aby
    if not (den > f64(0.0)):
        den = f64(1.0)
    t = wp.clamp((px * abx + py * aby) / den, f64(0.0), f64(1.0))
    return hypot(px - t * abx, py - t * aby)


@wp.func
def rect_distance(x: f64, y: f64, h: f64, L: f64, W: f64, ox: f64, oy: f64, oh: f64, oL: f64, oW: f64) -> f64:
    """``geometry.rect_distance`` of one pair: 0 where they intersect, else the smallest
    corner-to-edge distance either way."""
    if rect_overlap(x, y, h, L, W, ox, oy, oh, oL, oW):
        return f64(0.0)
    d = f64(BIG)
    for k in range(4):
        pa = corner(x, y, h, L, W, k)
        pb = corner(ox, oy, oh, oL, oW, k)
        for e in range(4):
            e1 = (e + 1) % 4
            d = wp.min(d, point_segment_dist(pb, corner(x, y, h, L, W, e), corner(x, y, h, L, W, e1)))
            d = wp.min(d, point_segment_dist(pa, corner(ox, oy, oh, oL, oW, e), corner(ox, oy, oh, oL, oW, e1)))
    return d


# --- obstacles ------------------------------------------------------------------------------------

@wp.func
def obstacle_checks(tab: EpisodeTables, p: int, x: f64, y: f64, h: f64, v: f64, step: int) -> wp.vec3d:
    """(hit 1/0, smallest rectangle distance, time to collision) of the ego at absolute ``step``:
    ``CachedScene.collides`` / ``min_obstacle_distance`` and ``geometry.time_to_collision``."""
    first = tab.slot_i[p, SLOT_OB_FIRST]
    M = tab.slot_i[p, SLOT_OB_M]
    S = tab.slot_i[p, SLOT_OB_STEPS]
    d0 = tab.slot_i[p, SLOT_DIM_FIRST]
    L = tab.slot_f[p, SLOTF_EGO_L]
    W = tab.slot_f[p, SLOTF_EGO_W]
    dt = tab.slot_f[p, SLOTF_DT]
    half = f64(0.5)
    r_ego = half * hypot(L, W)
    hit = f64(0.0)
    dmin = f64(BIG)
    ttc = f64(BIG)
    if step < 0 or step >= S or M == 0:
        return wp.vec3d(hit, dmin, ttc)
    row = first + step * M
    cd_min = f64(BIG)
    n = int(0)
    for j in range(M):
        if tab.ob_valid[row + j] != 0:
            n += 1
            q = tab.ob_pose[row + j]
            cd_min = wp.min(cd_min, hypot(q[0] - x, q[1] - y))
    if n == 0:
        return wp.vec3d(hit, dmin, ttc)
    for j in range(M):
        if tab.ob_valid[row + j] != 0:
            q = tab.ob_pose[row + j]
            dim = tab.ob_dim[d0 + j]
            r = half * hypot(dim[0], dim[1])
            reach = r + r_ego
            ex = q[0] - x
            ey = q[1] - y
            if ex * ex + ey * ey <= reach * reach * (f64(1.0) + f64(1.0e-9)) + f64(1.0e-9):
                if rect_overlap(x, y, h, L, W, q[0], q[1], q[2], dim[0], dim[1]):
                    hit = f64(1.0)
            cd = hypot(q[0] - x, q[1] - y)
            if cd - r - r_ego <= cd_min + f64(1.0e-9):
                dmin = wp.min(dmin, rect_distance(x, y, h, L, W, q[0], q[1], q[2], dim[0], dim[1]))
    # constant-velocity time to collision (the ego standing: none): per obstacle near enough to be
    # reached within the horizon, its first contact on the tau grid; the smallest of them
    if v < TTC_MIN_SPEED:
        return wp.vec3d(hit, dmin, ttc)
    evx = wp.cos(h) * v
    evy = wp.sin(h) * v
    n_tau = int(wp.round(TTC_HORIZON / TTC_STEP))
    for j in range(M):
        if tab.ob_valid[row + j] != 0:
            q = tab.ob_pose[row + j]
            dim = tab.ob_dim[d0 + j]
            vx = f64(0.0)
            vy = f64(0.0)
            if step + 1 < S:
                if tab.ob_valid[row + M + j] != 0:
                    q1 = tab.ob_pose[row + M + j]
                    vx = (q1[0] - q[0]) / dt
                    vy = (q1[1] - q[1]) / dt
            r = half * hypot(dim[0], dim[1]) + r_ego
            reach = hypot(vx - evx, vy - evy) * TTC_HORIZON + r
            if hypot(q[0] - x, q[1] - y) <= reach:
                for k in range(1, n_tau + 1):
                    tau = TTC_STEP * f64(k)
                    if tau < ttc:
                        if rect_overlap(x + evx * tau, y + evy * tau, h, L, W, q[0] + vx * tau, q[1] + vy * tau,
                                        q[2], dim[0], dim[1]):
                            ttc = tau
    return wp.vec3d(hit, dmin, ttc)


@wp.func
def center_distance(tab: EpisodeTables, p: int, x: f64, y: f64, step: int) -> f64:
    """``geometry.min_center_distance``: the smallest centre distance at ``step`` (BIG: none)."""
    M = tab.slot_i[p, SLOT_OB_M]
    S = tab.slot_i[p, SLOT_OB_STEPS]
    if step < 0 or step >= S:
        return BIG
    row = tab.slot_i[p, SLOT_OB_FIRST] + step * M
    d2 = f64(BIG)
    for j in range(M):
        if tab.ob_valid[row + j] != 0:
            q = tab.ob_pose[row + j]
            dx = q[0] - x
            dy = q[1] - y
            d2 = wp.min(d2, dx * dx + dy * dy)
    if d2 >= BIG:
        return BIG
    return wp.sqrt(d2)


# --- the lanelet area ----------------------------------------------------------------------------

@wp.func
def box_meets(b: wp.vec4d, lo: wp.vec2d, hi: wp.vec2d) -> bool:
    return b[0] <= hi[0] and b[2] >= lo[0] and b[1] <= hi[1] and b[3] >= lo[1]


@wp.func
def in_area(tab: EpisodeTables, p: int, lo: wp.vec2d, hi: wp.vec2d, q: wp.vec2d) -> bool:
    """``LaneletArea._inside`` of one point: inside (even-odd) some polygon near the footprint."""
    p0 = tab.slot_i[p, SLOT_POLY_FIRST]
    for k in range(tab.slot_i[p, SLOT_POLY_N]):
        if box_meets(tab.poly_box[p0 + k], lo, hi):
            span = tab.poly_edge[p0 + k]
            n = int(0)
            for e in range(span[0], span[0] + span[1]):
                a = tab.edge_a[e]
                b = tab.edge_b[e]
                if (a[1] > q[1]) != (b[1] > q[1]):
                    xint = a[0] + (q[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1])
                    if q[0] < xint:
                        n += 1
            if n % 2 == 1:
                return True
    return False


@wp.func
def area_distance(tab: EpisodeTables, p: int, lo: wp.vec2d, hi: wp.vec2d, q: wp.vec2d) -> f64:
    """The distance of a point to the edges of the polygons near the footprint."""
    p0 = tab.slot_i[p, SLOT_POLY_FIRST]
    d = f64(BIG)
    for k in range(tab.slot_i[p, SLOT_POLY_N]):
        if box_meets(tab.poly_box[p0 + k], lo, hi):
            span = tab.poly_edge[p0 + k]
            for e in range(span[0], span[0] + span[1]):
                d = wp.min(d, point_segment_dist(q, tab.edge_a[e], tab.edge_b[e]))
    return d


@wp.func
def crossing(p0: wp.vec2d, p1: wp.vec2d, a: wp.vec2d, b: wp.vec2d) -> f64:
    """``geometry._segment_params`` of one segment: t in (0, 1) where p0->p1 crosses a-b, else -1."""
    rx = p1[0] - p0[0]
    ry = p1[1] - p0[1]
    sx = b[0] - a[0]
    sy = b[1] - a[1]
    den = rx * sy - ry * sx
    if not (wp.abs(den) > f64(1.0e-15)):
        return f64(-1.0)
    qx = a[0] - p0[0]
    qy = a[1] - p0[1]
    t = (qx * sy - qy * sx) / den
    u = (qx * ry - qy * rx) / den
    if t > f64(0.0) and t < f64(1.0) and u >= f64(0.0) and u <= f64(1.0):
        return t
    return f64(-1.0)


@wp.func
def footprint_off_road(tab: EpisodeTables, p: int, x: f64, y: f64, h: f64, L: f64, W: f64,
                       scratch: wp.array2d(dtype=wp.float64), need: wp.array(dtype=int)) -> int:
    """``LaneletArea.off_road`` of the rectangle (x, y, h, L, W): 1 off road, 0 on it, -1 when a
    footprint edge crosses more polygon edges than ``scratch`` holds (need[p] says how many)."""
    cap = scratch.shape[1]
    c0 = corner(x, y, h, L, W, 0)
    c1 = corner(x, y, h, L, W, 1)
    c2 = corner(x, y, h, L, W, 2)
    c3 = corner(x, y, h, L, W, 3)
    tol = OFFROAD_TOL
    lo = wp.vec2d(wp.min(wp.min(c0[0], c1[0]), wp.min(c2[0], c3[0])) - tol,
                  wp.min(wp.min(c0[1], c1[1]), wp.min(c2[1], c3[1])) - tol)
    hi = wp.vec2d(wp.max(wp.max(c0[0], c1[0]), wp.max(c2[0], c3[0])) + tol,
                  wp.max(wp.max(c0[1], c1[1]), wp.max(c2[1], c3[1])) + tol)
    pf = tab.slot_i[p, SLOT_POLY_FIRST]
    any_near = bool(False)
    for k in range(tab.slot_i[p, SLOT_POLY_N]):
        if box_meets(tab.poly_box[pf + k], lo, hi):
            any_near = True
    if not any_near:
        return 1
    quarter = f64(0.25)
    centre = wp.vec2d(quarter * (c0[0] + c1[0] + c2[0] + c3[0]), quarter * (c0[1] + c1[1] + c2[1] + c3[1]))
    # corners and centre
    for k in range(5):
        q = centre
        if k == 0:
            q = c0
        elif k == 1:
            q = c1
        elif k == 2:
            q = c2
        elif k == 3:
            q = c3
        if not in_area(tab, p, lo, hi, q):
            if area_distance(tab, p, lo, hi, q) > tol:
                return 1
    # the footprint's edges, cut where they cross a polygon edge near the footprint
    for k in range(4):
        a = c0
        b = c1
        if k == 1:
            a = c1
            b = c2
        elif k == 2:
            a = c2
            b = c3
        elif k == 3:
            a = c3
            b = c0
        n = int(0)
        for m in range(tab.slot_i[p, SLOT_POLY_N]):
            if box_meets(tab.poly_box[pf + m], lo, hi):
                span = tab.poly_edge[pf + m]
                for e in range(span[0], span[0] + span[1]):
                    if box_meets(tab.edge_box[e], lo, hi):
                        t = crossing(a, b, tab.edge_a[e], tab.edge_b[e])
                        if t > f64(0.0):
                            if n < cap:  # insertion into the row, kept sorted
                                i = n
                                moving = bool(True)
                                while moving:
                                    moving = False
                                    if i > 0:
                                        if scratch[p, i - 1] > t:
                                            scratch[p, i] = scratch[p, i - 1]
                                            i -= 1
                                            moving = True
                                scratch[p, i] = t
                            n += 1
        if n > cap:
            need[p] = wp.max(need[p], n)
            return -1
        seg = hypot(b[0] - a[0], b[1] - a[1])
        t0 = f64(0.0)
        for i in range(n + 1):
            t1 = f64(1.0)
            if i < n:
                t1 = scratch[p, i]
            if t1 > t0:  # a piece between distinct cut parameters (np.unique)
                if (t1 - t0) * seg > MIN_PIECE:
                    mid = f64(0.5) * (t0 + t1)
                    q = wp.vec2d(a[0] + mid * (b[0] - a[0]), a[1] + mid * (b[1] - a[1]))
                    if not in_area(tab, p, lo, hi, q):
                        cnt = wp.max(int(wp.ceil((t1 - t0) * seg / PIECE_SPACING)), 1)
                        for j in range(cnt):
                            f = t0 + (t1 - t0) * (f64(j) + f64(0.5)) / f64(cnt)
                            qq = wp.vec2d(a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]))
                            if area_distance(tab, p, lo, hi, qq) > tol:
                                return 1
                t0 = t1
    return 0


# --- the goal ------------------------------------------------------------------------------------

@wp.func
def pymod(a: f64, b: f64) -> f64:
    """Python's float ``a % b`` for b > 0 (the sign of b)."""
    m = wp.mod(a, b)
    if m != f64(0.0) and m < f64(0.0):
        m = m + b
    return m


@wp.func
def angle_diff(lhs: f64, rhs: f64) -> f64:
    """``GoalArrays._angle_diff``: fmod, then wrapped by atan2."""
    d = wp.mod(lhs - rhs, TWO_PI)
    return wp.atan2(wp.sin(d), wp.cos(d))


@wp.func
def in_ring(tab: EpisodeTables, r: int, x: f64, y: f64) -> bool:
    """``geometry.points_in_polygon`` of one point and goal ring r (boundary within 1e-9 m included)."""
    span = tab.ring_span[r]
    n = span[1]
    if n < 2:
        return False
    q = wp.vec2d(x, y)
    cnt = int(0)
    on_edge = bool(False)
    for i in range(n):
        a = tab.ring_xy[span[0] + i]
        b = tab.ring_xy[span[0] + (i + 1) % n]
        if (a[1] > y) != (b[1] > y):
            xint = a[0] + (y - a[1]) * (b[0] - a[0]) / (b[1] - a[1])
            if x < xint:
                cnt += 1
        if point_segment_dist(q, a, b) <= f64(1.0e-9):
            on_edge = True
    return cnt % 2 == 1 or on_edge


@wp.func
def goal_state_holds(tab: EpisodeTables, p: int, g: int, x: f64, y: f64, o: f64, v: f64, ts: f64) -> int:
    """``GoalArrays.is_reached`` for goal row g: 1 holds, 0 not, -1 an orientation interval wider than pi."""
    t_lo = tab.goal_iv[g, 0]
    if not wp.isnan(t_lo):
        if not (t_lo <= ts and ts <= tab.goal_iv[g, 1]):
            return 0
    if tab.goal_has_pos[g] != 0:
        inside = bool(False)
        r0 = tab.slot_i[p, SLOT_RING_FIRST]
        for r in range(r0, r0 + tab.slot_i[p, SLOT_RING_N]):
            if not inside and tab.ring_span[r][2] == g:
                if in_ring(tab, r, x, y):
                    inside = True
        k0 = tab.slot_i[p, SLOT_CIRC_FIRST]
        for k in range(k0, k0 + tab.slot_i[p, SLOT_CIRC_N]):
            c = tab.circle[k]
            if not inside and int(c[0]) == g:
                if c[3] >= hypot(x - c[1], y - c[2]):
                    inside = True
        if not inside:
            return 0
    o_lo = tab.goal_iv[g, 4]
    if not wp.isnan(o_lo):
        width = angle_diff(tab.goal_iv[g, 5], o_lo)
        if not (width >= f64(0.0)):
            return -1
        d = angle_diff(o, o_lo)
        if not (f64(0.0) <= d and d <= width):
            return 0
    v_lo = tab.goal_iv[g, 2]
    if wp.isnan(v_lo) or (v_lo <= v and v <= tab.goal_iv[g, 3]):
        return 1
    return 0


@wp.func
def goal_reached(tab: EpisodeTables, p: int, x: f64, y: f64, h: f64, v: f64, step: int) -> int:
    """``CachedScene.is_goal_reached``: 1 reached, 0 not, -1 a goal interval CommonRoad rejects."""
    ts = f64(step) * tab.slot_f[p, SLOTF_DT_RATIO]
    if wp.abs(ts - wp.round(ts)) < f64(1.0e-6):
        ts = wp.round(ts)
    g0 = tab.slot_i[p, SLOT_GOAL_FIRST]
    ng = tab.slot_i[p, SLOT_GOAL_N]
    any_time = bool(False)
    for g in range(g0, g0 + ng):
        t_lo = tab.goal_iv[g, 0]
        if wp.isnan(t_lo) or (t_lo <= ts and ts <= tab.goal_iv[g, 1]):
            any_time = True
    if not any_time:
        return 0
    hw = pymod(h + PI, TWO_PI) - PI
    for k in range(3):
        hh = hw
        if k == 1:
            hh = hw + TWO_PI
        elif k == 2:
            hh = hw - TWO_PI
        for g in range(g0, g0 + ng):
            r = goal_state_holds(tab, p, g, x, y, hh, v, ts)
            if r != 0:
                return r
    return 0


# --- kernels -------------------------------------------------------------------------------------

@wp.kernel
def check_poses(tab: EpisodeTables, inp: wp.array2d(dtype=wp.float64), out: wp.array2d(dtype=wp.float64),
                need: wp.array(dtype=int), scratch: wp.array2d(dtype=wp.float64)):
    """Every check of slot p's executed pose (``inp[p]``: the IN_* columns) at its absolute step,
    and the centre distance of its plan's row 0 at the step before, into ``out[p]`` (the OUT_*
    columns); slots with IN_ACTIVE 0 are skipped."""
    p = wp.tid()
    if inp[p, IN_ACTIVE] == f64(0.0):
        return
    x = inp[p, IN_X]
    y = inp[p, IN_Y]
    h = inp[p, IN_H]
    v = inp[p, IN_V]
    k = int(inp[p, IN_STEP])
    ob = obstacle_checks(tab, p, x, y, h, v, k)
    flags = int(0)
    if ob[0] > f64(0.0):
        flags = flags | HIT
    road = footprint_off_road(tab, p, x, y, h, tab.slot_f[p, SLOTF_EGO_L], tab.slot_f[p, SLOTF_EGO_W], scratch, need)
    if road == 1:
        flags = flags | OFF_ROAD
    elif road < 0:
        flags = flags | OVERFLOW
    g = goal_reached(tab, p, x, y, h, v, k)
    if g == 1:
        flags = flags | GOAL
    elif g < 0:
        flags = flags | GOAL_ERROR
    out[p, OUT_FLAGS] = f64(flags)
    out[p, OUT_MIN_RECT] = ob[1]
    out[p, OUT_TTC] = ob[2]
    out[p, OUT_CENTER] = center_distance(tab, p, inp[p, IN_X0], inp[p, IN_Y0], k - 1)


@wp.kernel
def rect_off_road(tab: EpisodeTables, slot: wp.array(dtype=int), rect: wp.array(dtype=wp.vec4d),
                  length: wp.array(dtype=wp.float64), out: wp.array(dtype=int), need: wp.array(dtype=int),
                  scratch: wp.array2d(dtype=wp.float64)):
    """The road test of free rectangles: query i is slot[i]'s rectangle [x, y, heading, width] of
    length[i] (the start pose, a footprint cut at the route's end); out[i] as ``footprint_off_road``.
    Query i uses scratch row slot[i] (one query per slot and launch)."""
    i = wp.tid()
    r = rect[i]
    out[i] = footprint_off_road(tab, slot[i], r[0], r[1], r[2], length[i], r[3], scratch, need)


@wp.kernel
def goal_points(tab: EpisodeTables, slot: int, pts: wp.array(dtype=wp.vec4d), steps: wp.array(dtype=int),
                out: wp.array(dtype=int)):
    """CommonRoad's goal test of many states [x, y, heading, v] at absolute steps of one slot's
    scene (the goal's range along the route, ``warp_sp.sim.goal_timing.goal_on_route``); out[i] as
    ``goal_reached``."""
    i = wp.tid()
    q = pts[i]
    out[i] = goal_reached(tab, slot, q[0], q[1], q[2], q[3], steps[i])


def launch_goal_points(tab, slot: int, pts, steps, out, n: int, device) -> None:
    """``goal_points`` over states 0..n-1."""
    wp.launch(goal_points, dim=n, inputs=[tab, slot, pts, steps, out], device=device)


def launch_check_poses(tab, inp, out, need, scratch, n: int, device, cache=None) -> None:
    """``check_poses`` over slots 0..n-1 (``cache``: a ``kernels.launch.LaunchCache`` that keeps the
    recorded launch)."""
    if cache is None:
        wp.launch(check_poses, dim=n, inputs=[tab, inp, out, need, scratch], device=device)
    else:
        cache.launch(check_poses, n, [tab, inp, out, need, scratch], device)


def launch_rect_off_road(tab, slot, rect, length, out, need, scratch, n: int, device) -> None:
    """``rect_off_road`` over queries 0..n-1."""
    wp.launch(rect_off_road, dim=n, inputs=[tab, slot, rect, length, out, need, scratch], device=device)
