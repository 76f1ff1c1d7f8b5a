"""Built scenes cached as compact arrays: the closed loop without CommonRoad or shapely.

Building a scene (``warp_sp.scenes.scenario.build_scene``: CommonRoad parsing, routing, the reference
path, the resampled predictions) needs commonroad-io and commonroad-route-planner, which the GPU
machine lacks, and about 0.75 s per file.  ``save_scene`` stores what the closed loop, the
planners and the expert recorder read from a built scene; ``load_scene`` gives it back as a
``CachedScene``, which needs only numpy (and OpenCV for its BEV renderer):

* the reference path table, the obstacle prediction (centres, headings, presence per step,
  sizes, ids), the initial Frenet state and pose, the target speed, the time budget and time
  bases, the route end;
* the CommonRoad goal as arrays (``GoalArrays``: time-step, velocity and orientation intervals
  and the position shapes: rectangles and polygons as vertex rings, circles, shape groups,
  lanelet-based goals as the lanelet polygons CommonRoad makes of them);
* the lanelet outlines near the route, for the off-road check;
* the BEV map arrays of ``warp_sp.scenes.bev.BevScene`` (the obstacle boxes are derived from the
  prediction on load, exactly as ``BevScene.from_commonroad(..., prediction=...)`` does).

``CachedScene`` has the scene attributes the Episode, the planners and the recorder use, and
numpy versions of the closed loop's independent checks as methods (``collides``,
``min_obstacle_distance``, ``off_road``, ``is_goal_reached``, ``reached_path_end``);
``warp_sp.sim.closed_loop`` calls these methods when the scene has them.

Precision (``CacheConfig.precision``):

* ``"exact"``: every float64 array bit for bit; a run on the loaded scene is identical to a run
  on the built one.
* ``"compact"`` (default): float64 arrays quantised (path x / y 1e-5 m, headings and curvature
  1e-7, obstacle centres 1e-4 m, obstacle headings 1e-6 rad, lanelet outlines 1e-4 m), delta
  coded, byte-shuffled and xz-compressed; the initial state and pose, the goal and all scalars
  stay exact.  The errors are far below the recordings' own accuracy, but the evaluator's float32
  inputs can change in the last bit, so a run can differ from the built scene's in rare near-ties.

File format (one ``.npz`` per scene, two members): ``header`` (JSON as uint8: format version,
code key, source SHA-1, library versions, scalars, the array table) and ``payload`` (the arrays'
bytes, xz-compressed).  A cache folder holds ``<scenario_id>.npz`` files and ``index.json``
(one entry per scenario, skipped ones with their reason).  An entry is rebuilt when its source
file's SHA-1, the code key (a hash of the scene-building code: ``CODE_FILES``, ``CODE_CONTAINERS``, ``CODE_PARAMS``) or the library
versions change; ``load_scene`` refuses an entry written by other scene code.

CLI: ``python tools/scene_cache.py build|pack|export-bev|info``.
"""
from __future__ import annotations

import hashlib
import io
import json
import lzma
import math
import os
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional, Sequence, Union

import numpy as np

from ..core.containers import EgoState, ObstaclePrediction, PlanningProblem, ReferencePath
from .geometry import LaneletArea, boxes_overlap, min_center_distance, rect_corners, rect_distance, ring_of_bounds
from .goal import GoalArrays, GoalShapeError, step_windows

FORMAT_VERSION = 3  # 2: the drivable corridor (ReferencePath.d_left / d_right); 3: s_map_end, goal_reason
#: files whose content decides what a built scene contains (their hash is the cache's code key);
#: a change of what this module stores or how it encodes it bumps FORMAT_VERSION instead
CODE_FILES = ("warp_sp/scenes/scenario.py", "warp_sp/core/refpath.py", "warp_sp/scenes/bev.py", "warp_sp/scenes/corridor.py")
#: the containers a scene is made of (hashed by source, so that a change to another container of
#: warp_sp.core.containers, such as the evaluator's results, keeps the built scenes)
CODE_CONTAINERS = ("ReferencePath", "EgoState", "ObstaclePrediction", "PlanningProblem", "ROAD_COLUMNS",
                   "CORRIDOR_NONE")
#: what the scene code takes from warp_sp.core.params (hashed by source or value, so that a change
#: elsewhere in params.py, such as a cost weight, does not invalidate the built scenes)
CODE_PARAMS = ("adaptive_top_speed", "sampling_box", "SamplingGrid", "SAMPLING_BOX", "SPEED_MARGIN", "SPEED_CAP")
#: libraries whose version changes a built scene (checked where they are installed: at build time)
LIBRARIES = ("commonroad-io", "commonroad-route-planner", "scipy", "numpy")
PRECISIONS = ("compact", "exact")
from ..core.paths import CHECKOUT as _PKG_ROOT  # noqa: E402

PathLike = Union[str, os.PathLike]


class CacheError(ValueError):
    """A cache file or folder cannot be used; the message names it."""


@dataclass(frozen=True)
class CacheConfig:
    """How scenes are stored.

    precision: "compact" (quantised float64 arrays, see the module docstring) or "exact".
    offroad_margin_m: lanelets whose outline comes within this distance of the reference path
      are kept for the off-road check (the ego stays within |d| <= ~2 m of the path plus its
      half diagonal, so 20 m loses nothing)."""

    precision: str = "compact"
    offroad_margin_m: float = 20.0

    def __post_init__(self) -> None:
        if self.precision not in PRECISIONS:
            raise ValueError(f"CacheConfig.precision must be one of {PRECISIONS}, got {self.precision!r}")
        if not (math.isfinite(self.offroad_margin_m) and self.offroad_margin_m > 0):
            raise ValueError("CacheConfig.offroad_margin_m must be a finite number > 0")


