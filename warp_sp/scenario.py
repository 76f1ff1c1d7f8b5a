"""CommonRoad scenarios -> planner-ready scenes.

``build_scene`` loads a CommonRoad XML file (``.xml`` or gzip ``.xml.gz``), plans a route with
commonroad-route-planner, tabulates the reference path (``warp_sp.refpath``, ds = 0.1 m), turns
every obstacle into per-step oriented rectangles (perfect prediction: the recorded trajectory)
and projects the initial state into Frenet coordinates.  It also offers the independent checks
used by the closed loop: CommonRoad's goal test, the end-of-path test and an exact
oriented-rectangle collision / distance check (shapely), independent of the evaluator's discs.

Conventions
-----------
* Time: all steps are *absolute* scenario steps at dt = 0.1 s.  The source step is the one the
  trajectories really use (``effective_dt``: highD files labelled 0.1 s move in 0.2 s steps,
  SinD files labelled 0.1 s in 0.5 s steps, inD files labelled 0.0333 s in 0.04 s steps, judged
  from the states' own velocities).  Scenarios recorded at another
  step (0.2 s, 0.04 s, 0.033 s, 0.25 s) are **resampled** to 0.1 s: obstacle positions are
  interpolated linearly in time, headings angle-aware (linear on the unwrapped angle), and the
  goal's time interval is rescaled (step_new = step_old * dt_old / 0.1).  Obstacles are valid only
  inside their recorded time span (no extrapolation).
* Time budget ``Scene.n_steps`` (absolute end step, exclusive loop bound): the end of the goal time
  interval if finite, else the last obstacle step, **capped** at ``t_start + max_window_steps``
  (default 150 = 15 s).  Long recordings (highD / SinD / exiD windows whose goal interval runs
  for hundreds of seconds) thereby become a 3-15 s window from the start, like the paper's
  scenarios.  ``Scene.capped`` says whether the cap was applied; the closed loop then treats
  reaching the end of the window without failure as success ("window_end", reported separately),
  because the goal's time interval can lie beyond the window.  Scenes shorter than 3 s
  (``n_steps - t_start < 30``) are rejected.
* Obstacle shapes: a ``Rectangle`` keeps its length / width (its local centre offset and
  orientation are folded into the per-step centre and heading); a ``Circle``, ``Polygon`` or
  ``ShapeGroup`` is replaced by its bounding rectangle aligned with the obstacle's heading
  (axis-aligned in the obstacle's local frame), i.e. a conservative rectangle.
* Obstacle steps: ``ObstaclePrediction`` covers absolute steps 0 .. S-1 with
  S = n_steps + ``HORIZON_PAD`` (51): the last plan (started at step n_steps - 1) may look 5 s
  ahead, so the table never has to be indexed past its end; steps with no recorded state are
  invalid (static obstacles are valid at every step).
"""
from __future__ import annotations

import gzip
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence, Union

import numpy as np

from .containers import EgoState, ObstaclePrediction, PlanningProblem, ReferencePath
from .refpath import frenet_state_from_cartesian, project, reference_path_from_polyline

DT = 0.1  #: [s] the planner's step
DEFAULT_V_TARGET = 13.5  #: [m/s] target speed when the goal has no velocity interval ([FP])
MIN_DURATION_STEPS = 30  #: scenes shorter than 3 s are rejected
MAX_WINDOW_STEPS = 150  #: [steps] cap of the time budget (15 s window from the start)
HORIZON_PAD = 51  #: [steps] obstacle table steps beyond n_steps (5 s horizon + 1)
PATH_END_TOL = 3.0  #: [m] "reached the path end" tolerance ([FP])
EXTENSION_M = 30.0  #: [m] minimum extension of the reference path beyond the route end
EGO_LENGTH = 4.569  #: [m] VW Vanagon
EGO_WIDTH = 1.844  #: [m]

PathLike = Union[str, os.PathLike]


class ScenarioError(ValueError):
    """A scenario file cannot be turned into a planning scene; the message names the file."""


# ---------------------------------------------------------------------------------------------
# loading
# ---------------------------------------------------------------------------------------------

def _read_bytes(path: PathLike) -> bytes:
    p = Path(path)
    if not p.is_file():
        raise ScenarioError(f"{path}: file not found")
    raw = p.read_bytes()
    if raw[:2] == b"\x1f\x8b":
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError) as e:
            raise ScenarioError(f"{path}: corrupt gzip data ({e})") from None
    return raw


