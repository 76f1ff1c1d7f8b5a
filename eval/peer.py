"""Adapter to the C++ peer planners of the PyPI package ``fiss-planner`` (module ``fiss_planner``).

The peer's ``fop`` and ``fiss_plus`` planners are configured on the benchmark's scene (the
same straight road, ego state and moving obstacles) with the same end-state grid as ours:

* lateral end offsets: the peer samples ``num_width`` offsets across the lane between
  ``+-(half lane width - vehicle width / 2 - lane_margin)``; with ``lane_margin = 0`` and a
  corridor of half width ``d_max + width / 2`` this is ``linspace(-d_max, d_max)``;
* end speeds: ``linspace(min_speed, target_speed, num_speed)``, so ``target_speed`` is the
  box's upper speed (14 m/s);
* horizons: ``linspace(min_t, max_t, num_t)`` = [3, 5] s, dt = 0.1 s.

The dense expert grid (34 x 28 x 20) is half-open in ``warp_sp`` and inclusive in the peer:
same counts, spacing differs by one cell.  Checks are matched where the peer allows it:
road-bound and lateral-acceleration checks and the safety envelope are off (``warp_sp``
checks speed, |s_dd|, curvature, off-path and collision); vehicle = VW Vanagon of
``warp_sp.core.params.VehicleParams``.  The peer's own cost (with proximity terms) is kept.

Usage::

    if peer_available():
        peer = make_peer("fop", 1000, scene)       # scene: see eval.bench.Scene
        seconds, stats = peer_plan(peer)
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Optional

try:
    import fiss_planner as _fp
except Exception:  # pragma: no cover - the package is optional
    _fp = None

KINDS = ("fop", "fop_plus", "fiss", "fiss_plus")


def peer_available() -> bool:
    """True when ``fiss_planner`` imports."""
    return _fp is not None


def peer_version() -> Optional[str]:
    return None if _fp is None else str(getattr(_fp, "__version__", "unknown"))


def grid_dims(n: int) -> tuple[int, int, int]:
    """(num_width, num_speed, num_t) for a candidate count: a cube k^3 or the 19040 expert grid."""
    from warp_sp.core.params import SamplingGrid
    g = SamplingGrid.for_n(n)  # the grid planners' N rule (a cube k**3 or the dense expert)
    return g.n_d, g.n_v, g.n_t


@dataclass
class PeerPlanner:
    """A configured peer planner plus the scene converted to the peer's types."""

    kind: str
    n: int
    dims: tuple
    planner: Any
    reference: Any
    corridor: Any
    obstacles: list
    start: Any
    target_speed: float
    reset_each_call: bool
    config: dict = field(default_factory=dict)


def _vehicle(scene):
    from warp_sp.core.params import VehicleParams

    ours = getattr(scene, "vehicle", None) or VehicleParams()
    v = _fp.VehicleParams()
    v.length = float(ours.length)
    v.width = float(ours.width)
    v.max_speed = float(ours.v_max)
    v.max_accel = float(ours.a_max)
    v.max_decel = float(ours.a_max)
    # Vanagon: wheelbase 2.472 m, max steer 1.023 rad (kappa_max = 0.345 1/m in warp_sp)
    v.wheelbase = 2.472
    v.max_steer = 1.023
    return v


def peer_obstacles(obstacles, dt: float, t0: int = 0) -> list:
    """``ObstaclePrediction`` -> list of ``fiss_planner.Obstacle`` (times relative to step t0)."""
    out = []
    S = obstacles.n_steps
    for j in range(obstacles.n_obstacles):
        steps = [k for k in range(t0, S) if obstacles.valid[k, j]]
        if not steps:
            continue
        t = [(k - t0) * dt for k in steps]
        x = [float(obstacles.center[k, j, 0]) for k in steps]
        y = [float(obstacles.center[k, j, 1]) for k in steps]
        yaw = [float(obstacles.heading[k, j]) for k in steps]
        oid = int(obstacles.ids[j]) if obstacles.ids is not None else j + 1
        out.append(_fp.Obstacle.from_arrays(oid, float(obstacles.length[j]), float(obstacles.width[j]), t, x, y,
                                            yaw, False))
    return out