#: quantum [unit of the array] and delta order per float64 array in "compact" precision
_QUANTA = {"path_x": (1e-5, 2), "path_y": (1e-5, 2), "path_theta": (1e-7, 2), "path_kappa": (1e-7, 2),
           "path_dkappa": (1e-6, 1), "path_s": (1e-6, 2), "obs_center": (1e-4, 2), "obs_heading": (1e-5, 1),
           "offroad_left": (1e-4, 1), "offroad_right": (1e-4, 1)}


def code_key() -> str:
    """SHA-1 (16 hex digits) of the scene-building code (``CODE_FILES``, the ``CODE_CONTAINERS`` of
    warp_sp.core.containers, the ``CODE_PARAMS`` of warp_sp.core.params) of this checkout."""
    import inspect

    from ..core import containers

    from ..core import params

    h = hashlib.sha1()
    for rel in CODE_FILES:
        p = _PKG_ROOT / rel
        h.update(rel.encode())
        h.update(p.read_bytes() if p.is_file() else b"<missing>")
    for name in CODE_CONTAINERS:
        obj = getattr(containers, name)
        h.update(f"containers.{name}".encode())
        h.update((inspect.getsource(obj) if isinstance(obj, type) else repr(obj)).encode())
    for name in CODE_PARAMS:
        obj = getattr(params, name)
        h.update(f"params.{name}".encode())
        h.update((inspect.getsource(obj) if callable(obj) else repr(obj)).encode())
    return h.hexdigest()[:16]


def library_versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version
    out = {}
    for name in LIBRARIES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def file_sha1(path: PathLike) -> str:
    return hashlib.sha1(Path(path).read_bytes()).hexdigest()


# ---------------------------------------------------------------------------------------------
# array codec: a scene is one JSON header + one compressed byte payload
# ---------------------------------------------------------------------------------------------
def _small_int(i: np.ndarray) -> np.ndarray:
    lo, hi = (int(i.min()), int(i.max())) if i.size else (0, 0)
    for dt in (np.int8, np.int16, np.int32):
        info = np.iinfo(dt)
        if info.min <= lo and hi <= info.max:
            return i.astype(dt)
    return i.astype(np.int64)


class _Writer:
    def __init__(self, precision: str):
        self.precision = precision
        self.table: dict = {}
        self.parts: list = []
        self.offset = 0

    def _raw(self, name: str, a: np.ndarray, **info) -> None:
        a = np.ascontiguousarray(a)
        if a.dtype.byteorder == ">":
            a = a.astype(a.dtype.newbyteorder("<"))
        b = a.tobytes()
        if a.dtype.itemsize > 1 and a.size > 1:  # byte shuffle: plane k holds byte k of every element
            b = np.frombuffer(b, np.uint8).reshape(-1, a.dtype.itemsize).T.tobytes()
            info["shuffle"] = True
        self.table[name] = {"dtype": a.dtype.str, "shape": list(a.shape), "offset": self.offset, "nbytes": len(b),
                            **info}
        self.parts.append(b)
        self.offset += len(b)

    def array(self, name: str, a) -> None:
        """Stored exactly (any dtype)."""
        self._raw(name, np.asarray(a))

    def floats(self, name: str, a, key: Optional[str] = None) -> None:
        """A float64 array: exact, or quantised + delta coded in "compact" precision."""
        a = np.asarray(a, dtype=np.float64)
        q = _QUANTA.get(key or name) if self.precision == "compact" else None
        if q is None or a.size == 0:
            self._raw(name, a)
            return
        quantum, order = q
        r = np.rint(a / quantum)
        if not (np.isfinite(r).all() and (np.abs(r) < 2.0 ** 62).all()):
            self._raw(name, a)  # out of the quantiser's range: keep exact
            return
        i = (r.T if r.ndim == 2 else r).astype(np.int64).reshape(-1)  # (K, 2): x column, then y column
        for _ in range(order):
            i = np.diff(i, prepend=np.int64(0))
        self._raw(name, _small_int(i), quantum=quantum, order=order, fshape=list(a.shape))

    def finish(self) -> bytes:
        return lzma.compress(b"".join(self.parts), preset=9 | lzma.PRESET_EXTREME)


class _Reader:
    def __init__(self, table: dict, payload: bytes, name: str):
        self.table = table
        self.payload = payload
        self.name = name

    def __contains__(self, key: str) -> bool:
        return key in self.table

    def get(self, key: str) -> np.ndarray:
        e = self.table.get(key)
        if e is None:
            raise CacheError(f"{self.name}: array {key!r} missing")
        b = self.payload[e["offset"]: e["offset"] + e["nbytes"]]
        dt = np.dtype(e["dtype"])
        if e.get("shuffle"):
            b = np.frombuffer(b, np.uint8).reshape(dt.itemsize, -1).T.tobytes()
        a = np.frombuffer(b, dtype=dt).reshape(e["shape"]).copy()
        if "quantum" in e:
            i = a.astype(np.int64)
            for _ in range(int(e["order"])):
                i = np.cumsum(i)
            shape = e["fshape"]
            a = i * float(e["quantum"])
            a = a.reshape(shape[::-1]).T.copy() if len(shape) == 2 else a.reshape(shape)
        return a


