"""Cost: the sub-steps (``@wp.func``) that accumulate Eq. 7's per-step terms and write a candidate's
(term, N) row (``warp_sp.core.params.CostTerm`` order).  Functions only.
"""
from __future__ import annotations

import warp as wp

from .structs import Outputs, Weights

wp.set_module_options({"enable_backward": False})  # forward only: no adjoint code to compile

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
