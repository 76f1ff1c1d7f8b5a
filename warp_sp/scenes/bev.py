"""Bird's-eye-view (BEV) rasteriser for the Sparse Planner's CVAE conditioning.

Encoding (method-notes section 4):

* a window of ``extent_m`` x ``extent_m`` (100 m x 100 m) rendered at ``size_px`` x ``size_px``
  (256 x 256, 0.390625 m/px), ego at the image centre (row 128, col 128), ego heading up;
* ego frame: forward x_e, left y_e; ``row = C - x_e / res``, ``col = C - y_e / res`` with
  ``C = size_px / 2`` (so the ego's left is on the image's left).  Pixel (r, c) is the square
  centred on the continuous pixel coordinate (c, r), as in OpenCV;
* ``n_frames`` (3) channels, channel c = scenario step ``t - (n_frames - 1) + c`` (t-2, t-1, t).
  **All channels are drawn in the CURRENT ego frame (the ego pose at t)**, so ego and obstacle
  motion shows as displacement; the map layers are identical in every channel;
* uint8 intensities per layer, drawn in this order, later layers overwriting earlier ones:
  off-road 0, lanelet 51, route lanelet 102, reference path 153 (2 px polyline), ego footprint
  204, obstacle footprints 255 (= 0.0, 0.2, 0.4, 0.6, 0.8, 1.0 after dividing by 255).
  Rasterisation is nearest-neighbour / non-anti-aliased throughout.

Data flow: :class:`BevScene` is the compact, serialisable per-scenario data (float32 polygons,
obstacle boxes per absolute step) that the expert dataset stores instead of images;
:class:`BevRenderer` rasterises the static map once into a world-aligned image and then, per
call, cuts the ego window with one ``cv2.warpAffine`` and draws the ego and obstacle footprints
on top with ``cv2.fillConvexPoly``.

Obstacle steps: a channel's step below 0 reads step 0 (initial frame repeated); steps at or
beyond ``BevScene.n_steps`` show no obstacles.  The ego history is the caller's: pass the ego
poses at the channel steps (see :func:`ego_pose_stack`, which repeats the first pose).
"""
from __future__ import annotations

import gzip
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Iterable, Mapping, Optional, Sequence

import cv2
import numpy as np

__all__ = ["BEV_CONFIG_VERSION", "BevConfig", "BevScene", "BevRenderer", "ego_pose_stack", "box_corners",
           "load_commonroad"]

#: Version of the serialised BevConfig (``BevConfig.to_dict``).  Fields added later get their
#: defaults when an older dict is read, so old datasets and checkpoints keep loading.
BEV_CONFIG_VERSION = 1