# ---------------------------------------------------------------------------------------------
# the cached scene
# ---------------------------------------------------------------------------------------------
class CachedScene:
    """A planner-ready scene loaded from the cache (the attributes of ``warp_sp.scenes.scenario.Scene``
    that the closed loop, the planners and the recorder use, without the CommonRoad objects).

    Checks (numpy only; ``warp_sp.sim.closed_loop`` calls them instead of the module functions):
    ``collides`` / ``min_obstacle_distance`` (exact oriented rectangles), ``off_road`` (footprint
    against the lanelet outlines), ``is_goal_reached`` (``GoalArrays``), ``reached_path_end``."""

    def __init__(self, *, scenario_id: str, path: ReferencePath, obstacles: ObstaclePrediction,
                 initial_state: EgoState, initial_pose: tuple, v_target: float, n_steps: int, t_start: int,
                 dt: float, dt_source: float, dt_header: float, capped: bool, s_route_end: float,
                 path_length_m: float, goal: GoalArrays, goal_reachable: Optional[bool],
                 route_lanelet_ids: list, goal_lanelet_ids: list, ego_duplicate_ids: list,
                 offroad_bounds: list, bev_arrays: Optional[dict], origin, source: str = "", source_sha1: str = "",
                 precision: str = "exact", meta: Optional[dict] = None, s_map_end: float = math.inf,
                 goal_reason: str = ""):
        self.scenario_id = scenario_id
        self.path = path
        self.obstacles = obstacles
        self.initial_state = initial_state
        self.initial_pose = tuple(float(v) for v in initial_pose)
        self.v_target = float(v_target)
        self.n_steps = int(n_steps)
        self.t_start = int(t_start)
        self.dt = float(dt)
        self.dt_source = float(dt_source)
        self.dt_header = float(dt_header)
        self.capped = bool(capped)
        self.s_route_end = float(s_route_end)
        self.s_map_end = float(s_map_end)
        self.path_length_m = float(path_length_m)
        self.goal = goal
        self.goal_reachable = goal_reachable
        self.goal_reason = str(goal_reason)
        self.route_lanelet_ids = list(route_lanelet_ids)
        self.goal_lanelet_ids = list(goal_lanelet_ids)
        self.ego_duplicate_ids = list(ego_duplicate_ids)
        self.offroad_bounds = [(np.asarray(lb, dtype=np.float64).reshape(-1, 2),
                                np.asarray(rb, dtype=np.float64).reshape(-1, 2)) for lb, rb in offroad_bounds]
        self.offroad_rings = [ring_of_bounds(lb, rb) for lb, rb in self.offroad_bounds]
        self.lanelet_area = LaneletArea(self.offroad_rings)
        self._step_boxes: tuple = (None, None, None)  # (step, boxes (k, 5), half diagonals (k,))
        self.bev_arrays = bev_arrays  # BevScene.to_arrays() without the obstacle boxes (None: dropped)
        self.origin = np.asarray(origin, dtype=np.float64).reshape(2)  # [m] world position of the stored (0, 0)
        self.source = source
        self.source_sha1 = source_sha1
        self.precision = precision
        self.meta = meta or {}
        self._bev = None
        self._ob_boxes = None

    # -- Scene interface -------------------------------------------------------------------------
    def problem(self, ego: EgoState, t0: int) -> PlanningProblem:
        return PlanningProblem(path=self.path, obstacles=self.obstacles, ego=ego, v_target=float(self.v_target),
                               t0=int(t0))

    @property
    def n_obstacles(self) -> int:
        return self.obstacles.n_obstacles

    @property
    def bev_scene(self):
        """The ``warp_sp.scenes.bev.BevScene`` (map arrays + the prediction's boxes), built on first use."""
        if self._bev is None:
            from .bev import BevScene

            if self.bev_arrays is None:
                raise CacheError(f"{self.scenario_id}: this cache entry was packed without its BEV arrays "
                                 f"(pack --drop-bev); use the full cache")

            boxes = BevScene.from_prediction([], [], np.zeros((0, 2)), self.obstacles, origin=self.origin)
            self._bev = BevScene.from_arrays({**self.bev_arrays, "obstacle_boxes": boxes.obstacle_boxes,
                                              "obstacle_valid": boxes.obstacle_valid})
        return self._bev

    # -- checks ----------------------------------------------------------------------------------
    def _boxes_at(self, step: int) -> tuple:
        """(boxes (k, 5) [x, y, heading, length, width], half diagonals (k,)) of the obstacles present
        at ``step`` (the last step's are kept: the closed loop checks one step several times)."""
        if self._step_boxes[0] == step:
            return self._step_boxes[1:]
        ob = self.obstacles
        if step < 0 or step >= ob.n_steps:
            b = np.zeros((0, 5))
        else:
            idx = np.nonzero(ob.valid[step])[0]
            b = np.empty((len(idx), 5))
            b[:, :2] = ob.center[step, idx]
            b[:, 2] = ob.heading[step, idx]
            b[:, 3] = ob.length[idx]
            b[:, 4] = ob.width[idx]
        r = 0.5 * np.hypot(b[:, 3], b[:, 4])
        self._step_boxes = (step, b, r)
        return b, r

    def collides(self, x: float, y: float, heading: float, step: int, ego_length: float, ego_width: float) -> bool:
        b, r = self._boxes_at(step)
        if len(b) == 0:
            return False
        reach = r + 0.5 * math.hypot(ego_length, ego_width)  # bounding circles first
        near = (b[:, 0] - x) ** 2 + (b[:, 1] - y) ** 2 <= reach * reach * (1 + 1e-9) + 1e-9
        if not near.any():
            return False
        return bool(boxes_overlap(np.array([x, y, heading, ego_length, ego_width]), b[near]).any())

    def min_obstacle_distance(self, x: float, y: float, heading: float, step: int, ego_length: float,
                              ego_width: float) -> float:
        b, r = self._boxes_at(step)
        if len(b) == 0:
            return float("inf")
        cd = np.hypot(b[:, 0] - x, b[:, 1] - y)  # the rectangle distance lies in [cd - r_ego - r, cd]
        near = cd - r - 0.5 * math.hypot(ego_length, ego_width) <= cd.min() + 1e-9
        return float(rect_distance(np.array([x, y, heading, ego_length, ego_width]), b[near]).min())

    def off_road(self, x: float, y: float, heading: float, ego_length: float, ego_width: float) -> bool:
        return self.lanelet_area.off_road(rect_corners(x, y, heading, ego_length, ego_width))

    def is_goal_reached(self, x: float, y: float, heading: float, speed: float, step: int) -> bool:
        """As ``warp_sp.scenes.scenario.is_goal_reached``: the step in the file's time base, the heading
        wrapped to (-pi, pi] and shifted by +-2 pi."""
        ts = step * self.dt / self.dt_source
        if abs(ts - round(ts)) < 1e-6:
            ts = int(round(ts))
        if not self.goal.time_ok(ts):  # CommonRoad tests the time step first
            return False
        h = (heading + math.pi) % (2 * math.pi) - math.pi
        for hh in (h, h + 2 * math.pi, h - 2 * math.pi):
            if self.goal.is_reached(float(x), float(y), float(hh), float(speed), ts):
                return True
        return False

    def reached_path_end(self, s: float, tol: Optional[float] = None) -> bool:
        from .scenario import PATH_END_TOL
        return bool(s >= self.s_route_end - (PATH_END_TOL if tol is None else tol))

    def min_center_distance(self, x: float, y: float, step: int) -> float:
        return min_center_distance(self.obstacles, x, y, step)

    def goal_windows(self) -> list:
        """The goal states' time windows in 0.1 s steps (``warp_sp.scenes.goal.step_windows``)."""
        return step_windows(self.goal.time_intervals(), self.dt, self.dt_source)

    def goal_speeds(self) -> list:
        """The goal states' speed intervals [(v_lo, v_hi)] [m/s] (None where a state has none)."""
        return [None if math.isnan(v_lo) else (float(v_lo), float(v_hi)) for v_lo, v_hi in self.goal.intervals[:, 2:4]]

    @property
    def has_bev(self) -> bool:
        """Whether the entry carries its BEV map arrays (a chunk packed with ``--drop-bev`` does not)."""
        return self.bev_arrays is not None

    @property
    def bev_origin(self) -> np.ndarray:
        """[m] world position of the BEV map's (0, 0)."""
        return self.origin

    def __repr__(self) -> str:
        return (f"CachedScene({self.scenario_id!r}, steps {self.t_start}..{self.n_steps}, "
                f"{self.n_obstacles} obstacles, {self.precision})")