def make_peer(kind: str, n: int, scene, threads: int = 1, reset_each_call: bool = False) -> PeerPlanner:
    """Configure the peer planner ``kind`` ("fop", "fiss_plus", ...) with the n-candidate grid on
    ``scene`` (attributes: path: ReferencePath, obstacles: ObstaclePrediction, ego: EgoState,
    d_range, v_range, t_range, dt).  reset_each_call: ``peer_plan`` resets the planner's history
    (FISS+) before each call, outside the timed region."""
    if _fp is None:
        raise RuntimeError("fiss_planner is not installed")
    if kind not in KINDS:
        raise ValueError(f"peer kind must be one of {KINDS}, got {kind!r}")
    w, v, t = grid_dims(n)
    d_lo, d_hi = scene.d_range
    v_lo, v_hi = scene.v_range
    t_lo, t_hi = scene.t_range
    cfg = _fp.make_config(kind, num_width=w, num_speed=v, num_t=t, lane_margin=0.0, min_t=float(t_lo),
                          max_t=float(t_hi), min_speed=float(v_lo), dt=float(scene.dt))
    cfg.num_threads = int(threads)
    cfg.keep_candidates = False
    cfg.constraints.check_road_bounds = False
    cfg.constraints.check_lat_accel = False
    cfg.safety.enabled = False
    veh = _vehicle(scene)
    planner = _fp.make_planner(cfg, veh)
    path = scene.path
    reference = _fp.ReferenceLine(list(map(float, path.x)), list(map(float, path.y)), 1.0)
    half = max(abs(d_lo), abs(d_hi)) + 0.5 * veh.width
    corridor = _fp.Corridor.uniform(0.0, float(reference.length), -half, half)
    e = scene.ego
    start = _fp.FrenetState(s=float(e.s), s_d=float(e.s_d), s_dd=float(e.s_dd), d=float(e.d), d_d=float(e.d_d),
                            d_dd=float(e.d_dd))
    obstacles = peer_obstacles(scene.obstacles, float(scene.dt), int(getattr(scene, "t0", 0)))
    config = {"kind": kind, "dims": [w, v, t], "threads": int(threads), "lane_margin": 0.0,
              "corridor_half_width": half, "target_speed": float(v_hi), "check_road_bounds": False,
              "check_lat_accel": False, "safety": False, "collision_stride": int(cfg.collision.stride),
              "collision_margins": [float(cfg.collision.margin_lon), float(cfg.collision.margin_lat)],
              "fiss_plus": {"refine": bool(cfg.fiss_plus.refine), "max_refine_iters": int(cfg.fiss_plus.max_refine_iters),
                            "decay": float(cfg.fiss_plus.decay)},
              "reset_each_call": bool(reset_each_call), "n_obstacles": len(obstacles)}
    return PeerPlanner(kind, int(n), (w, v, t), planner, reference, corridor, obstacles, start, float(v_hi),
                       bool(reset_each_call), config)


def stats_dict(result) -> dict:
    """PlanStats (and success) of one peer plan call as plain Python values."""
    st = result.stats
    out = {"success": bool(result.success)}
    for k in ("num_generated", "num_validated", "num_collision_checks", "num_iterations", "time_ms"):
        try:
            out[k] = float(getattr(st, k)) if k == "time_ms" else int(getattr(st, k))
        except Exception:  # pragma: no cover - older/newer peer builds
            pass
    try:
        out["rejections"] = {str(k).split(".")[-1]: int(v) for k, v in dict(st.rejections).items()}
    except Exception:  # pragma: no cover
        pass
    return out


def peer_plan(peer: PeerPlanner) -> tuple[float, dict]:
    """One timed plan call: (wall seconds by time.perf_counter, stats dict)."""
    if peer.reset_each_call:
        peer.planner.reset()
    t = time.perf_counter()
    res = peer.planner.plan(peer.start, peer.reference, peer.corridor, peer.obstacles, peer.target_speed)
    dt = time.perf_counter() - t
    return dt, stats_dict(res)


def describe() -> dict:
    """Package facts for the benchmark JSON."""
    if _fp is None:
        return {"available": False}
    return {"available": True, "version": peer_version(), "module": getattr(_fp, "__file__", None),
            "has_optimizers": bool(getattr(_fp, "has_optimizers", lambda: False)())
            if callable(getattr(_fp, "has_optimizers", None)) else None}