_SHIFT = 4  # fractional bits of the polygon vertices given to OpenCV (1/16 px)
_SCALE = float(1 << _SHIFT)


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BevConfig:
    """BEV window, channel count and layer intensities.

    Intensities are uint8 values (divide by 255 for the network's [0, 1] input)."""

    size_px: int = 256  # image side [px]
    extent_m: float = 100.0  # window side [m]; resolution = extent_m / size_px
    n_frames: int = 3  # channels: steps t-(n_frames-1) .. t
    v_offroad: int = 0  # background
    v_lanelet: int = 51  # every lanelet polygon (drivable road)
    v_route: int = 102  # lanelets of the planned route
    v_refpath: int = 153  # reference path polyline
    v_ego: int = 204  # ego footprint at the channel's step
    v_obstacle: int = 255  # obstacle footprints at the channel's step
    refpath_px: int = 2  # reference path line thickness [px]
    ego_length: float = 4.569  # [m] ego footprint (VW Vanagon)
    ego_width: float = 1.844  # [m]
    max_map_px: int = 16_000_000  # cap on the static map raster (pixels); larger maps use a chunk

    def __post_init__(self) -> None:
        _check(isinstance(self.size_px, int) and 8 <= self.size_px <= 4096, "BevConfig.size_px must be an int in 8..4096")
        _check(isinstance(self.extent_m, (int, float)) and math.isfinite(self.extent_m) and self.extent_m > 0,
               "BevConfig.extent_m must be a finite number > 0")
        _check(isinstance(self.n_frames, int) and 1 <= self.n_frames <= 64, "BevConfig.n_frames must be an int in 1..64")
        for k in ("v_offroad", "v_lanelet", "v_route", "v_refpath", "v_ego", "v_obstacle"):
            v = getattr(self, k)
            _check(isinstance(v, (int, np.integer)) and 0 <= v <= 255, f"BevConfig.{k} must be an int in 0..255, got {v!r}")
        _check(isinstance(self.refpath_px, int) and 1 <= self.refpath_px <= 32, "BevConfig.refpath_px must be an int in 1..32")
        for k in ("ego_length", "ego_width"):
            v = getattr(self, k)
            _check(isinstance(v, (int, float)) and math.isfinite(v) and v > 0, f"BevConfig.{k} must be a finite number > 0")
        _check(isinstance(self.max_map_px, int) and self.max_map_px >= (2 * self.size_px) ** 2,
               "BevConfig.max_map_px must be an int >= (2 * size_px)^2")

    # ---- serialisation (dataset manifest -> checkpoint -> sampler) ----------------------------
    def to_dict(self) -> dict:
        """Plain, JSON-able fields plus ``"version"`` (written into manifests and checkpoints)."""
        return {"version": BEV_CONFIG_VERSION, **{f.name: getattr(self, f.name) for f in fields(self)}}

    @classmethod
    def from_dict(cls, d) -> "BevConfig":
        """Inverse of :meth:`to_dict`.  Missing fields take their defaults (older versions);
        unknown fields or a newer version are refused with a ValueError."""
        _check(isinstance(d, Mapping), f"BevConfig.from_dict expects a mapping, got {type(d).__name__}")
        d = dict(d)
        version = d.pop("version", 1)
        _check(isinstance(version, int) and 1 <= version <= BEV_CONFIG_VERSION,
               f"BevConfig.from_dict: version {version!r} is not supported (this code reads 1..{BEV_CONFIG_VERSION})")
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        _check(not unknown, f"BevConfig.from_dict: unknown fields {unknown}")
        return cls(**d)

    def image_fields(self) -> dict:
        """The fields that change the rendered image (all but the memory cap ``max_map_px``):
        what a trained model and its sampler must agree on."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "max_map_px"}

    def describe(self) -> str:
        """One short line with the settings (for error messages): size, extent, frames, and any
        other field that differs from its default."""
        other = [f"{f.name}={getattr(self, f.name)!r}" for f in fields(self)
                 if f.name not in ("size_px", "extent_m", "n_frames") and getattr(self, f.name) != f.default]
        return ", ".join([f"{self.size_px} px", f"{self.extent_m:g} m", f"{self.n_frames} frames"] + other)

    @property
    def res(self) -> float:
        """[m/px] resolution (0.390625 for the defaults)."""
        return self.extent_m / self.size_px

    @property
    def center_px(self) -> float:
        """Pixel coordinate of the ego (row and col), size_px / 2 = 128."""
        return self.size_px / 2.0

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.n_frames, self.size_px, self.size_px)


# --------------------------------------------------------------------------------------------
# Geometry helpers
# --------------------------------------------------------------------------------------------
def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(..., 5) [x, y, heading, length, width] -> (..., 4, 2) float64 world corners."""
    b = np.asarray(boxes, dtype=np.float64)
    c, s = np.cos(b[..., 2]), np.sin(b[..., 2])
    hl, hw = 0.5 * b[..., 3], 0.5 * b[..., 4]
    sl = np.array([1.0, 1.0, -1.0, -1.0])
    sw = np.array([1.0, -1.0, -1.0, 1.0])
    dx = sl * hl[..., None]  # (..., 4) along heading
    dy = sw * hw[..., None]  # (..., 4) to the left
    x = b[..., 0, None] + c[..., None] * dx - s[..., None] * dy
    y = b[..., 1, None] + s[..., None] * dx + c[..., None] * dy
    return np.stack([x, y], axis=-1)