# ---------------------------------------------------------------------------------------------
# scene -> arrays -> scene
# ---------------------------------------------------------------------------------------------
def _lanelet_bounds(scene, margin: float) -> list:
    """World (left, right) bound vertices of the lanelets within ``margin`` of the reference path
    (bounding-box test against path points every ~1 m).  The outline of a lanelet is the left bound
    followed by the reversed right bound (``ring_of_bounds``)."""
    net = scene.scenario.lanelet_network
    pts = scene.path.xy[:: max(int(round(1.0 / scene.path.ds)), 1)]
    out = []
    for ll in net.lanelets:
        left = np.asarray(ll.left_vertices, dtype=np.float64).reshape(-1, 2)
        right = np.asarray(ll.right_vertices, dtype=np.float64).reshape(-1, 2)
        both = np.vstack([left, right])
        lo, hi = both.min(0) - margin, both.max(0) + margin
        if np.any((pts[:, 0] >= lo[0]) & (pts[:, 0] <= hi[0]) & (pts[:, 1] >= lo[1]) & (pts[:, 1] <= hi[1])):
            out.append((left, right))
    return out


def _pack_polys(polys: list) -> tuple:
    offs = np.zeros(len(polys) + 1, np.int64)
    if polys:
        offs[1:] = np.cumsum([len(p) for p in polys])
    return (np.concatenate(polys) if polys else np.zeros((0, 2))), offs


def _unpack_polys(xy: np.ndarray, offs: np.ndarray) -> list:
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    return [xy[a:b] for a, b in zip(offs[:-1], offs[1:])]


def _goal_reachable_of(scene) -> Optional[bool]:
    """The scene's ``goal_reachable`` flag, computed (``warp_sp.scenes.scenario.goal_reachable``) where
    the scene was built without it."""
    v = scene.goal_reachable
    if v is None:
        from .scenario import goal_reachable
        v = goal_reachable(scene)[0]
    return None if v is None else bool(v)