def load_scenario_bytes(raw: bytes, name: str = "<bytes>"):
    """Parse CommonRoad XML bytes -> (Scenario, PlanningProblemSet); errors -> ScenarioError."""
    from commonroad.common.file_reader import CommonRoadFileReader
    from commonroad.common.util import FileFormat

    if raw[:2] == b"\x1f\x8b":
        raw = gzip.decompress(raw)
    try:
        scenario, pps = CommonRoadFileReader(raw, file_format=FileFormat.XML).open()
    except TypeError:  # a reader that only takes a path
        with tempfile.NamedTemporaryFile(suffix=".xml", delete=False) as f:
            f.write(raw)
            tmp = f.name
        try:
            scenario, pps = CommonRoadFileReader(tmp).open()
        except Exception as e:  # noqa: BLE001 - any parser failure is a bad file
            raise ScenarioError(f"{name}: cannot parse CommonRoad XML ({type(e).__name__}: {e})") from None
        finally:
            os.unlink(tmp)
    except Exception as e:  # noqa: BLE001 - lxml / commonroad raise many types
        raise ScenarioError(f"{name}: cannot parse CommonRoad XML ({type(e).__name__}: {str(e)[:200]})") from None
    if pps is None or len(pps.planning_problem_dict) == 0:
        raise ScenarioError(f"{name}: no planning problem in the file")
    return scenario, pps


def load_scenario(path: PathLike):
    """Read a ``.xml`` or ``.xml.gz`` CommonRoad file -> (Scenario, PlanningProblemSet).

    Raises ScenarioError (naming the file) for a missing file, corrupt gzip, malformed XML or a
    file without a planning problem."""
    return load_scenario_bytes(_read_bytes(path), str(path))


def scenario_id_of(path: PathLike) -> str:
    """File name without ``.xml`` / ``.xml.gz`` (the benchmark id for most files)."""
    n = Path(path).name
    for suf in (".xml.gz", ".xml"):
        if n.endswith(suf):
            return n[: -len(suf)]
    return n


# ---------------------------------------------------------------------------------------------
# the scene
# ---------------------------------------------------------------------------------------------

@dataclass
class Scene:
    """A loaded, planner-ready scenario (all steps absolute, dt = 0.1 s)."""

    scenario_id: str  # file stem, e.g. "DEU_Flensburg-1_1_T-1"
    scenario: object  # commonroad.scenario.scenario.Scenario (as read, not resampled)
    planning_problem: object  # commonroad PlanningProblem (the first of the set, by id)
    path: ReferencePath  # reference path, ds = 0.1 m, route + >= 30 m extension
    route_lanelet_ids: list  # list[int] lanelets of the route, start -> goal (without the extension)
    obstacles: ObstaclePrediction  # steps 0 .. S-1 (S = n_steps + HORIZON_PAD), M obstacles
    initial_state: EgoState  # Frenet start state (d positive left), s_dd = d_dd = 0
    initial_pose: tuple  # (x [m], y [m], heading [rad], speed [m/s]) at t_start
    v_target: float  # [m/s] goal velocity interval's upper end, else 13.5
    goal: object  # commonroad GoalRegion
    n_steps: int  # absolute end step of the time budget: loop runs while step < n_steps
    t_start: int = 0  # absolute step of the initial state
    dt: float = DT  # [s]
    dt_source: float = DT  # [s] real step of the recorded trajectories (resampled to dt if different)
    dt_header: float = DT  # [s] step written in the file header (wrong in some highD / SinD / inD files)
    capped: bool = False  # n_steps was cut to t_start + MAX_WINDOW_STEPS
    s_route_end: float = 0.0  # [m] arc length of the route end (before the extension)
    path_length_m: float = 0.0  # [m] path length from the initial projection to the route end
    goal_lanelet_ids: list = field(default_factory=list)  # lanelets of the goal position, if any
    source: str = ""  # file path
    ego_duplicate_ids: list = field(default_factory=list)  # obstacles removed as the recorded ego

    def problem(self, ego: EgoState, t0: int) -> PlanningProblem:
        """The evaluator's planning problem for a plan that starts at absolute step t0 in ``ego``."""
        return PlanningProblem(path=self.path, obstacles=self.obstacles, ego=ego,
                               v_target=float(self.v_target), t0=int(t0))

    @property
    def n_obstacles(self) -> int:
        return self.obstacles.n_obstacles