def _simplify(xy: np.ndarray, eps: float, closed: bool) -> np.ndarray:
    """Douglas-Peucker simplification (cv2.approxPolyDP), float32 (K, 2)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    xy = xy[np.isfinite(xy).all(1)]
    if len(xy) >= 2:  # drop consecutive duplicates
        keep = np.r_[True, np.abs(np.diff(xy, axis=0)).sum(1) > 1e-6]
        xy = xy[keep]
    if eps <= 0 or len(xy) <= (3 if closed else 2):
        return xy.astype(np.float32)
    o = xy.mean(0)  # simplify relative to the centroid: float32 keeps full precision there
    rel = (xy - o).astype(np.float32).reshape(-1, 1, 2)
    out = cv2.approxPolyDP(rel, float(eps), closed).reshape(-1, 2).astype(np.float64) + o
    return out.astype(np.float32)


def _subdivide(p: np.ndarray, max_seg: float, closed: bool = True) -> np.ndarray:
    """(K, 2) polygon (closed) or polyline -> float64 copy with no edge longer than max_seg."""
    p = np.asarray(p, dtype=np.float64)
    q = np.roll(p, -1, axis=0)
    n = np.maximum(np.ceil(np.linalg.norm(q - p, axis=1) / max_seg).astype(int), 1)
    if not closed:
        n[-1] = 1
    if (n == 1).all():
        return p
    f = np.concatenate([np.arange(k) / k for k in n])[:, None]
    i = np.repeat(np.arange(len(p)), n)
    return p[i] + f * (q[i] - p[i])


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def ego_pose_stack(history, step: Optional[int] = None, n_frames: int = 3) -> np.ndarray:
    """(n_frames, 3) ego poses [x, y, heading] for a BEV stack ending at history row ``step``.

    ``history`` is the executed (k, 3) pose history, row i = pose at episode step i (the
    first row is the episode's initial pose).  ``step`` is a row index (default: the last
    row); rows before 0 repeat row 0, as in the paper."""
    h = np.asarray(history, dtype=np.float64)
    _check(h.ndim == 2 and h.shape[1] == 3 and len(h) >= 1, f"ego_pose_stack: history must be (k>=1, 3), got {h.shape}")
    if step is None:
        step = len(h) - 1
    _check(0 <= step < len(h), f"ego_pose_stack: step {step} outside the history (k = {len(h)})")
    idx = np.clip(np.arange(step - n_frames + 1, step + 1), 0, None)
    return h[idx].copy()


# --------------------------------------------------------------------------------------------
# Scene data
# --------------------------------------------------------------------------------------------
def _as_poly_list(polys, name: str) -> list[np.ndarray]:
    out = []
    for i, p in enumerate(polys or []):
        a = np.asarray(p, dtype=np.float32)
        _check(a.ndim == 2 and a.shape[1] == 2, f"BevScene.{name}[{i}] must be (K, 2), got {a.shape}")
        _check(bool(np.isfinite(a).all()), f"BevScene.{name}[{i}] contains NaN or inf")
        out.append(a)
    return out


def _pack(polys: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    offs = np.zeros(len(polys) + 1, dtype=np.int64)
    if polys:
        offs[1:] = np.cumsum([len(p) for p in polys])
        xy = np.concatenate(polys).astype(np.float32)
    else:
        xy = np.zeros((0, 2), np.float32)
    return xy, offs


def _unpack(xy: np.ndarray, offs: np.ndarray) -> list[np.ndarray]:
    xy = np.asarray(xy, dtype=np.float32).reshape(-1, 2)
    offs = np.asarray(offs, dtype=np.int64)
    return [xy[a:b].copy() for a, b in zip(offs[:-1], offs[1:])]


@dataclass
class BevScene:
    """Compact scene data from which any step's BEV can be rendered (float32 metres).

    All x, y coordinates are stored relative to ``origin`` (world = stored + origin), so float32
    keeps mm precision even for maps in UTM coordinates (e.g. DEU_Muc-*, |x| ~ 5e6 m, where
    float32 world coordinates would be 0.5 m coarse).  ``origin`` defaults to (0, 0), i.e. the
    fields are plain world coordinates; :meth:`from_commonroad` sets it to the map centre
    rounded to 1 m.  The renderer takes ego poses in WORLD coordinates."""

    lanelet_polys: list  # list of (K_i, 2) float32 [m] lanelet outlines (left bound + reversed right bound)
    route_polys: list  # list of (K_j, 2) float32 [m] outlines of the route lanelets
    ref_path: np.ndarray  # (P, 2) float32 [m] reference path polyline (P = 0: none drawn)
    obstacle_boxes: np.ndarray  # (S, M, 5) float32 [x, y, heading, length, width] per absolute step
    obstacle_valid: np.ndarray  # (S, M) bool, obstacle present at that step
    origin: Optional[np.ndarray] = None  # (2,) float64 [m] world position of stored (0, 0); None = (0, 0)

    def __post_init__(self) -> None:
        o = np.zeros(2) if self.origin is None else np.asarray(self.origin, dtype=np.float64).reshape(-1)
        _check(o.shape == (2,) and bool(np.isfinite(o).all()), f"BevScene.origin must be 2 finite numbers, got {o}")
        self.origin = o
        self.lanelet_polys = _as_poly_list(self.lanelet_polys, "lanelet_polys")
        self.route_polys = _as_poly_list(self.route_polys, "route_polys")
        self.ref_path = np.asarray(self.ref_path, dtype=np.float32).reshape(-1, 2)
        _check(bool(np.isfinite(self.ref_path).all()), "BevScene.ref_path contains NaN or inf")
        b = np.asarray(self.obstacle_boxes, dtype=np.float32)
        if b.size == 0 and b.ndim < 3:
            b = b.reshape(max(len(b), 1) if b.ndim >= 1 else 1, 0, 5)
        _check(b.ndim == 3 and b.shape[2] == 5, f"BevScene.obstacle_boxes must be (S, M, 5), got {b.shape}")
        v = np.asarray(self.obstacle_valid, dtype=bool)
        _check(v.shape == b.shape[:2], f"BevScene.obstacle_valid has shape {v.shape}, expected {b.shape[:2]}")
        bv = b[v]
        _check(bool(np.isfinite(bv).all()), "BevScene.obstacle_boxes has NaN/inf at valid entries")
        _check(bool((bv[:, 3:] >= 0).all()), "BevScene.obstacle_boxes has negative length/width")
        b = b.copy()
        b[~v] = 0.0  # canonical (and compressible) invalid entries
        self.obstacle_boxes, self.obstacle_valid = b, v

    # ---- sizes -------------------------------------------------------------------------------
    @property
    def n_steps(self) -> int:
        return self.obstacle_boxes.shape[0]

    @property
    def n_obstacles(self) -> int:
        return self.obstacle_boxes.shape[1]

    def map_bounds(self) -> Optional[tuple[float, float, float, float]]:
        """(xmin, ymin, xmax, ymax) [m] of the stored map geometry (lanelets, route, ref path),
        relative to ``origin``; None without map geometry."""
        pts = [p for p in self.lanelet_polys + self.route_polys if len(p)]
        if len(self.ref_path):
            pts.append(self.ref_path)
        if not pts:
            return None
        a = np.concatenate(pts).astype(np.float64)
        lo, hi = a.min(0), a.max(0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    # ---- serialisation -----------------------------------------------------------------------
    def to_arrays(self, prefix: str = "") -> dict:
        """Flat arrays (+ offsets) for ``np.savez_compressed(path, **scene.to_arrays())``."""
        lxy, loff = _pack(self.lanelet_polys)
        rxy, roff = _pack(self.route_polys)
        return {prefix + "lanelet_xy": lxy, prefix + "lanelet_offsets": loff,
                prefix + "route_xy": rxy, prefix + "route_offsets": roff,
                prefix + "ref_path": self.ref_path.astype(np.float32),
                prefix + "obstacle_boxes": self.obstacle_boxes.astype(np.float32),
                prefix + "obstacle_valid": self.obstacle_valid.astype(bool),
                prefix + "origin": self.origin.astype(np.float64)}

    @classmethod
    def from_arrays(cls, d, prefix: str = "") -> "BevScene":
        """Inverse of :meth:`to_arrays`; ``d`` may be a dict or an opened ``np.load`` file."""
        return cls(_unpack(d[prefix + "lanelet_xy"], d[prefix + "lanelet_offsets"]),
                   _unpack(d[prefix + "route_xy"], d[prefix + "route_offsets"]),
                   np.asarray(d[prefix + "ref_path"]), np.asarray(d[prefix + "obstacle_boxes"]),
                   np.asarray(d[prefix + "obstacle_valid"]),
                   np.asarray(d[prefix + "origin"]) if (prefix + "origin") in d else None)

    def save(self, path) -> None:
        np.savez_compressed(path, **self.to_arrays())

    @classmethod
    def load(cls, path) -> "BevScene":
        with np.load(path) as d:
            return cls.from_arrays(d)

    # ---- builders ----------------------------------------------------------------------------
    @classmethod
    def from_prediction(cls, lanelet_polys, route_polys, ref_path, prediction, origin=None) -> "BevScene":
        """From WORLD-coordinate polygons / path and a ``warp_sp.core.containers.ObstaclePrediction``
        (its rectangles per step).  ``origin`` (default (0, 0)) is subtracted before storing."""
        o = np.zeros(2) if origin is None else np.asarray(origin, dtype=np.float64).reshape(2)
        rel = lambda a: np.asarray(a, dtype=np.float64).reshape(-1, 2) - o
        S, M = prediction.valid.shape
        boxes = np.zeros((S, M, 5), np.float32)
        boxes[..., :2] = prediction.center - o
        boxes[..., 2] = prediction.heading
        boxes[..., 3] = prediction.length[None, :]
        boxes[..., 4] = prediction.width[None, :]
        return cls([rel(p) for p in lanelet_polys], [rel(p) for p in route_polys], rel(ref_path), boxes,
                   prediction.valid, o)

    @classmethod
    def from_commonroad(cls, scenario, route_lanelet_ids: Iterable[int], ref_path_xy, n_steps: Optional[int] = None,
                        simplify_m: float = 0.05, include_static: bool = True, prediction=None) -> "BevScene":
        """Build from a commonroad-io ``Scenario``.

        * lanelets: every lanelet's outline (left vertices + reversed right vertices),
          Douglas-Peucker simplified to ``simplify_m`` (0.05 m = 1/8 px); the route lanelets
          (``route_lanelet_ids``) are stored again in ``route_polys``;
        * ``ref_path_xy``: (P, 2) reference path, simplified the same way;
        * obstacles: dynamic obstacles' initial state and trajectory states at steps
          0 .. n_steps-1 (default: the last recorded step + 1); static obstacles at every step.
          Rectangles keep their exact footprint (incl. a shape offset/orientation); circles,
          polygons and shape groups become their oriented minimum-area bounding rectangle.
          Obstacles with a set-based prediction use their occupancy shapes.
        * ``origin``: the lanelet network's bounding-box centre rounded to 1 m.
        * ``prediction``: a ``warp_sp.core.containers.ObstaclePrediction`` (e.g. the planner's own,
          resampled to dt = 0.1 s with the recorded ego removed) to use INSTEAD of the
          scenario's obstacles; ``n_steps`` and ``include_static`` are then ignored.  Prefer
          this in the dataset so the BEV shows exactly the obstacles the planner checks.
          Without it, obstacle steps are the scenario's own time steps (no dt resampling).
        """
        net = scenario.lanelet_network
        outlines = [np.vstack([l.left_vertices, l.right_vertices[::-1]]).astype(np.float64) for l in net.lanelets]
        ref = np.asarray(ref_path_xy, dtype=np.float64).reshape(-1, 2)
        pts = outlines + ([ref] if len(ref) else [])
        if pts:
            allp = np.concatenate(pts)
            o = np.round(0.5 * (allp.min(0) + allp.max(0)))
        else:
            o = np.zeros(2)
        lan = [_simplify(q - o, simplify_m, True) for q in outlines]
        route = []
        for lid in route_lanelet_ids or []:
            l = net.find_lanelet_by_id(int(lid))
            _check(l is not None, f"BevScene.from_commonroad: route lanelet {lid} not in the network")
            route.append(_simplify(np.vstack([l.left_vertices, l.right_vertices[::-1]]) - o, simplify_m, True))
        ref = _simplify(ref - o, simplify_m, False) if len(ref) >= 2 else (ref - o).astype(np.float32)

        if prediction is not None:
            sc = cls.from_prediction([], [], np.zeros((0, 2)), prediction, origin=o)
            return cls(lan, route, ref, sc.obstacle_boxes, sc.obstacle_valid, o)
        obstacles = list(scenario.dynamic_obstacles) + (list(scenario.static_obstacles) if include_static else [])
        per_obs = [_obstacle_boxes(ob, o) for ob in obstacles]  # each: dict step -> box, or ("static", box)
        if n_steps is None:
            last = [max(d) for kind, d in per_obs if kind == "dyn" and d]
            n_steps = (max(last) + 1) if last else 1
        _check(isinstance(n_steps, (int, np.integer)) and n_steps >= 1, "BevScene.from_commonroad: n_steps must be >= 1")
        S, M = int(n_steps), len(obstacles)
        boxes = np.zeros((S, M, 5), np.float32)
        valid = np.zeros((S, M), bool)
        for m, (kind, d) in enumerate(per_obs):
            if kind == "static":
                boxes[:, m] = d
                valid[:, m] = True
                continue
            for t, box in d.items():
                if 0 <= t < S:
                    boxes[t, m] = box
                    valid[t, m] = True
        return cls(lan, route, ref, boxes, valid, o)


def _shape_points(shape) -> np.ndarray:
    """Outline points of a commonroad shape in its own frame (Circle: its bounding square)."""
    name = type(shape).__name__
    if name == "Circle":
        c, r = np.asarray(shape.center, float), float(shape.radius)
        return c + r * np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], float)
    if name == "ShapeGroup":
        return np.concatenate([_shape_points(s) for s in shape.shapes])
    return np.asarray(shape.vertices, float).reshape(-1, 2)  # Rectangle, Polygon


def _local_box(shape) -> np.ndarray:
    """(5,) [cx, cy, angle, length, width] of a shape's footprint in its own frame."""
    if type(shape).__name__ == "Rectangle":
        c = np.asarray(shape.center, float)
        return np.array([c[0], c[1], float(shape.orientation), float(shape.length), float(shape.width)])
    pts = _shape_points(shape)
    o = pts.mean(0)
    (cx, cy), (w, h), ang = cv2.minAreaRect((pts - o).astype(np.float32).reshape(-1, 1, 2))
    return np.array([cx + o[0], cy + o[1], math.radians(ang), w, h])


