"""Eq. 7 (the FISS+ cost of the Sparse Planner paper) in NumPy, the one host implementation.

The terms and their order are ``warp_sp.core.params.CostTerm``.  Used by the float64 oracle
(``warp_sp.core.reference``) for candidate plans and by the closed loop for the executed
trajectory; the Warp kernels compute the same sums in float32 and are tested against it.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from .params import COST_TERMS, CostTerm, CostWeights


def cost_terms(s_d, s_dd, d, d_dd, s_ddd, d_ddd, min_center_dist, v_target: float,
               weights: CostWeights = CostWeights(), dt: float = 0.1, horizon: Optional[float] = None,
               end_speed: Optional[float] = None) -> np.ndarray:
    """The weighted terms of Eq. 7 for one trajectory of n points t_k = k dt, as a (len(CostTerm),) float64 array.

    J = w_v sum (v_t - s_d)^2 dt + w_a sum (s_dd^2 + d_dd^2) dt + w_j sum (s_ddd^2 + d_ddd^2) dt
      + w_d sum exp(-w_dist min_i dist_i) dt + w_lc sum d^2 dt + w_t T
      [+ w_v t_tail (v_t - end_speed)^2, the speed cost-to-go of a plan, when end_speed is given].

    s_d [m/s], s_dd [m/s^2], s_ddd [m/s^3], d [m], d_dd [m/s^2], d_ddd [m/s^3]: (n,) per point.
    min_center_dist: (n,) [m] the smallest ego-obstacle centre distance at each point, inf where
    no obstacle is present (that point adds 0).  v_target [m/s].  horizon: T [s] of the time
    term; None gives n dt (an executed run of n steps).  end_speed: s_d(T) [m/s] of a candidate plan
    for the speed cost-to-go ``weights.t_tail`` (ours; None: none, as for an executed run)."""
    if not isinstance(weights, CostWeights):
        raise TypeError(f"cost_terms: weights must be CostWeights, got {type(weights).__name__}")
    a = [np.asarray(x, dtype=np.float64).reshape(-1) for x in (s_d, s_dd, d, d_dd, s_ddd, d_ddd, min_center_dist)]
    n = len(a[0])
    if any(len(x) != n for x in a):
        raise ValueError("cost_terms: s_d, s_dd, d, d_dd, s_ddd, d_ddd and min_center_dist must have the same length")
    s_d, s_dd, d, d_dd, s_ddd, d_ddd, dist = a
    w = weights
    near = np.isfinite(dist)
    prox = np.where(near, np.exp(-w.w_dist * np.where(near, dist, 0.0)), 0.0)
    out = np.zeros(len(CostTerm))
    out[CostTerm.SPEED] = w.w_v * np.sum((v_target - s_d) ** 2) * dt
    if end_speed is not None and w.t_tail > 0:
        out[CostTerm.SPEED] += w.w_v * w.t_tail * (v_target - float(end_speed)) ** 2
    out[CostTerm.ACCEL] = w.w_a * np.sum(s_dd ** 2 + d_dd ** 2) * dt
    out[CostTerm.JERK] = w.w_j * np.sum(s_ddd ** 2 + d_ddd ** 2) * dt
    out[CostTerm.OBSTACLE] = w.w_d * np.sum(prox) * dt
    out[CostTerm.LATERAL] = w.w_lc * np.sum(d ** 2) * dt
    out[CostTerm.TIME] = w.w_t * (n * dt if horizon is None else float(horizon))
    return out


def terms_dict(terms: np.ndarray) -> dict:
    """{label: value} for the ``CostTerm`` rows of ``terms``, plus "total"."""
    out = {name: float(v) for name, v in zip(COST_TERMS, np.asarray(terms, dtype=np.float64))}
    out["total"] = float(sum(out.values()))
    return out