# ---------------------------------------------------------------------------------------------
# obstacles
# ---------------------------------------------------------------------------------------------

def _shape_box(shape) -> tuple[float, float, float, float, float]:
    """(length, width, cx, cy, dtheta) of a shape in the obstacle's local frame.

    Rectangle: exact (local centre offset and orientation kept).  Circle / Polygon / ShapeGroup:
    the bounding rectangle aligned with the local axes."""
    from commonroad.geometry.shape import Circle, Polygon, Rectangle, ShapeGroup

    if isinstance(shape, Rectangle):
        c = np.asarray(shape.center, dtype=float).reshape(-1)[:2] if shape.center is not None else np.zeros(2)
        return float(shape.length), float(shape.width), float(c[0]), float(c[1]), float(shape.orientation or 0.0)
    if isinstance(shape, Circle):
        c = np.asarray(shape.center, dtype=float).reshape(-1)[:2] if shape.center is not None else np.zeros(2)
        return 2 * float(shape.radius), 2 * float(shape.radius), float(c[0]), float(c[1]), 0.0
    if isinstance(shape, Polygon):
        v = np.asarray(shape.vertices, dtype=float)
    elif isinstance(shape, ShapeGroup):
        pts = []
        for sh in shape.shapes:
            L, W, cx, cy, dth = _shape_box(sh)
            c, s = math.cos(dth), math.sin(dth)
            for ex, ey in ((L / 2, W / 2), (L / 2, -W / 2), (-L / 2, W / 2), (-L / 2, -W / 2)):
                pts.append((cx + c * ex - s * ey, cy + s * ex + c * ey))
        v = np.asarray(pts, dtype=float)
    else:
        v = np.asarray(shape.shapely_object.exterior.coords, dtype=float)
    lo, hi = v.min(0), v.max(0)
    return float(hi[0] - lo[0]), float(hi[1] - lo[1]), float(0.5 * (lo[0] + hi[0])), float(0.5 * (lo[1] + hi[1])), 0.0


