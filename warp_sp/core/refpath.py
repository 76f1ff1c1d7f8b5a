"""Reference path: smoothing a polyline into a fine arc-length table, and Frenet projection.

The polyline (from commonroad-route-planner or any other source) is resampled uniformly,
fitted with a smoothing parametric cubic spline (scipy ``splprep``), re-parameterised by true
arc length and tabulated every ``ds`` metres with heading, curvature and its derivative.
"""
from __future__ import annotations

import numpy as np
from scipy.interpolate import splev, splprep
from scipy.ndimage import gaussian_filter1d

from .containers import EgoState, ReferencePath


def _clean_polyline(xy: np.ndarray, min_seg: float = 1e-3) -> np.ndarray:
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"reference polyline must be (P, 2), got shape {xy.shape}")
    if len(xy) < 2:
        raise ValueError(f"reference polyline needs at least 2 points, got {len(xy)}")
    if not np.all(np.isfinite(xy)):
        raise ValueError("reference polyline contains NaN or inf")
    keep = np.r_[True, np.linalg.norm(np.diff(xy, axis=0), axis=1) > min_seg]
    xy = xy[keep]
    if len(xy) < 2:
        raise ValueError("reference polyline has fewer than 2 distinct points")
    return xy


def _resample_linear(xy: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    c = np.r_[0.0, np.cumsum(seg)]
    n = max(int(np.ceil(c[-1] / step)) + 1, 4)
    u = np.linspace(0.0, c[-1], n)
    return np.stack([np.interp(u, c, xy[:, 0]), np.interp(u, c, xy[:, 1])], axis=-1)


def _subdivide(xy: np.ndarray, step: float) -> np.ndarray:
    """Insert points on segments longer than ``step`` (keeps every original vertex)."""
    out = [xy[:1]]
    for a, b in zip(xy[:-1], xy[1:]):
        n = max(int(np.ceil(np.linalg.norm(b - a) / step)), 1)
        f = (np.arange(1, n + 1) / n)[:, None]
        out.append(a + f * (b - a))
    pts = np.concatenate(out)
    if len(pts) < 4:  # the cubic fit needs 4 points
        f = np.linspace(0.0, 1.0, 4)[:, None]
        pts = xy[0] + f * (xy[-1] - xy[0]) if len(xy) == 2 else _subdivide(xy, step / 2)
    return pts


def reference_path_from_polyline(xy, ds: float = 0.1, resample: float = 0.5,
                                 smoothing: float = 1.5) -> ReferencePath:
    """Smooth a polyline into a ``ReferencePath`` table.

    xy: (P, 2) [m] points, P >= 2.  ds: [m] table spacing.  The polyline is resampled every
    ``resample`` metres, low-pass filtered with a Gaussian of standard deviation ``smoothing``
    metres along the line (removes the kinks where lanelet centre lines meet; on a circle of
    radius R it shrinks the radius by about smoothing^2 / (2 R)), and an interpolating cubic
    spline (scipy ``splprep``) is fitted through the result.  smoothing = 0 fits the raw points."""
    if not (ds > 0 and resample > 0 and smoothing >= 0):
        raise ValueError("reference_path_from_polyline: ds and resample must be > 0, smoothing >= 0")
    pts = _clean_polyline(xy)
    if smoothing > 0:
        pts = _resample_linear(pts, resample)
        sigma = smoothing / resample
        # Pad both ends by straight extrapolation along the end tangents so that the filter
        # neither pulls the ends inwards nor bends them.
        pad = int(np.ceil(4 * sigma))
        t0 = pts[1] - pts[0]
        t1 = pts[-1] - pts[-2]
        head = pts[0] - np.arange(pad, 0, -1)[:, None] * t0
        tail = pts[-1] + np.arange(1, pad + 1)[:, None] * t1
        ext = gaussian_filter1d(np.concatenate([head, pts, tail]), sigma, axis=0, mode="nearest")
        pts = ext[pad:len(ext) - pad]
    else:
        pts = _subdivide(pts, 3.0)
    if len(pts) < 4:
        pts = _subdivide(pts, np.linalg.norm(pts[-1] - pts[0]) / 4)
    tck, _ = splprep([pts[:, 0], pts[:, 1]], s=0.0, k=3)
    # True arc length of the spline, from a dense evaluation.
    u_dense = np.linspace(0.0, 1.0, max(20 * len(pts), 200))
    xd, yd = splev(u_dense, tck)
    c = np.r_[0.0, np.cumsum(np.hypot(np.diff(xd), np.diff(yd)))]
    n = int(np.floor(c[-1] / ds)) + 1
    if n < 2:
        raise ValueError(f"reference path is too short ({c[-1]:.3f} m) for ds={ds}")
    s = np.arange(n) * ds
    u = np.interp(s, c, u_dense)
    x, y = splev(u, tck)
    dx, dy = splev(u, tck, der=1)
    ddx, ddy = splev(u, tck, der=2)
    theta = np.unwrap(np.arctan2(dy, dx))
    speed = np.hypot(dx, dy)
    kappa = (dx * ddy - dy * ddx) / np.maximum(speed, 1e-9) ** 3
    dkappa = np.gradient(kappa, ds)
    return ReferencePath(s=s, x=np.asarray(x), y=np.asarray(y), theta=theta, kappa=kappa, dkappa=dkappa, ds=ds)


def reference_path_from_arrays(x, y, ds: float = 0.1) -> ReferencePath:
    """Tabulate an already smooth curve given densely (no smoothing)."""
    return reference_path_from_polyline(np.stack([x, y], -1), ds=ds, smoothing=0.0)


def circle_path(radius: float, length: float, ds: float = 0.1) -> ReferencePath:
    """Exact counter-clockwise circle of the given radius starting at (0, -R) heading +x (tests)."""
    s = np.arange(int(np.floor(length / ds)) + 1) * ds
    phi = s / radius
    return ReferencePath(s=s, x=radius * np.sin(phi), y=-radius * np.cos(phi), theta=phi,
                         kappa=np.full_like(s, 1.0 / radius), dkappa=np.zeros_like(s), ds=ds)


def straight_path(length: float, ds: float = 0.1, heading: float = 0.0, origin=(0.0, 0.0)) -> ReferencePath:
    """Exact straight line (tests, benchmarks)."""
    s = np.arange(int(np.floor(length / ds)) + 1) * ds
    return ReferencePath(s=s, x=origin[0] + s * np.cos(heading), y=origin[1] + s * np.sin(heading),
                         theta=np.full_like(s, heading), kappa=np.zeros_like(s), dkappa=np.zeros_like(s), ds=ds)


# --- interpolation and projection ------------------------------------------------------------

def interpolate(path: ReferencePath, s) -> dict:
    """Linear interpolation of the table at arc lengths s (clamped to the range), float64."""
    s = np.asarray(s, dtype=np.float64)
    u = np.clip((s - path.s[0]) / path.ds, 0.0, len(path.s) - 1.0)
    i = np.minimum(np.floor(u).astype(np.int64), len(path.s) - 2)
    f = u - i
    out = {}
    for k in ("x", "y", "theta", "kappa", "dkappa"):
        a = getattr(path, k)
        out[k] = a[i] * (1.0 - f) + a[i + 1] * f
    return out


def frenet_to_cartesian_xy(path: ReferencePath, s, d) -> np.ndarray:
    """(…, 2) world position of Frenet points (s, d), d positive to the left."""
    r = interpolate(path, s)
    d = np.asarray(d, dtype=np.float64)
    return np.stack([r["x"] - d * np.sin(r["theta"]), r["y"] + d * np.cos(r["theta"])], axis=-1)


def project(path: ReferencePath, x: float, y: float) -> tuple[float, float]:
    """Project a world point onto the path: (s [m], d [m], positive left).

    Nearest table sample, then the foot point on the adjacent segments, refined by Newton
    iterations on the interpolated tangent."""
    p = np.array([x, y], dtype=np.float64)
    xy = path.xy
    i = int(np.argmin(np.sum((xy - p) ** 2, axis=1)))
    best = None
    for j in (i - 1, i):
        if j < 0 or j + 1 >= len(xy):
            continue
        a, b = xy[j], xy[j + 1]
        ab = b - a
        t = float(np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-12), 0.0, 1.0))
        q = a + t * ab
        dist = float(np.sum((p - q) ** 2))
        if best is None or dist < best[0]:
            best = (dist, path.s[j] + t * path.ds)
    s = best[1]
    for _ in range(3):  # Newton on the tangent condition (p - r(s)) . t(s) = 0
        r = interpolate(path, s)
        tx, ty = np.cos(r["theta"]), np.sin(r["theta"])
        e = (p[0] - r["x"]) * tx + (p[1] - r["y"]) * ty
        s = float(np.clip(s + e, path.s[0], path.s[-1]))
    r = interpolate(path, s)
    d = -(p[0] - r["x"]) * np.sin(r["theta"]) + (p[1] - r["y"]) * np.cos(r["theta"])
    return float(s), float(d)


def frenet_state_from_cartesian(path: ReferencePath, x: float, y: float, heading: float, speed: float,
                                accel: float = 0.0) -> EgoState:
    """Frenet start state of a vehicle at (x, y) with heading and speed.

    s_d = v cos(dpsi) / (1 - kappa_r d), d_d = v sin(dpsi); accelerations are taken along s
    (s_dd = accel cos(dpsi)), d_dd = 0, as in the FISS+ closed-loop protocol."""
    s, d = project(path, x, y)
    r = interpolate(path, s)
    dpsi = (heading - r["theta"] + np.pi) % (2 * np.pi) - np.pi
    q = max(1.0 - r["kappa"] * d, 1e-3)
    return EgoState(s=s, s_d=float(speed * np.cos(dpsi) / q), s_dd=float(accel * np.cos(dpsi)),
                    d=d, d_d=float(speed * np.sin(dpsi)), d_dd=0.0)