def _place(local: np.ndarray, pos, theta: float, origin: np.ndarray) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    pos = pos - origin
    x = pos[0] + c * local[0] - s * local[1]
    y = pos[1] + s * local[0] + c * local[1]
    return np.array([x, y, _wrap(theta + local[2]), local[3], local[4]], np.float32)


def _state_pose(state):
    pos = state.position
    if not isinstance(pos, np.ndarray):  # an uncertain position given as a shape
        pos = np.asarray(getattr(pos, "center", pos), float)
    th = getattr(state, "orientation", None)
    if th is None:
        th = 0.0
    elif not isinstance(th, (int, float, np.floating, np.integer)):  # AngleInterval
        th = 0.5 * (float(th.start) + float(th.end))
    return np.asarray(pos, float).reshape(2), float(th)


def _obstacle_boxes(obs, origin: np.ndarray):
    shape = obs.obstacle_shape
    local = _local_box(shape)
    pred = getattr(obs, "prediction", None)
    if pred is None and type(obs).__name__ == "StaticObstacle":
        pos, th = _state_pose(obs.initial_state)
        return "static", _place(local, pos, th, origin)
    out = {}
    st0 = obs.initial_state
    pos, th = _state_pose(st0)
    out[int(st0.time_step)] = _place(local, pos, th, origin)
    if pred is None:
        return "dyn", out
    traj = getattr(pred, "trajectory", None)
    if traj is not None:
        for st in traj.state_list:
            pos, th = _state_pose(st)
            out[int(st.time_step)] = _place(local, pos, th, origin)
    else:  # set-based prediction: occupancy shapes are already in world coordinates
        for occ in pred.occupancy_set:
            b = _local_box(occ.shape)
            b[:2] -= origin
            out[int(occ.time_step)] = b.astype(np.float32)
    return "dyn", out