def _state_arrays(obstacle) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Recorded (steps (n,), xy (n, 2), heading (n,)) of an obstacle, initial state included."""
    states = [obstacle.initial_state]
    pred = getattr(obstacle, "prediction", None)
    traj = getattr(pred, "trajectory", None) if pred is not None else None
    if traj is not None:
        states += list(traj.state_list)
    steps, xy, th = [], [], []
    for st in states:
        ts = st.time_step
        ts = ts.start if hasattr(ts, "start") else ts
        pos = getattr(st, "position", None)
        if pos is None or not hasattr(pos, "__len__"):
            continue  # set-based position: unusable as perfect prediction
        steps.append(float(ts))
        xy.append(np.asarray(pos, dtype=float)[:2])
        o = getattr(st, "orientation", None)
        th.append(float(o.start if hasattr(o, "start") else o) if o is not None else np.nan)
    steps_a = np.asarray(steps)
    order = np.argsort(steps_a, kind="stable")
    steps_a, xy_a, th_a = steps_a[order], np.asarray(xy).reshape(-1, 2)[order], np.asarray(th)[order]
    if np.isnan(th_a).any():  # heading from the motion where the file has none
        if len(xy_a) >= 2:
            d = np.gradient(xy_a, axis=0)
            th_mot = np.arctan2(d[:, 1], d[:, 0])
        else:
            th_mot = np.zeros(len(xy_a))
        th_a = np.where(np.isnan(th_a), th_mot, th_a)
    return steps_a, xy_a, th_a


def effective_dt(scenario, tol: float = 0.15, min_samples: int = 20) -> tuple[float, float]:
    """The time step the recorded trajectories really use: (dt [s], ratio to the header's dt).

    Some converted recordings carry a wrong ``dt`` in the header: in the highD files labelled
    0.1 s the obstacles move by 2 x velocity x 0.1 s per step (0.2 s steps), in the SinD files
    by 5 x (0.5 s steps), in inD files labelled 0.0333 s by 1.2 x (0.04 s).  The ratio is the
    median over dynamic obstacles and steps (speed > 2 m/s) of |dp| / (v dt_header), with v the
    states' own velocity attribute.  If it differs from 1 by more than ``tol``, dt_header * ratio
    (snapped to a common step such as 0.2 / 0.5 / 0.04 s within 3 %, else rounded to 1 ms) is returned; with fewer than ``min_samples`` usable steps, the header."""
    dt = float(scenario.dt)
    ratios = []
    for ob in scenario.dynamic_obstacles:
        pred = getattr(ob, "prediction", None)
        traj = getattr(pred, "trajectory", None) if pred is not None else None
        if traj is None:
            continue
        sts = [ob.initial_state] + list(traj.state_list)
        try:
            p = np.array([np.asarray(st.position, dtype=float)[:2] for st in sts])
            v = np.array([float(st.velocity) for st in sts])
            ts = np.array([float(st.time_step) for st in sts])
        except (TypeError, ValueError, AttributeError):
            continue
        if len(p) < 2:
            continue
        dp = np.linalg.norm(np.diff(p, axis=0), axis=1)
        vm = 0.5 * np.abs(v[1:] + v[:-1])
        dk = np.diff(ts)
        ok = (vm > 2.0) & (dk > 0)
        ratios.extend((dp[ok] / (vm[ok] * dk[ok] * dt)).tolist())
        if len(ratios) > 2000:
            break
    if len(ratios) < min_samples:
        return dt, 1.0
    ratio = float(np.median(ratios))
    if abs(ratio - 1.0) <= tol:
        return dt, 1.0
    raw = dt * ratio
    for nice in _NICE_DT:  # snap to a common recording step (0.2, 0.5, 0.04, ...) within 3 %
        if abs(raw / nice - 1.0) < 0.03:
            return nice, ratio
    return round(raw, 3), ratio


_NICE_DT = (0.01, 0.02, 0.025, 0.03, 0.04, 0.05, 0.08, 0.1, 0.125, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0)


def build_obstacles(scenario, n_total: int, dt_source: float, dt: float = DT,
                    exclude_ids: Sequence[int] = ()) -> ObstaclePrediction:
    """Per-step oriented rectangles of all obstacles for absolute steps 0 .. n_total-1 at ``dt``.

    Dynamic obstacles: recorded states (initial state included), resampled from ``dt_source`` to
    ``dt`` (linear position, angle-aware heading), valid only inside their recorded span.
    Static obstacles: their initial state at every step.  Obstacles in ``exclude_ids`` are left
    out (the recorded ego itself, see ``ego_duplicate_ids``)."""
    ex = set(int(i) for i in exclude_ids)
    dyn = [o for o in scenario.dynamic_obstacles if int(o.obstacle_id) not in ex]
    sta = [o for o in scenario.static_obstacles if int(o.obstacle_id) not in ex]
    M = len(dyn) + len(sta)
    center = np.zeros((n_total, M, 2))
    heading = np.zeros((n_total, M))
    valid = np.zeros((n_total, M), bool)
    length = np.zeros(M)
    width = np.zeros(M)
    ids = np.zeros(M, dtype=np.int64)
    u = np.arange(n_total) * (dt / dt_source)  # new step -> fractional source step
    for m, ob in enumerate(dyn + sta):
        L, W, cx, cy, dth = _shape_box(ob.obstacle_shape)
        length[m], width[m], ids[m] = L, W, int(ob.obstacle_id)
        steps, xy, th = _state_arrays(ob)
        if len(steps) == 0:
            continue
        if m >= len(dyn):
            v = np.ones(n_total, bool)
            px, py, ph = np.full(n_total, xy[0, 0]), np.full(n_total, xy[0, 1]), np.full(n_total, th[0])
        else:
            v = (u >= steps[0] - 1e-6) & (u <= steps[-1] + 1e-6)
            thu = np.unwrap(th)
            px, py, ph = np.interp(u, steps, xy[:, 0]), np.interp(u, steps, xy[:, 1]), np.interp(u, steps, thu)
        ch, sh = np.cos(ph), np.sin(ph)
        center[:, m, 0] = px + ch * cx - sh * cy
        center[:, m, 1] = py + sh * cx + ch * cy
        heading[:, m] = ph + dth
        valid[:, m] = v
    center[~valid] = 0.0
    heading[~valid] = 0.0
    return ObstaclePrediction(center, heading, valid, length, width, ids)


def ego_duplicate_ids(scenario, init, tol_m: float = 0.5) -> list:
    """Ids of dynamic obstacles that *are* the ego: recorded data sets (highD) keep the vehicle
    chosen as ego among the obstacles, starting exactly at the planning problem's initial state
    (same step, position within ``tol_m``).  They must be removed or the ego collides at step 0."""
    t0 = init.time_step.start if hasattr(init.time_step, "start") else init.time_step
    p0 = np.asarray(init.position, dtype=float)[:2]
    out = []
    for ob in scenario.dynamic_obstacles:
        st = ob.initial_state
        ts = st.time_step.start if hasattr(st.time_step, "start") else st.time_step
        pos = getattr(st, "position", None)
        if pos is None or not hasattr(pos, "__len__") or ts != t0:
            continue
        if float(np.linalg.norm(np.asarray(pos, dtype=float)[:2] - p0)) < tol_m:
            out.append(int(ob.obstacle_id))
    return out


def obstacle_boxes(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """(S, M, 5) float64 [x, y, heading, length, width] and valid (S, M) bool of all obstacles."""
    ob = scene.obstacles
    S, M = ob.valid.shape
    b = np.zeros((S, M, 5))
    b[..., :2] = ob.center
    b[..., 2] = ob.heading
    b[..., 3] = ob.length[None]
    b[..., 4] = ob.width[None]
    return b, ob.valid.copy()


# ---------------------------------------------------------------------------------------------
# route and reference path
# ---------------------------------------------------------------------------------------------

def _plan_route(scenario, pp, name: str):
    """Route planner (shortest route, fewest lane changes) -> (polyline (P, 2), lanelet ids)."""
    import logging

    from commonroad_route_planner.reference_path_planner import ReferencePathPlanner
    from commonroad_route_planner.route_planner import RoutePlanner

    try:
        rp = RoutePlanner(scenario.lanelet_network, pp, scenario=scenario, logging_level=logging.CRITICAL)
        routes = rp.plan_routes()
        ref = ReferencePathPlanner(scenario.lanelet_network, pp, routes,
                                   logging_level=logging.CRITICAL).plan_shortest_reference_path(
            retrieve_shortest=True, consider_least_lance_changes=True)
    except Exception as e:  # noqa: BLE001 - the route planner raises ValueError, IndexError, ...
        raise ScenarioError(f"{name}: no route found ({type(e).__name__}: {str(e)[:160]})") from None
    poly = np.asarray(ref.reference_path, dtype=float)
    if poly.ndim != 2 or len(poly) < 2:
        raise ScenarioError(f"{name}: no route found (empty reference path)")
    return poly, [int(i) for i in ref.lanelet_ids]


def _extend_polyline(poly: np.ndarray, lanelet_network, last_id: int, min_ext: float = EXTENSION_M) -> np.ndarray:
    """Append successor centre lines of the last route lanelet (first successor, repeatedly) and
    then a straight extension along the end tangent, until the polyline reaches >= min_ext beyond
    its original end."""
    pts = [poly]
    ext = 0.0
    cur = lanelet_network.find_lanelet_by_id(last_id)
    seen = {last_id}
    end = poly[-1]
    while ext < min_ext and cur is not None and cur.successor:
        nxt_id = cur.successor[0]
        if nxt_id in seen:
            break
        seen.add(nxt_id)
        cur = lanelet_network.find_lanelet_by_id(nxt_id)
        if cur is None:
            break
        cv = np.asarray(cur.center_vertices, dtype=float)
        # keep only the part ahead of the current end
        t_end = pts[-1][-1] - pts[-1][-2] if len(pts[-1]) >= 2 else np.array([1.0, 0.0])
        ahead = (cv - end) @ t_end > 0.05
        cv = cv[ahead]
        if len(cv) == 0:
            continue
        ext += float(np.linalg.norm(cv[0] - end) + np.sum(np.linalg.norm(np.diff(cv, axis=0), axis=1)))
        pts.append(cv)
        end = cv[-1]
    full = np.concatenate(pts)
    if ext < min_ext:
        a, b = full[-2], full[-1]
        t = (b - a) / max(np.linalg.norm(b - a), 1e-9)
        n = int(math.ceil((min_ext - ext) / 1.0)) + 1
        full = np.concatenate([full, b + np.arange(1, n + 1)[:, None] * t])
    return full


def _prepend_straight(poly: np.ndarray, length: float = 10.0) -> np.ndarray:
    a, b = poly[0], poly[1]
    t = (b - a) / max(np.linalg.norm(b - a), 1e-9)
    n = int(math.ceil(length))
    return np.concatenate([a - np.arange(n, 0, -1)[:, None] * t, poly])


# ---------------------------------------------------------------------------------------------
# build
# ---------------------------------------------------------------------------------------------

def _interval_end(ts) -> Optional[float]:
    if ts is None:
        return None
    e = ts.end if hasattr(ts, "end") else ts
    try:
        e = float(e)
    except (TypeError, ValueError):
        return None
    return e if math.isfinite(e) else None


def _goal_v_target(goal) -> float:
    for st in goal.state_list:
        v = getattr(st, "velocity", None)
        if v is not None:
            e = _interval_end(v)
            if e is not None:
                return float(e)
    return DEFAULT_V_TARGET


def build_scene(path_or_bytes: Union[PathLike, bytes], scenario_id: Optional[str] = None,
                max_window_steps: Optional[int] = MAX_WINDOW_STEPS, horizon_s: float = 5.0,
                min_margin_m: float = 20.0, planning_problem_id: Optional[int] = None,
                min_route_ahead_m: float = 20.0, check_start: bool = True, fix_dt: bool = True) -> Scene:
    """Load a CommonRoad file (or XML / gzip bytes) and build the planner-ready ``Scene``.

    max_window_steps: cap of the time budget in steps from the start (None: no cap).
    Raises ScenarioError (naming the file) when the file cannot be read, has no planning problem,
    no route is found, the scene is shorter than 3 s, or the reference path ahead of the ego is
    shorter than v0 * horizon_s + min_margin_m: the first plans must be able to keep the initial
    speed v0 for the longest horizon (5 s) plus a margin of a few car lengths (20 m) without
    running off the path (the evaluator rejects points past the end as off-path).
    With check_start (default) trivial or broken starts are rejected too: the route end less than
    ``min_route_ahead_m`` ahead (path-end success within a few steps), the goal already reached at
    the start (e.g. time-only goals whose interval begins at step 0), or the ego overlapping an
    obstacle at the initial state (data overlaps in recorded sets).
    fix_dt: use the time step the trajectories really have (``effective_dt``) instead of a wrong
    header dt; ``Scene.dt_source`` is the step used, ``Scene.dt_header`` the file's."""
    if isinstance(path_or_bytes, (bytes, bytearray)):
        name = scenario_id or "<bytes>"
        scenario, pps = load_scenario_bytes(bytes(path_or_bytes), name)
        src = ""
    else:
        name = str(path_or_bytes)
        scenario, pps = load_scenario(path_or_bytes)
        scenario_id = scenario_id or scenario_id_of(path_or_bytes)
        src = name
    scenario_id = scenario_id or str(scenario.scenario_id)

    ppd = pps.planning_problem_dict
    pid = planning_problem_id if planning_problem_id is not None else sorted(ppd)[0]
    if pid not in ppd:
        raise ScenarioError(f"{name}: no planning problem with id {pid}")
    pp = ppd[pid]
    init = pp.initial_state
    goal = pp.goal

    dt_header = float(scenario.dt)
    if not (dt_header > 0 and math.isfinite(dt_header)):
        raise ScenarioError(f"{name}: invalid time step dt={scenario.dt}")
    dt_src, _ratio = effective_dt(scenario) if fix_dt else (dt_header, 1.0)
    r = dt_src / DT  # source step -> new step

    # --- time budget ------------------------------------------------------------------------
    t0_src = init.time_step.start if hasattr(init.time_step, "start") else init.time_step
    t_start = int(round(float(t0_src or 0) * r))
    goal_end = None
    for st in goal.state_list:
        e = _interval_end(getattr(st, "time_step", None))
        if e is not None:
            goal_end = e if goal_end is None else max(goal_end, e)
    last_obs = 0.0
    for ob in scenario.dynamic_obstacles:
        steps, _, _ = _state_arrays(ob)
        if len(steps):
            last_obs = max(last_obs, float(steps[-1]))
    budget_src = goal_end if goal_end is not None else last_obs
    n_steps = int(math.floor(budget_src * r + 1e-6))
    capped = False
    if max_window_steps is not None and n_steps - t_start > max_window_steps:
        n_steps, capped = t_start + int(max_window_steps), True
    if n_steps - t_start < MIN_DURATION_STEPS:
        raise ScenarioError(f"{name}: scenario too short ({(n_steps - t_start) * DT:.1f} s < 3 s at dt {DT} s; "
                            f"source dt {dt_src} s)")

    # --- route and path -----------------------------------------------------------------------
    poly, lanelet_ids = _plan_route(scenario, pp, name)
    x0, y0 = (float(v) for v in np.asarray(init.position, dtype=float)[:2])
    th0 = float(init.orientation.start if hasattr(init.orientation, "start") else init.orientation)
    v_raw = getattr(init, "velocity", None)
    v0 = float(v_raw.start if hasattr(v_raw, "start") else (v_raw if v_raw is not None else 0.0))
    # Start the path behind the ego: prepend a straight piece if the ego is within 5 m of the
    # route start (or before it), so the projection never clamps at s = 0.
    t_first = (poly[1] - poly[0]) / max(float(np.linalg.norm(poly[1] - poly[0])), 1e-9)
    if float(np.dot(np.array([x0, y0]) - poly[0], t_first)) < 5.0:
        poly = _prepend_straight(poly, 10.0)
    full = _extend_polyline(poly, scenario.lanelet_network, lanelet_ids[-1])
    try:
        path = reference_path_from_polyline(full, ds=0.1)
    except ValueError as e:
        raise ScenarioError(f"{name}: reference path cannot be built ({e})") from None
    # Arc length of the route end on the smoothed path.
    s_route_end, _ = project(path, float(poly[-1, 0]), float(poly[-1, 1]))
    ego = frenet_state_from_cartesian(path, x0, y0, th0, v0, accel=0.0)
    ego.validate()
    ahead = float(path.s[-1] - ego.s)  # what the planner sees, extension included
    need = v0 * horizon_s + min_margin_m
    if ahead < need:
        raise ScenarioError(f"{name}: reference path too short ({ahead:.1f} m ahead of the ego incl. the "
                            f"extension < v0*{horizon_s:g} s + {min_margin_m:g} m = {need:.1f} m)")

    # --- obstacles ------------------------------------------------------------------------------
    try:
        ego_dups = ego_duplicate_ids(scenario, init)
        obstacles = build_obstacles(scenario, n_steps + HORIZON_PAD, dt_src, DT, exclude_ids=ego_dups)
    except Exception as e:  # noqa: BLE001
        raise ScenarioError(f"{name}: obstacles cannot be read ({type(e).__name__}: {e})") from None

    scene_kw = dict(scenario_id=scenario_id, scenario=scenario, planning_problem=pp, path=path,
                    route_lanelet_ids=lanelet_ids, obstacles=obstacles, initial_state=ego,
                    initial_pose=(x0, y0, th0, v0), v_target=_goal_v_target(goal), goal=goal,
                    n_steps=n_steps, t_start=t_start, dt=DT, dt_source=dt_src, dt_header=dt_header, capped=capped,
                    s_route_end=float(s_route_end), path_length_m=float(s_route_end - ego.s),
                    ego_duplicate_ids=ego_dups, source=src)
    if check_start:
        sc = Scene(**scene_kw)
        if float(s_route_end - ego.s) < min_route_ahead_m:
            raise ScenarioError(f"{name}: route end only {s_route_end - ego.s:.1f} m ahead of the ego "
                                f"(< {min_route_ahead_m:g} m: trivial path-end success)")
        if is_goal_reached(sc, x0, y0, th0, v0, t_start) or is_goal_reached(sc, x0, y0, th0, v0, t_start + 1):
            raise ScenarioError(f"{name}: goal already reached at the initial state (trivial)")
        if collides(sc, x0, y0, th0, t_start):
            raise ScenarioError(f"{name}: the ego overlaps an obstacle at the initial state "
                                f"(min distance {min_obstacle_distance(sc, x0, y0, th0, t_start):.2f} m)")

    goal_lanelets: list = []
    try:
        lg = goal.lanelets_of_goal_position
        if lg:
            for v in lg.values():
                goal_lanelets += [int(i) for i in v]
    except Exception:  # noqa: BLE001
        pass

    return Scene(**scene_kw, goal_lanelet_ids=goal_lanelets)


# ---------------------------------------------------------------------------------------------
# goal, path end
# ---------------------------------------------------------------------------------------------

def is_goal_reached(scene: Scene, x: float, y: float, heading: float, speed: float, step: int) -> bool:
    """CommonRoad ``GoalRegion.is_reached`` of the ego state at absolute step ``step`` (dt 0.1 s).

    The step is converted back to the file's time base (step * 0.1 / dt_source) for resampled
    scenes.  The heading is tried wrapped to (-pi, pi] and shifted by +-2 pi, since goal
    orientation intervals are not normalised in the files."""
    from commonroad.scenario.state import CustomState

    ts = step * scene.dt / scene.dt_source
    if abs(ts - round(ts)) < 1e-6:
        ts = int(round(ts))
    h = (heading + math.pi) % (2 * math.pi) - math.pi
    for hh in (h, h + 2 * math.pi, h - 2 * math.pi):
        st = CustomState(position=np.array([x, y], dtype=float), orientation=float(hh),
                         velocity=float(speed), time_step=ts)
        try:
            if bool(scene.goal.is_reached(st)):
                return True
        except ValueError:
            return False
    return False


def reached_path_end(scene: Scene, s: float, tol: float = PATH_END_TOL) -> bool:
    """The ego's arc length is within ``tol`` (3 m) of the route end (the usable path near the
    goal, i.e. before the >= 30 m extension that keeps the planning horizon on the path)."""
    return bool(s >= scene.s_route_end - tol)


# ---------------------------------------------------------------------------------------------
# independent collision check (exact oriented rectangles)
# ---------------------------------------------------------------------------------------------

def _rect_coords(x, y, heading, length, width) -> np.ndarray:
    """(..., 4, 2) corners of oriented rectangles (broadcast over the inputs)."""
    x, y, heading, length, width = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (x, y, heading, length, width)))
    c, s = np.cos(heading), np.sin(heading)
    ex = np.array([0.5, 0.5, -0.5, -0.5])
    ey = np.array([0.5, -0.5, -0.5, 0.5])
    lx = length[..., None] * ex
    ly = width[..., None] * ey
    cx = x[..., None] + c[..., None] * lx - s[..., None] * ly
    cy = y[..., None] + s[..., None] * lx + c[..., None] * ly
    return np.stack([cx, cy], -1)