def cache_scene(scene, config: CacheConfig = CacheConfig()) -> CachedScene:
    """A ``CachedScene`` of a built ``warp_sp.scenes.scenario.Scene`` (CommonRoad needed), as ``save_scene``
    would store it (so that a saved and reloaded scene equals it; "compact" quantises here)."""
    buf = io.BytesIO()
    _write(buf, scene, config)
    buf.seek(0)
    return _read(buf, "<memory>", None)


def _write(f, scene, config: CacheConfig, source_sha1: str = "", drop_bev: bool = False) -> None:
    if isinstance(scene, CachedScene):
        goal, bounds, bev_arrays, origin = scene.goal, scene.offroad_bounds, scene.bev_arrays, scene.origin
        goal_reachable = scene.goal_reachable
        source_sha1 = source_sha1 or scene.source_sha1
        libs = scene.meta.get("libraries", {})
        key = scene.meta.get("code_key", code_key())
    else:
        try:
            goal = GoalArrays.from_commonroad(scene.goal)
        except GoalShapeError as e:
            raise CacheError(str(e)) from None
        bounds = _lanelet_bounds(scene, config.offroad_margin_m)
        bs = scene.bev_scene
        bev_arrays = {k: v for k, v in bs.to_arrays().items() if k not in ("obstacle_boxes", "obstacle_valid")}
        origin = bev_arrays["origin"]
        goal_reachable = _goal_reachable_of(scene)
        libs = library_versions()
        key = code_key()
    w = _Writer(config.precision)
    p = scene.path
    uniform = bool(np.array_equal(p.s, np.arange(len(p.s)) * p.ds))
    if not uniform:
        w.floats("path_s", p.s)
    for k in ("x", "y", "theta", "kappa", "dkappa"):
        w.floats(f"path_{k}", getattr(p, k))
    for k in ("d_left", "d_right"):  # the corridor, stored as float32 (inf where unconstrained)
        w.array(f"path_{k}", np.asarray(getattr(p, k), dtype=np.float32))
    ob = scene.obstacles
    v = ob.valid
    vt = v.T  # obstacle-major: each obstacle's steps are consecutive (small deltas)
    zeros_elsewhere = not (ob.center[~v].any() or ob.heading[~v].any())
    w.array("obs_valid", np.packbits(vt.reshape(-1)))
    if zeros_elsewhere:
        w.floats("obs_center", ob.center.transpose(1, 0, 2)[vt])
        w.floats("obs_heading", ob.heading.T[vt])
    else:
        w.floats("obs_center_full", ob.center, key="obs_center")
        w.floats("obs_heading_full", ob.heading, key="obs_heading")
    w.array("obs_length", ob.length)
    w.array("obs_width", ob.width)
    if ob.ids is not None:
        w.array("obs_ids", np.asarray(ob.ids, np.int64))
    w.array("initial_state", scene.initial_state.as_array())
    w.array("initial_pose", np.asarray(scene.initial_pose, np.float64))
    w.array("goal_intervals", goal.intervals)
    w.array("goal_ring_xy", goal.ring_xy)
    w.array("goal_ring_offsets", goal.ring_offsets)
    w.array("goal_ring_state", goal.ring_state)
    w.array("goal_circles", goal.circles)
    w.array("goal_has_position", goal.has_position)
    o = np.asarray(origin, np.float64)
    w.array("origin", o)
    for j, side in enumerate(("left", "right")):  # bounds shared by neighbouring lanelets repeat exactly
        xy, offs = _pack_polys([b[j] - o for b in bounds])
        w.floats(f"offroad_{side}", xy)
        w.array(f"offroad_{side}_offsets", offs)
    if bev_arrays is not None and not drop_bev:
        for k, a in bev_arrays.items():
            if k != "origin":
                w.array(f"bev_{k}", a)
    header = {
        "format": FORMAT_VERSION, "code_key": key, "precision": config.precision,
        "offroad_margin_m": config.offroad_margin_m, "source": Path(getattr(scene, "source", "") or "").name,
        "source_sha1": source_sha1, "libraries": libs, "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "scenario_id": scene.scenario_id, "path_ds": float(p.ds), "path_n": int(len(p.s)), "path_uniform": uniform,
        "obs_shape": [int(ob.n_steps), int(ob.n_obstacles)], "obs_zeros_elsewhere": bool(zeros_elsewhere),
        "v_target": float(scene.v_target), "n_steps": int(scene.n_steps), "t_start": int(scene.t_start),
        "dt": float(scene.dt), "dt_source": float(scene.dt_source), "dt_header": float(getattr(scene, "dt_header", scene.dt_source)),
        "capped": bool(scene.capped), "s_route_end": float(scene.s_route_end),
        "path_length_m": float(getattr(scene, "path_length_m", 0.0)), "goal_reachable": goal_reachable,
        "goal_reason": str(getattr(scene, "goal_reason", "")),
        "s_map_end": None if not math.isfinite(scene.s_map_end) else float(scene.s_map_end),
        "route_lanelet_ids": [int(i) for i in getattr(scene, "route_lanelet_ids", [])],
        "goal_lanelet_ids": [int(i) for i in getattr(scene, "goal_lanelet_ids", [])],
        "ego_duplicate_ids": [int(i) for i in getattr(scene, "ego_duplicate_ids", [])],
        "arrays": w.table,
    }
    payload = w.finish()
    np.savez(f, header=np.frombuffer(zlib.compress(json.dumps(header).encode(), 9), np.uint8),
             payload=np.frombuffer(payload, np.uint8))