def load_commonroad(path):
    """(scenario, planning_problem_set) from a CommonRoad .xml or .xml.gz file."""
    from commonroad.common.file_reader import CommonRoadFileReader
    from commonroad.common.util import FileFormat

    path = Path(path)
    if path.suffix == ".gz":
        # commonroad-io 2024.3 accepts bytes when the format is given explicitly
        return CommonRoadFileReader(gzip.decompress(path.read_bytes()), FileFormat.XML).open()
    return CommonRoadFileReader(str(path)).open()


# --------------------------------------------------------------------------------------------
# Renderer
# --------------------------------------------------------------------------------------------
class BevRenderer:
    """Render (n_frames, size_px, size_px) uint8 BEV stacks of one :class:`BevScene`.

    The static layers (lanelets, route, reference path) are rasterised once into a
    world-aligned image at the BEV resolution covering the map bounds plus a margin of one
    window half-diagonal.  If that image would exceed ``config.max_map_px`` pixels (about a
    1.56 km x 1.56 km map for the default 16 Mpx), a square chunk of that size centred on the
    ego is rasterised instead and re-rasterised (tens of ms) whenever the window leaves it.

    Building a renderer changes no process-wide setting (OpenCV's thread count is the caller's:
    ``warp_sp.core.runtime.set_threads`` in a parent process, ``training.dataset.worker_init`` in a
    freshly spawned DataLoader worker).
    """

    def __init__(self, scene: BevScene, config: BevConfig = BevConfig()):
        if not isinstance(config, BevConfig):
            raise TypeError(f"BevRenderer: config must be a BevConfig, got {type(config).__name__}")
        self.scene, self.config = scene, config
        self._origin = scene.origin.copy()
        res = config.res
        self._res = res
        self._inv = 1.0 / res
        self._C = config.center_px
        n = config.size_px
        # moving objects: corners per step, pre-filtered to valid obstacles
        # OpenCV's polygon filler sets every pixel the polygon touches (its edges are rounded
        # outwards by ~0.5 px), which would inflate a 2 m wide car from 5.1 to ~6.5 px.  Boxes
        # are therefore shrunk by 0.5 px per side, which makes the fill equivalent to sampling
        # at pixel centres (unbiased area); a thin box still draws at least a 1 px line.
        shrunk = scene.obstacle_boxes.astype(np.float64)
        shrunk[..., 3:] = np.maximum(shrunk[..., 3:] - res, 0.05 * res)
        corners = box_corners(shrunk)  # (S, M, 4, 2)
        self._obs_corners = [corners[t][scene.obstacle_valid[t]] for t in range(scene.n_steps)]
        self._ego_local = box_corners(np.array([0.0, 0.0, 0.0, max(config.ego_length - res, 0.05 * res),
                                                max(config.ego_width - res, 0.05 * res)]))  # (4, 2)
        # static map geometry
        # (long edges are subdivided: OpenCV's fixed-point edge walker drifts by ~1 px over
        # hundreds of metres, which would make the fill depend on the raster's placement)
        self._polys = [(_subdivide(p, 10.0), config.v_lanelet) for p in scene.lanelet_polys if len(p) >= 3]
        self._polys += [(_subdivide(p, 10.0), config.v_route) for p in scene.route_polys if len(p) >= 3]
        self._poly_bbox = np.array([[*p.min(0), *p.max(0)] for p, _ in self._polys]).reshape(-1, 4)
        self._ref = _subdivide(scene.ref_path, 10.0, closed=False) if len(scene.ref_path) >= 2 else None
        self._margin = 0.5 * math.sqrt(2.0) * (n + 4) * res  # window half-diagonal + 2 px
        self._map = None  # uint8 raster; world (x, y) -> (u, v) = ((x - X0) / res, (Y0 - y) / res)
        self._X0 = self._Y0 = 0.0
        self._cover = None  # (xmin, ymin, xmax, ymax) world region where a full window fits
        self.chunked = False
        bounds = scene.map_bounds()
        if bounds is not None:
            xmin, ymin, xmax, ymax = bounds
            W = int(math.ceil((xmax - xmin + 2 * self._margin) / res)) + 1
            H = int(math.ceil((ymax - ymin + 2 * self._margin) / res)) + 1
            if W * H <= config.max_map_px:
                self._rasterise(*self._snap(xmin - self._margin, ymax + self._margin), W, H)
                self._cover = (-np.inf, -np.inf, np.inf, np.inf)  # outside the map it is all off-road
            else:
                self.chunked = True

    # ---- static map --------------------------------------------------------------------------
    def _snap(self, X0: float, Y0: float) -> tuple[float, float]:
        """Raster corners on a fixed grid (multiples of res in stored coordinates), so that
        every raster (full map or any chunk) samples the same pixel lattice."""
        r = self._res
        return math.floor(X0 / r) * r, math.ceil(Y0 / r) * r

    def _rasterise(self, X0: float, Y0: float, W: int, H: int) -> None:
        cfg, inv = self.config, self._inv
        img = np.full((H, W), cfg.v_offroad, np.uint8)
        x1, y1 = X0 + W * self._res, Y0 - H * self._res
        if len(self._polys):
            bb = self._poly_bbox
            hit = (bb[:, 2] >= X0) & (bb[:, 0] <= x1) & (bb[:, 3] >= y1) & (bb[:, 1] <= Y0)
            # lanelets first, then route lanelets (list order), each filled separately so that
            # overlapping lanelets do not cancel (fillPoly with several polygons is even-odd)
            for (p, v), h in zip(self._polys, hit):
                if h:
                    cv2.fillPoly(img, [self._to_raster(p, X0, Y0, inv)], int(v), cv2.LINE_8, _SHIFT)
        if self._ref is not None:
            cv2.polylines(img, [self._to_raster(self._ref, X0, Y0, inv)], False, int(cfg.v_refpath),
                          int(cfg.refpath_px), cv2.LINE_8, _SHIFT)
        self._map, self._X0, self._Y0 = img, X0, Y0

    @staticmethod
    def _to_raster(p: np.ndarray, X0: float, Y0: float, inv: float) -> np.ndarray:
        uv = np.empty_like(p)
        uv[:, 0] = (p[:, 0] - X0) * inv
        uv[:, 1] = (Y0 - p[:, 1]) * inv
        return np.rint(uv * _SCALE).astype(np.int32)

    def _ensure_map(self, x: float, y: float) -> None:
        if not self.chunked:
            return
        c = self._cover
        if c is not None and c[0] <= x <= c[2] and c[1] <= y <= c[3]:
            return
        side = int(math.isqrt(self.config.max_map_px))
        half = 0.5 * side * self._res
        self._rasterise(*self._snap(x - half, y + half), side, side)
        m = self._margin
        self._cover = (x - half + m, y - half + m, x + half - m, y + half - m)

    @property
    def map_image(self) -> Optional[np.ndarray]:
        """The world-aligned static raster (north up), for inspection."""
        return self._map

    # ---- transforms --------------------------------------------------------------------------
    def world_to_pixel(self, xy, pose) -> np.ndarray:
        """(..., 2) world points -> (..., 2) float [col, row] pixel coordinates in the frame of
        ``pose`` = [x, y, heading] (row = C - x_e / res, col = C - y_e / res)."""
        xy = np.asarray(xy, dtype=np.float64) - self._origin
        p = np.asarray(pose, dtype=np.float64).reshape(3)
        return self._rel_to_pixel(xy, p[0] - self._origin[0], p[1] - self._origin[1], p[2])

    def _rel_to_pixel(self, xy: np.ndarray, x: float, y: float, th: float) -> np.ndarray:
        c, s = math.cos(th), math.sin(th)
        dx, dy = xy[..., 0] - x, xy[..., 1] - y
        xe = c * dx + s * dy
        ye = -s * dx + c * dy
        return np.stack([self._C - ye * self._inv, self._C - xe * self._inv], axis=-1)

    def _fill_boxes(self, img: np.ndarray, pix: np.ndarray, value: int) -> None:
        """pix: (m, 4, 2) [col, row]; cull boxes wholly outside the image, fill the rest."""
        if len(pix) == 0:
            return
        n = self.config.size_px
        lo, hi = pix.min(1), pix.max(1)
        keep = (hi[:, 0] >= -0.5) & (lo[:, 0] <= n - 0.5) & (hi[:, 1] >= -0.5) & (lo[:, 1] <= n - 0.5)
        if not keep.any():
            return
        pts = np.rint(pix[keep] * _SCALE).astype(np.int32)
        for q in pts:
            cv2.fillConvexPoly(img, q, value, cv2.LINE_8, _SHIFT)

    # ---- rendering ---------------------------------------------------------------------------
    def render(self, step: int, ego_poses, out: Optional[np.ndarray] = None) -> np.ndarray:
        """(n_frames, size_px, size_px) uint8 BEV stack for absolute scenario step ``step``.

        ``ego_poses``: (n_frames, 3) [x, y, heading] of the ego (footprint centre) at steps
        step-(n_frames-1) .. step; all channels are drawn in the frame of ``ego_poses[-1]``.
        Channel c shows the obstacles of step max(step-(n_frames-1)+c, 0) (none if >= n_steps)."""
        cfg = self.config
        nf, n = cfg.n_frames, cfg.size_px
        poses = np.asarray(ego_poses, dtype=np.float64)
        _check(poses.shape == (nf, 3), f"BevRenderer.render: ego_poses must be ({nf}, 3), got {poses.shape}")
        _check(bool(np.isfinite(poses).all()), "BevRenderer.render: ego_poses contains NaN or inf")
        if out is None:
            out = np.empty(cfg.shape, np.uint8)
        else:
            _check(out.shape == cfg.shape and out.dtype == np.uint8 and out.flags.c_contiguous,
                   f"BevRenderer.render: out must be a C-contiguous uint8 array of shape {cfg.shape}")
        poses = poses.copy()
        poses[:, :2] -= self._origin  # work in stored (origin-relative) coordinates
        x, y, th = poses[-1]
        self._ensure_map(x, y)
        base = out[0]
        if self._map is None:
            base.fill(cfg.v_offroad)
        else:
            c, s, C, inv = math.cos(th), math.sin(th), self._C, self._inv
            u0 = (x - self._X0) * inv + (c - s) * C
            v0 = (self._Y0 - y) * inv - (s + c) * C
            M = np.array([[s, -c, u0], [c, s, v0]], np.float64)
            cv2.warpAffine(self._map, M, (n, n), dst=base, flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=int(cfg.v_offroad))
        for k in range(1, nf):
            out[k] = base
        # ego footprints, then obstacles (all in the current ego frame)
        ce, se = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        L = self._ego_local
        ego_world = np.stack([poses[:, None, 0] + ce[:, None] * L[:, 0] - se[:, None] * L[:, 1],
                              poses[:, None, 1] + se[:, None] * L[:, 0] + ce[:, None] * L[:, 1]], axis=-1)
        ego_pix = self._rel_to_pixel(ego_world, x, y, th)  # (nf, 4, 2)
        S = self.scene.n_steps
        for k in range(nf):
            img = out[k]
            self._fill_boxes(img, ego_pix[k:k + 1], int(cfg.v_ego))
            t = max(step - (nf - 1) + k, 0)
            if t < S:
                oc = self._obs_corners[t]
                if len(oc):
                    self._fill_boxes(img, self._rel_to_pixel(oc, x, y, th), int(cfg.v_obstacle))
        return out

    def render_batch(self, steps: Sequence[int], ego_pose_stacks, out: Optional[np.ndarray] = None) -> np.ndarray:
        """(B, n_frames, size_px, size_px) uint8 for B (step, (n_frames, 3) poses) pairs."""
        stacks = np.asarray(ego_pose_stacks, dtype=np.float64)
        steps = list(steps)
        _check(len(stacks) == len(steps), "BevRenderer.render_batch: steps and ego_pose_stacks differ in length")
        if out is None:
            out = np.empty((len(steps),) + self.config.shape, np.uint8)
        for i, (t, p) in enumerate(zip(steps, stacks)):
            self.render(int(t), p, out[i])
        return out