def _obstacle_polygons(scene: Scene, step: int):
    import shapely

    ob = scene.obstacles
    if step < 0 or step >= ob.n_steps:
        return np.empty(0, dtype=object), np.empty(0, dtype=int)
    idx = np.nonzero(ob.valid[step])[0]
    if len(idx) == 0:
        return np.empty(0, dtype=object), idx
    corners = _rect_coords(ob.center[step, idx, 0], ob.center[step, idx, 1], ob.heading[step, idx],
                           ob.length[idx], ob.width[idx])
    return shapely.polygons(corners), idx


def _ego_polygon(x, y, heading, ego_length, ego_width):
    import shapely

    return shapely.polygons(_rect_coords(x, y, heading, ego_length, ego_width))


def collides(scene: Scene, x: float, y: float, heading: float, step: int,
             ego_length: float = EGO_LENGTH, ego_width: float = EGO_WIDTH) -> bool:
    """Whether the ego rectangle (centred at (x, y), rotated by heading) intersects the true
    oriented rectangle of any obstacle present at absolute step ``step`` (shapely)."""
    import shapely

    polys, _ = _obstacle_polygons(scene, step)
    if len(polys) == 0:
        return False
    return bool(np.any(shapely.intersects(_ego_polygon(x, y, heading, ego_length, ego_width), polys)))