def save_scene(scene, path: PathLike, config: CacheConfig = CacheConfig(), source_sha1: Optional[str] = None,
               drop_bev: bool = False) -> int:
    """Write a built ``Scene`` (or a ``CachedScene``) to ``path`` (.npz); returns the file size [B].

    source_sha1: SHA-1 of the scenario file (default: computed from ``scene.source``).
    drop_bev: leave out the BEV map arrays (the expert recorder on the GPU does not render BEVs;
      ``export_bev`` writes the dataset's scenes/ from the full cache)."""
    path = Path(path)
    if source_sha1 is None:
        src = getattr(scene, "source", "")
        source_sha1 = file_sha1(src) if (src and Path(src).is_file()) else getattr(scene, "source_sha1", "")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        _write(f, scene, config, source_sha1, drop_bev)
    os.replace(tmp, path)
    return path.stat().st_size


def read_header(path: PathLike) -> dict:
    """The JSON header of a cache file (format, code key, source SHA-1, ...)."""
    try:
        with np.load(path) as d:
            return json.loads(zlib.decompress(bytes(d["header"])).decode())
    except (OSError, ValueError, KeyError, json.JSONDecodeError, zlib.error) as e:
        raise CacheError(f"{path}: not a scene cache file ({type(e).__name__}: {e})") from None


def load_scene(path: PathLike, code: Optional[str] = "current") -> CachedScene:
    """Load a cache file.  Raises CacheError (naming the file) for another format version, or, unless
    ``code`` is None, for an entry written by other scene code than ``code`` ("current": this
    checkout's ``code_key()``)."""
    try:
        with open(path, "rb") as f:
            return _read(f, str(path), code_key() if code == "current" else code)
    except OSError as e:
        raise CacheError(f"{path}: cannot read ({e})") from None


def _read(f, name: str, code: Optional[str]) -> CachedScene:
    try:
        with np.load(f) as d:
            header = json.loads(zlib.decompress(bytes(d["header"])).decode())
            payload = lzma.decompress(bytes(d["payload"]))
    except (OSError, ValueError, KeyError, lzma.LZMAError, json.JSONDecodeError, zlib.error) as e:
        raise CacheError(f"{name}: not a scene cache file ({type(e).__name__}: {e})") from None
    if header.get("format") != FORMAT_VERSION:
        raise CacheError(f"{name}: cache format {header.get('format')} (this code reads {FORMAT_VERSION}); rebuild it")
    if code is not None and header.get("code_key") != code:
        raise CacheError(f"{name}: built by other scene code (key {header.get('code_key')}, this checkout {code}); "
                         f"rebuild the cache (python tools/scene_cache.py build ...)")
    r = _Reader(header["arrays"], payload, name)
    ds, n = float(header["path_ds"]), int(header["path_n"])
    s = np.arange(n) * ds if header["path_uniform"] else r.get("path_s")
    path = ReferencePath(s=s, x=r.get("path_x"), y=r.get("path_y"), theta=r.get("path_theta"),
                         kappa=r.get("path_kappa"), dkappa=r.get("path_dkappa"), ds=ds,
                         d_left=r.get("path_d_left").astype(np.float64), d_right=r.get("path_d_right").astype(np.float64))
    S, M = header["obs_shape"]
    vt = np.unpackbits(r.get("obs_valid"))[: S * M].astype(bool).reshape(M, S)
    if header["obs_zeros_elsewhere"]:
        c = np.zeros((M, S, 2))
        h = np.zeros((M, S))
        c[vt] = r.get("obs_center").reshape(-1, 2)
        h[vt] = r.get("obs_heading").reshape(-1)
        center, heading = c.transpose(1, 0, 2), h.T
    else:
        center, heading = r.get("obs_center_full"), r.get("obs_heading_full")
    obstacles = ObstaclePrediction(np.ascontiguousarray(center), np.ascontiguousarray(heading),
                                   np.ascontiguousarray(vt.T), r.get("obs_length"), r.get("obs_width"),
                                   r.get("obs_ids") if "obs_ids" in r else None)
    goal = GoalArrays(r.get("goal_intervals"), r.get("goal_ring_xy"), r.get("goal_ring_offsets"),
                      r.get("goal_ring_state"), r.get("goal_circles"), r.get("goal_has_position"))
    o = r.get("origin")
    bev = {k[len("bev_"):]: r.get(k) for k in header["arrays"] if k.startswith("bev_")}
    bev = {**bev, "origin": o} if bev else None
    lefts = _unpack_polys(r.get("offroad_left"), r.get("offroad_left_offsets"))
    rights = _unpack_polys(r.get("offroad_right"), r.get("offroad_right_offsets"))
    bounds = [(lb + o, rb + o) for lb, rb in zip(lefts, rights)]
    pose = r.get("initial_pose")
    return CachedScene(
        scenario_id=header["scenario_id"], path=path, obstacles=obstacles,
        initial_state=EgoState.from_array(r.get("initial_state")), initial_pose=tuple(float(v) for v in pose),
        v_target=header["v_target"], n_steps=header["n_steps"], t_start=header["t_start"], dt=header["dt"],
        dt_source=header["dt_source"], dt_header=header["dt_header"], capped=header["capped"],
        s_route_end=header["s_route_end"], path_length_m=header["path_length_m"], goal=goal,
        goal_reachable=header["goal_reachable"], route_lanelet_ids=header["route_lanelet_ids"],
        goal_lanelet_ids=header["goal_lanelet_ids"], ego_duplicate_ids=header["ego_duplicate_ids"],
        offroad_bounds=bounds, bev_arrays=bev, origin=o, source=header["source"], source_sha1=header["source_sha1"],
        precision=header["precision"], meta={k: header[k] for k in ("code_key", "libraries", "created", "format")},
        s_map_end=math.inf if header["s_map_end"] is None else header["s_map_end"], goal_reason=header["goal_reason"])


# ---------------------------------------------------------------------------------------------
# cache folders
# ---------------------------------------------------------------------------------------------
INDEX = "index.json"


class SceneCache:
    """A cache folder: ``index.json`` + ``<scenario_id>.npz`` per built scene.

    ``index.json``: {"format", "code_key", "precision", "entries": {scenario_id: {"file", "status"
    ("ok" | "skipped"), "reason", "bytes", "source_sha1", "split"}}}."""

    def __init__(self, folder: PathLike, code: Optional[str] = "current"):
        self.folder = Path(folder)
        ip = self.folder / INDEX
        if not ip.is_file():
            raise CacheError(f"{self.folder}: no {INDEX} (not a scene cache folder)")
        try:
            self.index = json.loads(ip.read_text(encoding="utf-8"))
        except json.JSONDecodeError as e:
            raise CacheError(f"{ip}: invalid JSON ({e})") from None
        if self.index.get("format") != FORMAT_VERSION:
            raise CacheError(f"{self.folder}: cache format {self.index.get('format')} (this code reads "
                             f"{FORMAT_VERSION}); rebuild it")
        self.code = code_key() if code == "current" else code
        if self.code is not None and self.index.get("code_key") != self.code:
            raise CacheError(f"{self.folder}: built by other scene code (key {self.index.get('code_key')}, this "
                             f"checkout {self.code}); rebuild the cache (python tools/scene_cache.py build ...)")
        self.entries: dict = self.index.get("entries", {})

    @property
    def ids(self) -> list:
        return sorted(self.entries)

    def __contains__(self, sid: str) -> bool:
        return sid in self.entries

    def __len__(self) -> int:
        return len(self.entries)

    def load(self, sid: str) -> CachedScene:
        """The cached scene; raises ``warp_sp.scenes.scenario.ScenarioError`` with the build's reason for a
        scenario that was skipped when the cache was built, CacheError for an unknown id."""
        e = self.entries.get(sid)
        if e is None:
            raise CacheError(f"{self.folder}: no entry for scenario {sid!r}")
        if e.get("status") != "ok":
            from .scenario import ScenarioError
            raise ScenarioError(e.get("reason", "skipped when the cache was built"))
        return load_scene(self.folder / e["file"], code=self.code)

    def nbytes(self) -> int:
        return sum(int(e.get("bytes", 0)) for e in self.entries.values())


def _write_index(folder: Path, entries: dict, precision: str) -> None:
    idx = {"format": FORMAT_VERSION, "code_key": code_key(), "precision": precision, "libraries": library_versions(),
           "updated": time.strftime("%Y-%m-%dT%H:%M:%S"), "entries": dict(sorted(entries.items()))}
    tmp = folder / (INDEX + ".tmp")
    tmp.write_text(json.dumps(idx, indent=1), encoding="utf-8")
    os.replace(tmp, folder / INDEX)


def entry_is_fresh(folder: Path, entry: Optional[dict], source: PathLike, precision: str,
                   sha1: Optional[str] = None) -> bool:
    """Whether a cache entry still matches its source file, this checkout's scene code, the
    installed libraries and the precision."""
    if not entry:
        return False
    sha1 = sha1 or file_sha1(source)
    if entry.get("source_sha1") != sha1 or entry.get("code_key") != code_key() or \
            entry.get("precision") != precision or entry.get("libraries") != library_versions():
        return False
    return entry.get("status") != "ok" or (folder / entry["file"]).is_file()


def _build_one(args):
    src, folder, config = args
    from .scenario import build_scene, scenario_id_of

    sid = scenario_id_of(src)
    t = time.perf_counter()
    sha1 = file_sha1(src)
    base = {"source": Path(src).name, "source_sha1": sha1, "code_key": code_key(), "precision": config.precision,
            "libraries": library_versions()}
    try:
        scene = build_scene(src)
        nbytes = save_scene(scene, Path(folder) / f"{sid}.npz", config, source_sha1=sha1)
    except Exception as e:  # noqa: BLE001 - a file that cannot be built is an index entry, never fatal
        msg = str(e)
        reason = f"{type(e).__name__}: {msg.split(': ', 1)[1] if msg.startswith(str(src)) else msg}"
        return sid, {**base, "status": "skipped", "reason": reason[:300], "build_s": time.perf_counter() - t}
    return sid, {**base, "status": "ok", "file": f"{sid}.npz", "bytes": nbytes, "build_s": time.perf_counter() - t}