def min_obstacle_distance(scene: Scene, x: float, y: float, heading: float, step: int,
                          ego_length: float = EGO_LENGTH, ego_width: float = EGO_WIDTH) -> float:
    """[m] smallest rectangle-to-rectangle distance between the ego and the obstacles at ``step``
    (0 when touching/overlapping, inf when no obstacle is present)."""
    import shapely

    polys, _ = _obstacle_polygons(scene, step)
    if len(polys) == 0:
        return float("inf")
    return float(np.min(shapely.distance(_ego_polygon(x, y, heading, ego_length, ego_width), polys)))


def min_center_distance(scene: Scene, x: float, y: float, step: int) -> float:
    """[m] smallest centre distance ego - obstacle at ``step`` (inf when no obstacle is present);
    the distance used by the cost's proximity term (Eq. 7)."""
    ob = scene.obstacles
    if step < 0 or step >= ob.n_steps:
        return float("inf")
    v = ob.valid[step]
    if not v.any():
        return float("inf")
    d = ob.center[step, v] - np.array([x, y])
    return float(np.sqrt(np.min(np.sum(d * d, axis=1))))


__all__ = ["ScenarioError", "Scene", "load_scenario", "load_scenario_bytes", "build_scene", "build_obstacles",
           "obstacle_boxes", "ego_duplicate_ids", "effective_dt", "is_goal_reached", "reached_path_end", "collides", "min_obstacle_distance",
           "min_center_distance", "scenario_id_of", "DT", "MAX_WINDOW_STEPS"]