def build_cache(files: Sequence[PathLike], folder: PathLike, config: CacheConfig = CacheConfig(),
                workers: int = 1, progress: bool = True, splits: Optional[dict] = None) -> dict:
    """Build (or refresh) the cache entries of ``files`` in ``folder``; entries whose source, scene
    code, libraries and precision are unchanged are kept.  Returns a summary (counts, bytes, seconds)."""
    from tqdm import tqdm

    from .scenario import scenario_id_of

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    old = {}
    if (folder / INDEX).is_file():
        try:
            old = json.loads((folder / INDEX).read_text(encoding="utf-8")).get("entries", {})
        except json.JSONDecodeError:
            old = {}
    entries = dict(old)
    todo = []
    for f in files:
        sid = scenario_id_of(f)
        if not entry_is_fresh(folder, old.get(sid), f, config.precision):
            todo.append(f)
    t0 = time.perf_counter()
    n_new = 0
    jobs = [(str(f), str(folder), config) for f in todo]
    pool = None
    try:
        if workers > 1 and len(jobs) > 1:
            import multiprocessing as mp
            pool = mp.get_context("spawn").Pool(workers, maxtasksperchild=100)
            it = pool.imap_unordered(_build_one, jobs)
        else:
            it = map(_build_one, jobs)
        bar = tqdm(it, total=len(jobs), desc="scene cache", unit="scn", disable=not progress)
        for i, (sid, entry) in enumerate(bar):
            if splits is not None:
                entry["split"] = splits.get(entry["source"])
            entries[sid] = entry
            n_new += 1
            if i % 50 == 49:
                _write_index(folder, entries, config.precision)
            size = sum(int(e.get("bytes", 0)) for e in entries.values())
            bar.set_postfix(MiB=f"{size / 2 ** 20:.1f}")
        if pool is not None:
            pool.close()
            pool.join()
            pool = None
    finally:
        if pool is not None:
            pool.terminate()
        _write_index(folder, entries, config.precision)
    wanted = {scenario_id_of(f) for f in files}
    sel = [e for sid, e in entries.items() if sid in wanted]
    return {"folder": str(folder), "n_files": len(files), "n_built": n_new, "n_ok": sum(e["status"] == "ok" for e in sel),
            "n_skipped": sum(e["status"] != "ok" for e in sel), "bytes": sum(int(e.get("bytes", 0)) for e in sel),
            "build_s": time.perf_counter() - t0, "precision": config.precision}


def pack_chunks(folder: PathLike, out: PathLike, chunk_mib: float, ids: Optional[Iterable[str]] = None,
                drop_bev: bool = False) -> list:
    """Split a cache folder into chunk folders ``out/chunk-NN`` of at most ``chunk_mib`` MiB each
    (hard links where possible, else copies; with ``drop_bev`` re-written without the BEV map
    arrays), each with its own ``index.json``; skipped entries go into the first chunk.  Returns
    [(chunk folder, n entries, bytes)]."""
    import shutil

    cache = SceneCache(folder)
    out = Path(out)
    sel = cache.ids if ids is None else [i for i in ids if i in cache]
    limit = int(chunk_mib * 2 ** 20)
    if drop_bev:  # sizes without the BEV arrays decide the chunks
        slim = out / "_slim"
        slim.mkdir(parents=True, exist_ok=True)
        entries = {}
        for sid in sel:
            e = dict(cache.entries[sid])
            if e.get("status") == "ok":
                cs = load_scene(cache.folder / e["file"])
                e["bytes"] = save_scene(cs, slim / e["file"], CacheConfig(precision=cs.precision), drop_bev=True)
            entries[sid] = e
        _write_index(slim, entries, cache.index.get("precision", "compact"))
        cache = SceneCache(slim)
    chunks, cur, size = [], {}, 0
    skipped = {sid: cache.entries[sid] for sid in sel if cache.entries[sid].get("status") != "ok"}
    for sid in sel:
        e = cache.entries[sid]
        if e.get("status") != "ok":
            continue
        b = int(e["bytes"])
        if cur and size + b > limit:
            chunks.append(cur)
            cur, size = {}, 0
        cur[sid] = e
        size += b
    if cur or not chunks:
        chunks.append(cur)
    chunks[0].update(skipped)
    result = []
    for k, entries in enumerate(chunks):
        d = out / f"chunk-{k:02d}"
        if d.exists():
            shutil.rmtree(d)
        d.mkdir(parents=True)
        for sid, e in entries.items():
            if e.get("status") == "ok":
                src, dst = cache.folder / e["file"], d / e["file"]
                try:
                    os.link(src, dst)
                except OSError:
                    shutil.copy2(src, dst)
        _write_index(d, entries, cache.index.get("precision", "compact"))
        result.append((str(d), len(entries), sum(int(e.get("bytes", 0)) for e in entries.values())))
    return result


def export_bev(folder: PathLike, out: PathLike, ids: Optional[Iterable[str]] = None) -> int:
    """Write ``out/<id>.npz`` BevScene arrays (``BevScene.save``, as the expert recorder stores them)
    for the cached scenes; returns the number written."""
    cache = SceneCache(folder)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n = 0
    for sid in (cache.ids if ids is None else ids):
        e = cache.entries.get(sid)
        if e is None or e.get("status") != "ok":
            continue
        cache.load(sid).bev_scene.save(out / f"{sid}.npz")
        n += 1
    return n


__all__ = ["CacheConfig", "CacheError", "CachedScene", "GoalArrays", "SceneCache", "cache_scene", "save_scene",
           "load_scene", "read_header", "build_cache", "pack_chunks", "export_bev", "code_key", "FORMAT_VERSION",
           "CODE_FILES", "CODE_CONTAINERS", "CODE_PARAMS"]
