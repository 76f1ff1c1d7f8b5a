"""CommonRoad scenarios -> planner-ready scenes.

``build_scene`` loads a CommonRoad XML file (``.xml`` or gzip ``.xml.gz``), plans a route with
commonroad-route-planner, tabulates the reference path (``warp_sp.core.refpath``, ds = 0.1 m), turns
every obstacle into per-step oriented rectangles (perfect prediction: the recorded trajectory)
and projects the initial state into Frenet coordinates.  It also offers the independent checks
used by the closed loop: CommonRoad's goal test, the end-of-path test, the road boundary and an
exact oriented-rectangle collision test (NumPy separating axes, checked against shapely) and
distance (shapely), independent of the evaluator's discs.

Conventions
-----------
* Time: all steps are *absolute* scenario steps at dt = 0.1 s.  The source step is the one the
  trajectories really use (``estimate_dt``: highD files labelled 0.1 s move in 0.2 s steps,
  SinD files labelled 0.1 s in 0.5 s steps, inD files labelled 0.0333 s in 0.04 s steps, judged
  from the states' own velocities; the header is repaired only when the measured ratio snaps
  to a plausible recording step and the vehicles agree, ``Scene.dt_note`` says why).  Scenarios
  recorded at another
  step (0.2 s, 0.04 s, 0.033 s, 0.25 s) are **resampled** to 0.1 s: obstacle positions are
  interpolated linearly in time, headings angle-aware (linear on the unwrapped angle), and the
  goal's time interval is rescaled (step_new = step_old * dt_old / 0.1).  Obstacles are valid only
  inside their recorded time span (no extrapolation).
* Time budget ``Scene.n_steps`` (absolute end step, exclusive loop bound): the end of the goal time
  interval if finite, else the last obstacle step, **capped** at ``t_start + max_window_steps``
  (default 150 = 15 s) unless the goal interval is finite and ends within
  ``max_goal_window_steps`` (default 300 = 30 s) of the start (SUMO scenes such as CHN_Sha-*
  whose goal opens at 15.5 s keep their goal).  Long recordings (highD / SinD / exiD windows
  whose goal interval runs for hundreds of seconds) thereby become a 3-15 s window from the
  start, like the paper's scenarios.  ``Scene.capped`` says whether the cap was applied; the closed loop then treats
  reaching the end of the window without failure as success ("window_end", reported separately),
  because the goal's time interval can lie beyond the window.  Scenes shorter than 3 s
  (``n_steps - t_start < 30``) are rejected.
* Obstacle shapes: a ``Rectangle`` keeps its length / width (its local centre offset and
  orientation are folded into the per-step centre and heading); a ``Circle``, ``Polygon`` or
  ``ShapeGroup`` is replaced by its bounding rectangle aligned with the obstacle's heading
  (axis-aligned in the obstacle's local frame), i.e. a conservative rectangle.
* Planning problems: the one with the smallest id unless ``planning_problem_id`` is given
  (``planning_problem_ids`` lists them).  Target speed: the goal velocity interval's upper end
  (13.5 m/s without one), clipped to the sampling box's 14 m/s (``v_target_max``).
* Route: commonroad-route-planner's shortest route among those whose first lanelet points along
  the ego's heading (``_plan_route``); reference path extended by ``extension_needed``.
* Population: ``goal_reachable`` decides whether the goal can be met inside the scene's window by
  a vehicle within the planner's limits (``Scene.goal_reachable`` / ``goal_reason``).
* Road boundary: ``off_road`` tests the ego rectangle against the union of the lanelet polygons
  (``drivable_area``, cached on the scene).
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

from ..core.containers import EgoState, ObstaclePrediction, PlanningProblem, ReferencePath
from ..core.params import SAMPLING_BOX, VehicleParams, adaptive_top_speed
from ..core.refpath import frenet_state_from_cartesian, interpolate, project, reference_path_from_polyline
from .geometry import min_center_distance, rect_corners, rect_overlap
from .goal import step_windows

DT = 0.1  #: [s] the planner's step
DEFAULT_V_TARGET = 13.5  #: [m/s] target speed when the goal has no velocity interval ([FP])
MIN_DURATION_STEPS = 30  #: scenes shorter than 3 s are rejected
MAX_WINDOW_STEPS = 150  #: [steps] cap of the time budget (15 s window from the start)
MAX_GOAL_WINDOW_STEPS = 300  #: [steps] a finite goal interval ending within 30 s of the start is never cut
HORIZON_PAD = 51  #: [steps] obstacle table steps beyond n_steps (5 s horizon + 1)
PATH_END_TOL = 3.0  #: [m] "reached the path end" tolerance ([FP])
EXTENSION_M = 30.0  #: [m] minimum extension of the reference path beyond the route end (see extension_needed)
V_BOX_MAX = float(SAMPLING_BOX.v_range[1])  #: [m/s] top end speed of the paper's sampling box (14)
A_REACH = 3.0  #: [m/s^2] acceleration / braking of the goal-reachability rule (goal_reachable)
EGO_LENGTH = VehicleParams().length  #: [m] the ego footprint (``VehicleParams``, VW Vanagon)
EGO_WIDTH = VehicleParams().width  #: [m]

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
    planning_problem: object  # commonroad PlanningProblem (planning_problem_id; default the smallest id)
    path: ReferencePath  # reference path, ds = 0.1 m, route + extension (extension_needed, >= 30 m)
    route_lanelet_ids: list  # list[int] lanelets of the route, start -> goal (without the extension)
    obstacles: ObstaclePrediction  # steps 0 .. S-1 (S = n_steps + HORIZON_PAD), M obstacles
    initial_state: EgoState  # Frenet start state (d positive left), s_dd = d_dd = 0
    initial_pose: tuple  # (x [m], y [m], heading [rad], speed [m/s]) at t_start
    v_target: float  # [m/s] goal velocity interval's upper end, else 13.5; clipped to v_target_max (14)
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
    planning_problem_id: Optional[int] = None  # id of the planning problem used (see build_scene)
    n_planning_problems: int = 1  # planning problems in the file
    dt_note: str = ""  # why dt_source was chosen (estimate_dt)
    v_target_goal: float = DEFAULT_V_TARGET  # [m/s] goal velocity interval's upper end (13.5 if none), unclipped
    route_note: str = ""  # route choice remarks (start lanelets dropped for their direction, ...)
    start_heading_error: float = 0.0  # [rad] |ego heading - path heading| at the start
    goal_reachable: Optional[bool] = None  # goal_reachable(scene)[0], set by build_scene
    goal_reason: str = ""  # goal_reachable(scene)[1]
    spawn_conflict: str = ""  # why the start is not clear within the first second (``spawn_conflicts``), "" if it is
    s_map_end: float = math.inf  # [m] arc length where the mapped road ends along the path (``corridor.map_end_s``)
    drivable: object = field(default=None, init=False, repr=False, compare=False)  # drivable_area(scene), lazy
    _drivable_buffered: dict = field(default_factory=dict, init=False, repr=False, compare=False)
    _bev: object = field(default=None, init=False, repr=False, compare=False)  # bev_scene, lazy

    def problem(self, ego: EgoState, t0: int) -> PlanningProblem:
        """The evaluator's planning problem for a plan that starts at absolute step t0 in ``ego``."""
        return PlanningProblem(path=self.path, obstacles=self.obstacles, ego=ego,
                               v_target=float(self.v_target), t0=int(t0))

    @property
    def n_obstacles(self) -> int:
        return self.obstacles.n_obstacles

    # -- the checks of the scene protocol (``warp_sp.scenes.protocol.SceneLike``): CommonRoad's goal
    # test and shapely's geometry, the references that the cached scene's NumPy checks are tested against
    def collides(self, x: float, y: float, heading: float, step: int, ego_length: float = EGO_LENGTH,
                 ego_width: float = EGO_WIDTH) -> bool:
        return collides(self, x, y, heading, step, ego_length, ego_width)

    def min_obstacle_distance(self, x: float, y: float, heading: float, step: int, ego_length: float = EGO_LENGTH,
                              ego_width: float = EGO_WIDTH) -> float:
        return min_obstacle_distance(self, x, y, heading, step, ego_length, ego_width)

    def min_center_distance(self, x: float, y: float, step: int) -> float:
        return min_center_distance(self.obstacles, x, y, step)

    def off_road(self, x: float, y: float, heading: float, ego_length: float = EGO_LENGTH,
                 ego_width: float = EGO_WIDTH) -> bool:
        return off_road(self, x, y, heading, ego_length, ego_width)

    def is_goal_reached(self, x: float, y: float, heading: float, speed: float, step: int) -> bool:
        return is_goal_reached(self, x, y, heading, speed, step)

    def reached_path_end(self, s: float, tol: float = PATH_END_TOL) -> bool:
        return reached_path_end(self, s, tol)

    def goal_windows(self) -> list:
        """The goal states' time windows in 0.1 s steps (``warp_sp.scenes.goal.step_windows``)."""
        ivs = [_interval(getattr(st, "time_step", None)) for st in self.goal.state_list]
        return step_windows(ivs, self.dt, self.dt_source)

    def goal_speeds(self) -> list:
        """The goal states' speed intervals [(v_lo, v_hi)] [m/s] (None where a state has none)."""
        return [_interval(getattr(st, "velocity", None)) for st in self.goal.state_list]

    @property
    def bev_scene(self):
        """The ``warp_sp.scenes.bev.BevScene`` of this scene (lanelets and route from the CommonRoad
        scenario, the reference path, the obstacle prediction), built on first use."""
        if self._bev is None:
            from .bev import BevScene
            self._bev = BevScene.from_commonroad(self.scenario, self.route_lanelet_ids, self.path.xy,
                                                 prediction=self.obstacles)
        return self._bev

    has_bev = True  #: a built scene can always render its BEV

    @property
    def bev_origin(self):
        """[m] world position of the BEV map's (0, 0)."""
        return self.bev_scene.origin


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


#: [s] recording steps a header repair may snap to (the data sets' real sampling periods).
PLAUSIBLE_DT = (0.01, 0.02, 0.025, 0.04, 0.05, 0.1, 0.2, 0.25, 0.5, 1.0)


@dataclass(frozen=True)
class DtEstimate:
    """Outcome of ``estimate_dt``: the step used and why.

    dt: [s] step the trajectories are taken to use; ratio: measured median per-vehicle ratio
    |dp| / (v dt_header) (nan when nothing could be measured); repaired: dt differs from the
    header; n_vehicles: vehicles that gave evidence; agree: fraction of them whose own ratio is
    within ``agree_tol`` of dt / dt_header; note: one line saying what was decided and why."""

    dt: float
    dt_header: float
    ratio: float
    repaired: bool
    n_vehicles: int
    agree: float
    note: str


def _vehicle_ratios(scenario, min_speed: float, min_samples: int, max_vehicles: int) -> list:
    """Per dynamic obstacle: the median over its steps of |dp| / (v_mean * dk * dt_header), using
    only steps whose mean velocity attribute is above ``min_speed`` (slow vehicles' velocity
    attributes are unreliable in simulated sets) and obstacles with >= ``min_samples`` such steps."""
    dt = float(scenario.dt)
    out = []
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
        ok = (vm > min_speed) & (dk > 0)
        if int(ok.sum()) < min_samples:
            continue
        out.append(float(np.median(dp[ok] / (vm[ok] * dk[ok] * dt))))
        if len(out) >= max_vehicles:
            break
    return out


def estimate_dt(scenario, tol: float = 0.15, min_speed: float = 3.0, min_samples: int = 2,
                min_vehicles: int = 2, agree_tol: float = 0.1, min_agree: float = 0.75,
                snap_tol: float = 0.03, max_vehicles: int = 200) -> DtEstimate:
    """The time step the recorded trajectories really use, judged from the states' own velocities.

    Some converted recordings carry a wrong ``dt`` in the header: in the highD files labelled
    0.1 s the obstacles move by 2 x velocity x 0.1 s per step (0.2 s steps), in the SinD files
    by 5 x (0.5 s steps), in inD files labelled 0.0333 s by 1.2 x (0.04 s).  Evidence: for every
    dynamic obstacle with >= ``min_samples`` steps faster than ``min_speed`` (3 m/s), its median
    ratio |dp| / (v dt_header).  The header is **repaired** only when all of these hold:

    1. at least ``min_vehicles`` (2) vehicles give evidence (a single vehicle proves nothing);
    2. the median ratio over vehicles differs from 1 by more than ``tol`` (15 %);
    3. dt_header x ratio snaps to a plausible recording step (``PLAUSIBLE_DT``: 0.04, 0.05, 0.1,
       0.2, 0.25, 0.5, 1.0 s ...) within ``snap_tol`` (3 %);
    4. at least ``min_agree`` (75 %) of the vehicles have their own ratio within ``agree_tol``
       (10 %) of snapped_dt / dt_header.

    Otherwise the header is kept and ``note`` says which test failed.  (A 0.1 s SUMO scene
    whose slow vehicles' velocity attributes disagree with their positions, ratios 1.1-1.5,
    keeps 0.1 s: a median of 1.17 would give 0.117 s, no recording step; DEU_Flensburg-36_1_T-1,
    whose vehicles split between ratios 1.0 and 0.85, keeps 0.1 s.)"""
    dt_h = float(scenario.dt)
    rs = _vehicle_ratios(scenario, min_speed, min_samples, max_vehicles)
    n = len(rs)
    if n < min_vehicles:
        return DtEstimate(dt_h, dt_h, float(np.median(rs)) if rs else float("nan"), False, n, float("nan"),
                          f"header {dt_h:g} s kept: too little evidence ({n} moving vehicles < {min_vehicles})")
    ratio = float(np.median(rs))
    arr = np.asarray(rs)
    if abs(ratio - 1.0) <= tol:
        agree = float(np.mean(np.abs(arr - 1.0) <= agree_tol))
        return DtEstimate(dt_h, dt_h, ratio, False, n, agree,
                          f"header {dt_h:g} s confirmed (median ratio {ratio:.3f} over {n} vehicles)")
    raw = dt_h * ratio
    snapped = [c for c in PLAUSIBLE_DT if abs(raw / c - 1.0) <= snap_tol]
    if not snapped:
        agree = float(np.mean(np.abs(arr - 1.0) <= agree_tol))
        return DtEstimate(dt_h, dt_h, ratio, False, n, agree,
                          f"header {dt_h:g} s kept: median ratio {ratio:.3f} over {n} vehicles gives "
                          f"{raw:.4f} s, no plausible step")
    new = min(snapped, key=lambda c: abs(raw / c - 1.0))
    agree = float(np.mean(np.abs(arr / (new / dt_h) - 1.0) <= agree_tol))
    if agree < min_agree:
        return DtEstimate(dt_h, dt_h, ratio, False, n, agree,
                          f"header {dt_h:g} s kept: only {agree:.0%} of {n} vehicles agree with {new:g} s "
                          f"(< {min_agree:.0%})")
    return DtEstimate(new, dt_h, ratio, True, n, agree,
                      f"header {dt_h:g} s repaired to {new:g} s (median ratio {ratio:.3f}, "
                      f"{agree:.0%} of {n} vehicles agree)")


def effective_dt(scenario, **kw) -> tuple[float, float]:
    """(dt [s], ratio) of ``estimate_dt``: the step the trajectories use and the measured ratio
    to the header (1.0 when the header is kept)."""
    e = estimate_dt(scenario, **kw)
    return e.dt, (e.ratio if e.repaired else 1.0)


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


def ego_duplicate_ids(scenario, init, tol_m: float = 0.5, dt: Optional[float] = None, late_tol_m: float = 1.5,
                      late_window_s: float = 3.0, heading_tol: float = 0.2) -> list:
    """Ids of dynamic obstacles that *are* the ego: recorded data sets (highD) keep the vehicle
    chosen as ego among the obstacles, starting exactly at the planning problem's initial state
    (same step, position within ``tol_m``).  They must be removed or the ego collides at step 0.

    Some files let that copy enter a few steps later instead (it appears where the ego, driving on
    at its initial velocity, would be).  With ``dt`` (the file's real time step) an obstacle that
    first appears within ``late_window_s`` after the start, within ``late_tol_m`` of that
    constant-velocity extrapolation and with a heading within ``heading_tol`` of the ego's, is
    removed too: no real vehicle materialises inside the ego."""
    t0 = init.time_step.start if hasattr(init.time_step, "start") else init.time_step
    p0 = np.asarray(init.position, dtype=float)[:2]
    th0 = float(init.orientation.start if hasattr(init.orientation, "start") else init.orientation)
    v_raw = getattr(init, "velocity", None)
    v0 = float(v_raw.start if hasattr(v_raw, "start") else (v_raw if v_raw is not None else 0.0))
    out = []
    for ob in scenario.dynamic_obstacles:
        st = ob.initial_state
        ts = st.time_step.start if hasattr(st.time_step, "start") else st.time_step
        pos = getattr(st, "position", None)
        if pos is None or not hasattr(pos, "__len__"):
            continue
        pos = np.asarray(pos, dtype=float)[:2]
        if ts == t0:
            if float(np.linalg.norm(pos - p0)) < tol_m:
                out.append(int(ob.obstacle_id))
            continue
        if dt is None or ts is None or t0 is None or not (0 < (ts - t0) * dt <= late_window_s):
            continue
        ahead = p0 + v0 * (ts - t0) * dt * np.array([math.cos(th0), math.sin(th0)])
        h = getattr(st, "orientation", None)
        h = float(h.start if hasattr(h, "start") else h) if h is not None else th0
        dh = abs((h - th0 + math.pi) % (2 * math.pi) - math.pi)
        if float(np.linalg.norm(pos - ahead)) < late_tol_m and dh < heading_tol:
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

START_ALIGN_MAX = math.pi / 4  #: [rad] largest ego-heading / start-lanelet mismatch for a route's first lanelet


def _polyline_heading_at(cv: np.ndarray, p: np.ndarray) -> float:
    """[rad] direction of the segment of polyline ``cv`` (n, 2) nearest to point ``p``."""
    a, b = cv[:-1], cv[1:]
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0.0, 1.0)
    d2 = np.sum((a + t[:, None] * ab - p) ** 2, axis=1)
    k = int(np.argmin(d2))
    return float(math.atan2(ab[k, 1], ab[k, 0]))


def _angle_diff(a: float, b: float) -> float:
    """|a - b| wrapped to [0, pi]."""
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def _lane_change_strategy():
    """commonroad-route-planner's default path generation, except that a lane change whose
    section holds the goal spans the whole section instead of ending at the goal's centre
    (``_plan_route`` takes it only where the default's path misses the goal's heading)."""
    from commonroad_route_planner.lane_changing.lane_change_methods.method_interface import LaneChangeMethod
    from commonroad_route_planner.route_generation_strategies.default_generation_strategy import (
        DefaultGenerationStrategy)

    class LaneChangeOverSection(DefaultGenerationStrategy):
        @staticmethod
        def generate_route(lanelet_network, lanelet_ids, initial_state, goal_region,
                           prohibited_lanelet_ids=None, lane_change_method=LaneChangeMethod.QUINTIC_SPLINE):
            # the goal region is only used to place the end of a lane change: leave it out there
            route = DefaultGenerationStrategy.generate_route(
                lanelet_network=lanelet_network, lanelet_ids=lanelet_ids, initial_state=initial_state,
                goal_region=None, prohibited_lanelet_ids=prohibited_lanelet_ids,
                lane_change_method=lane_change_method)
            route.goal_region = goal_region
            return route

    return LaneChangeOverSection


def _plan_route(scenario, pp, name: str):
    """Route planner (shortest route, fewest lane changes) -> (polyline (P, 2), lanelet ids, note).

    The route planner starts a route on *every* lanelet that contains the initial position.  In
    intersections these overlap and point in different directions, and its shortest route can
    begin on a lanelet that crosses the ego's heading (ESP_Ceuta-11_1_T-1: the ego heads 2.49 rad,
    the chosen start lanelet 1.04 rad; the reference path then bends by 80 deg right at the ego and
    every candidate breaks the speed and curvature limits at cycle 0).  So only routes whose first
    lanelet's direction at the start is within ``START_ALIGN_MAX`` (45 deg) of the ego heading are
    kept; if no start lanelet is aligned (e.g. the ego drives against the lane to overtake), all
    routes are kept, as the route planner returns them, and the note says so."""
    import logging

    from commonroad_route_planner.reference_path_planner import ReferencePathPlanner
    from commonroad_route_planner.route_planner import RoutePlanner

    init = pp.initial_state
    p0 = np.asarray(init.position, dtype=float)[:2]
    o = getattr(init, "orientation", None)
    th0 = float(o.start if hasattr(o, "start") else o) if o is not None else None
    try:
        rp = RoutePlanner(scenario.lanelet_network, pp, scenario=scenario, logging_level=logging.CRITICAL)
        routes = rp.plan_routes()
    except Exception as e:  # noqa: BLE001 - the route planner raises ValueError, IndexError, ...
        raise ScenarioError(f"{name}: no route found ({type(e).__name__}: {str(e)[:160]})") from None
    note = ""
    if th0 is not None and len(routes) > 1:
        def mismatch(route) -> float:
            if not route.lanelet_ids:
                return math.inf
            ll = scenario.lanelet_network.find_lanelet_by_id(route.lanelet_ids[0])
            return _angle_diff(_polyline_heading_at(np.asarray(ll.center_vertices, dtype=float), p0), th0)
        mis = [mismatch(r) for r in routes]
        aligned = [r for r, m in zip(routes, mis) if m <= START_ALIGN_MAX]
        if aligned and len(aligned) < len(routes):
            dropped = sorted({r.lanelet_ids[0] for r, m in zip(routes, mis) if m > START_ALIGN_MAX and r.lanelet_ids})
            note = f"start lanelets {dropped} dropped (direction > {math.degrees(START_ALIGN_MAX):.0f} deg off the ego heading)"
            routes = aligned
        elif not aligned:
            note = f"no start lanelet within {math.degrees(START_ALIGN_MAX):.0f} deg of the ego heading (min {math.degrees(min(mis)):.0f} deg)"
    def reference(strategy=None):
        kw = {} if strategy is None else {"generation_strategy": strategy}
        try:
            ref = ReferencePathPlanner(scenario.lanelet_network, pp, routes, logging_level=logging.CRITICAL,
                                       **kw).plan_shortest_reference_path(
                retrieve_shortest=True, consider_least_lance_changes=True)
        except Exception as e:  # noqa: BLE001
            raise ScenarioError(f"{name}: no route found ({type(e).__name__}: {str(e)[:160]})") from None
        poly = np.asarray(ref.reference_path, dtype=float)
        if poly.ndim != 2 or len(poly) < 2:
            raise ScenarioError(f"{name}: no route found (empty reference path)")
        return poly, [int(i) for i in ref.lanelet_ids]

    poly, ids = reference()
    # The default ends a lane change whose section holds the goal at the goal's centre, so the
    # path may cross the goal region mid-change, off the lane's heading and outside the goal's
    # orientation interval (USA_US101-26_1_T-1, USA_US101-29_1_T-1: 0.1-0.3 rad, up to 0.09 1/m
    # on a straight freeway).  Then the same lane change over the whole section is taken, if its
    # path meets the goal's heading.  (Where the goal lies in the lane-change section of an
    # intersection, CHN_SIND-861_1353_T-1428, the default's path is the one through the goal.)
    met = goal_pose_length(poly, pp.goal)
    if met is not None and met < GOAL_POSE_MIN_M:
        try:
            alt, alt_ids = reference(_lane_change_strategy())
        except ScenarioError:  # the default path stands
            alt = None
        if alt is not None and (goal_pose_length(alt, pp.goal) or 0.0) > met:
            poly, ids = alt, alt_ids
            note = "; ".join(filter(None, [note, f"lane change over its whole section (the default path met the goal's "
                                                 f"position and heading over {met:.1f} m)"]))
    return poly, ids, note


#: [m] a reference path that meets the goal's position and heading over less than this is re-planned
#: with the lane change over its whole section (``_plan_route``)
GOAL_POSE_MIN_M = 2.0


def goal_pose_length(poly: np.ndarray, goal, step: float = 0.25) -> Optional[float]:
    """[m] length of the polyline (P, 2) that lies in the position of a goal state whose orientation
    interval holds the polyline's heading there (time and speed not checked), probed every ``step``
    metres; None when no goal state constrains both position and orientation, or the goal's
    shapes are not supported by ``scene_cache.GoalArrays``."""
    from .goal import GoalArrays, GoalShapeError
    try:
        g = GoalArrays.from_commonroad(goal)
    except GoalShapeError:
        return None
    # (goal states with a position but no orientation are left out: this measure is about the
    # heading; a goal with such a state is met by position, and its default path is kept)
    if any(g.has_position[k] and math.isnan(g.intervals[k, 4]) for k in range(g.n_states)):
        return None
    states = [k for k in range(g.n_states) if g.has_position[k] and not math.isnan(g.intervals[k, 4])]
    seg = np.diff(poly, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    if not states or len(poly) < 2 or not np.any(seg_len > 0):
        return None
    c = np.r_[0.0, np.cumsum(seg_len)]
    u = np.arange(0.0, c[-1], step)
    j = np.clip(np.searchsorted(c, u, side="right") - 1, 0, len(seg) - 1)
    x, y = np.interp(u, c, poly[:, 0]), np.interp(u, c, poly[:, 1])
    h = np.arctan2(seg[j, 1], seg[j, 0])
    try:
        ok = [any(g.pose_in(k, float(a), float(b), float(t)) for k in states) for a, b, t in zip(x, y, h)]
    except AssertionError:  # an orientation interval wider than pi (CommonRoad asserts on it too)
        return None
    return float(np.sum(ok) * step)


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


def _polyline_arclength_at(poly: np.ndarray, p: np.ndarray) -> float:
    """[m] arc length along polyline ``poly`` of the foot point of ``p`` (nearest segment)."""
    a, b = poly[:-1], poly[1:]
    ab = b - a
    L = np.linalg.norm(ab, axis=1)
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(L ** 2, 1e-12), 0.0, 1.0)
    d2 = np.sum((a + t[:, None] * ab - p) ** 2, axis=1)
    k = int(np.argmin(d2))
    return float(np.sum(L[:k]) + t[k] * L[k])


def extension_needed(v0: float, horizon_s: float, min_margin_m: float, route_ahead_m: float,
                     v_plan_max: Optional[float] = None) -> float:
    """[m] how far the reference path must reach beyond the route end.

    Two needs: (a) the first plans keep v0 for the longest horizon plus a margin,
    v0 * horizon_s + min_margin_m ahead of the ego (the ego is ``route_ahead_m`` before the route
    end); (b) the last plan, started just before the path-end test fires (3 m before the route
    end), is at most max(v0, v_plan_max) * horizon_s long (v_plan_max: the sampling box's top
    speed, 14 m/s), plus the margin.  Never less than ``EXTENSION_M`` (30 m)."""
    vmax = max(float(v0), adaptive_top_speed(float(v0)) if v_plan_max is None else float(v_plan_max))
    a = v0 * horizon_s + min_margin_m - route_ahead_m
    b = vmax * horizon_s + min_margin_m
    return float(max(EXTENSION_M, a, b))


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


def planning_problem_ids(path_or_bytes: Union[PathLike, bytes]) -> list:
    """Ids of the planning problems of a CommonRoad file (or XML / gzip bytes), sorted.

    ``build_scene(f, planning_problem_id=i)`` builds the scene of problem ``i``; without the
    argument it takes the first of this list (the smallest id).  Every file of the shared
    collection has exactly one planning problem."""
    if isinstance(path_or_bytes, (bytes, bytearray)):
        _, pps = load_scenario_bytes(bytes(path_or_bytes))
    else:
        _, pps = load_scenario(path_or_bytes)
    return sorted(int(i) for i in pps.planning_problem_dict)


def build_scene(path_or_bytes: Union[PathLike, bytes], scenario_id: Optional[str] = None,
                max_window_steps: Optional[int] = MAX_WINDOW_STEPS, horizon_s: float = 5.0,
                min_margin_m: float = 20.0, planning_problem_id: Optional[int] = None,
                min_route_ahead_m: float = 20.0, check_start: bool = True, fix_dt: bool = True,
                v_target_max: Union[float, str, None] = "adaptive",
                max_goal_window_steps: Optional[int] = MAX_GOAL_WINDOW_STEPS) -> Scene:
    """Load a CommonRoad file (or XML / gzip bytes) and build the planner-ready ``Scene``.

    max_window_steps: cap of the time budget in steps from the start (None: no cap); not applied
    when the goal's time interval is finite and ends within max_goal_window_steps steps of the
    start (None: always applied), so that a goal the recording covers stays reachable.
    planning_problem_id: which planning problem of the file to use; None takes the one with the
    smallest id (``planning_problem_ids`` lists them; build one scene per id to run them all).
    ``Scene.planning_problem_id`` / ``Scene.n_planning_problems`` record the choice.
    v_target_max: the planner's target speed is the goal velocity interval's upper end (13.5 m/s
    without one), clipped to v_target_max; "adaptive" (default) is the top speed of the scene's
    speed-adaptive sampling box (``warp_sp.core.params.adaptive_top_speed(v0)``: 14 m/s, the paper's,
    for scenes starting below 11.2 m/s, up to 40 m/s for fast ones): the box cannot sample end
    speeds above it, and a target far above (highD goals of 30-45 m/s) would
    only turn the speed term into a constant push to the box's edge.  None keeps the goal's value.
    ``Scene.v_target_goal`` is the unclipped value.  Whether such a goal can be met at all is
    ``Scene.goal_reachable`` (``goal_reachable``).
    Reference path: the route's centre line, extended through successor lanelets and then
    straight by ``extension_needed`` (v0 * horizon_s + min_margin_m ahead of the ego, and the
    longest plan, max(v0, 14 m/s) * horizon_s + min_margin_m, beyond the route end).
    Raises ScenarioError (naming the file) when the file cannot be read, has no planning problem,
    no route is found, the scene is shorter than 3 s, or the reference path cannot be built.
    With check_start (default) trivial or broken starts are rejected too: the route end less than
    ``min_route_ahead_m`` ahead (path-end success within a few steps), the goal already reached at
    the start (e.g. time-only goals whose interval begins at step 0), or the ego overlapping an
    obstacle at the initial state (data overlaps in recorded sets).  A start off the road is not
    rejected (``off_road`` tells).
    fix_dt: use the time step the trajectories really have (``estimate_dt``) instead of a wrong
    header dt; ``Scene.dt_source`` is the step used, ``Scene.dt_header`` the file's,
    ``Scene.dt_note`` why."""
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
        raise ScenarioError(f"{name}: no planning problem with id {pid} (ids: {sorted(ppd)})")
    pp = ppd[pid]
    init = pp.initial_state
    goal = pp.goal

    dt_header = float(scenario.dt)
    if not (dt_header > 0 and math.isfinite(dt_header)):
        raise ScenarioError(f"{name}: invalid time step dt={scenario.dt}")
    if fix_dt:
        est = estimate_dt(scenario)
        dt_src, dt_note = est.dt, est.note
    else:
        dt_src, dt_note = dt_header, f"header {dt_header:g} s (fix_dt off)"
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
    keep_goal = (goal_end is not None and max_goal_window_steps is not None
                 and n_steps - t_start <= int(max_goal_window_steps))
    if max_window_steps is not None and n_steps - t_start > max_window_steps and not keep_goal:
        n_steps, capped = t_start + int(max_window_steps), True
    if n_steps - t_start < MIN_DURATION_STEPS:
        raise ScenarioError(f"{name}: scenario too short ({(n_steps - t_start) * DT:.1f} s < 3 s at dt {DT} s; "
                            f"source dt {dt_src} s)")

    # --- route and path -----------------------------------------------------------------------
    poly, lanelet_ids, route_note = _plan_route(scenario, pp, name)
    x0, y0 = (float(v) for v in np.asarray(init.position, dtype=float)[:2])
    th0 = float(init.orientation.start if hasattr(init.orientation, "start") else init.orientation)
    v_raw = getattr(init, "velocity", None)
    v0 = float(v_raw.start if hasattr(v_raw, "start") else (v_raw if v_raw is not None else 0.0))
    # Start the path behind the ego: prepend a straight piece if the ego is within 5 m of the
    # route start (or before it), so the projection never clamps at s = 0.
    t_first = (poly[1] - poly[0]) / max(float(np.linalg.norm(poly[1] - poly[0])), 1e-9)
    if float(np.dot(np.array([x0, y0]) - poly[0], t_first)) < 5.0:
        poly = _prepend_straight(poly, 10.0)
    route_len = float(np.sum(np.linalg.norm(np.diff(poly, axis=0), axis=1)))
    route_ahead = route_len - _polyline_arclength_at(poly, np.array([x0, y0]))
    ext = extension_needed(v0, horizon_s, min_margin_m, route_ahead) + 5.0  # + 5 m for the smoothing
    full = _extend_polyline(poly, scenario.lanelet_network, lanelet_ids[-1], min_ext=ext)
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
    if ahead < need:  # cannot happen with the extension above; kept as a guard
        raise ScenarioError(f"{name}: reference path too short ({ahead:.1f} m ahead of the ego incl. the "
                            f"extension < v0*{horizon_s:g} s + {min_margin_m:g} m = {need:.1f} m)")
    dpsi0 = _angle_diff(th0, float(interpolate(path, ego.s)["theta"]))

    # --- obstacles ------------------------------------------------------------------------------
    try:
        ego_dups = ego_duplicate_ids(scenario, init, dt=dt_src)
        obstacles = build_obstacles(scenario, n_steps + HORIZON_PAD, dt_src, DT, exclude_ids=ego_dups)
    except Exception as e:  # noqa: BLE001
        raise ScenarioError(f"{name}: obstacles cannot be read ({type(e).__name__}: {e})") from None

    goal_lanelets: list = []
    try:
        lg = goal.lanelets_of_goal_position
        if lg:
            for v in lg.values():
                goal_lanelets += [int(i) for i in v]
    except Exception:  # noqa: BLE001
        pass

    v_goal = _goal_v_target(goal)
    if v_target_max == "adaptive":
        v_target_max = adaptive_top_speed(v0)
    v_target = v_goal if v_target_max is None else min(v_goal, float(v_target_max))
    sc = Scene(scenario_id=scenario_id, scenario=scenario, planning_problem=pp, path=path,
               route_lanelet_ids=lanelet_ids, obstacles=obstacles, initial_state=ego,
               initial_pose=(x0, y0, th0, v0), v_target=v_target, goal=goal,
               n_steps=n_steps, t_start=t_start, dt=DT, dt_source=dt_src, dt_header=dt_header, capped=capped,
               s_route_end=float(s_route_end), path_length_m=float(s_route_end - ego.s),
               goal_lanelet_ids=goal_lanelets, source=src, ego_duplicate_ids=ego_dups,
               planning_problem_id=int(pid), n_planning_problems=len(ppd), dt_note=dt_note,
               v_target_goal=float(v_goal), route_note=route_note, start_heading_error=float(dpsi0))
    if check_start:
        if float(s_route_end - ego.s) < min_route_ahead_m:
            raise ScenarioError(f"{name}: route end only {s_route_end - ego.s:.1f} m ahead of the ego "
                                f"(< {min_route_ahead_m:g} m: trivial path-end success)")
        if is_goal_reached(sc, x0, y0, th0, v0, t_start) or is_goal_reached(sc, x0, y0, th0, v0, t_start + 1):
            raise ScenarioError(f"{name}: goal already reached at the initial state (trivial)")
        if collides(sc, x0, y0, th0, t_start):
            raise ScenarioError(f"{name}: the ego overlaps an obstacle at the initial state "
                                f"(min distance {min_obstacle_distance(sc, x0, y0, th0, t_start):.2f} m)")
    from .corridor import corridor_bounds, map_end_s, map_open_ends  # the evaluator's road check (REJECT_OFF_ROAD)
    bounds = corridor_bounds(path, drivable_area(sc), open_ends=map_open_ends(scenario.lanelet_network))
    sc.path = path.with_corridor(*bounds)
    sc.s_map_end = map_end_s(path, drivable_area(sc))
    sc.goal_reachable, sc.goal_reason = goal_reachable(sc)
    sc.spawn_conflict = spawn_conflicts(sc)
    if sc.spawn_conflict and sc.goal_reachable:
        sc.goal_reachable, sc.goal_reason = False, f"start not clear: {sc.spawn_conflict}"
    if sc.goal_reachable:
        stuck = start_cannot_be_left(sc)
        if stuck:
            sc.goal_reachable, sc.goal_reason = False, f"start cannot be left: {stuck}"
    return sc


#: [s] the horizons of ``start_cannot_be_left``'s grid: the planners' and the safety layer's stops together
LEAVE_T_RANGE = (1.0, 5.0)
_LEAVE_EV: list = []  # one CPU evaluator for the check, made on first use


def start_cannot_be_left(scene) -> str:
    """Why no planner of the scene's box can leave its start, or "" if one can.

    At the start state, every end state of the dense grid (0.1 m x 0.5 m/s x 0.1 s) over the
    scene's speed-adaptive box with T from 1 to 5 s, which holds the planners' candidates and the
    safety layer's stops, is checked by the evaluator.  The start cannot be left when none of them
    keeps the vehicle's limits (speed, acceleration, curvature, the path's range): then not even
    the emergency stop exists, and the run ends without a plan at its first cycle, whatever the
    planner (a start far off the path's heading, for instance).  Collisions and the corridor are
    not counted here: the closed loop's exact checks decide them, as for the emergency stop."""
    from ..core.containers import REJECT_COLLISION, REJECT_NAMES, REJECT_OFF_ROAD
    from ..core.evaluator import BatchEvaluator
    from ..core.params import SamplingGrid, sampling_box

    v0 = float(scene.initial_pose[3])
    box = sampling_box(t_range=LEAVE_T_RANGE, v_range=(0.0, adaptive_top_speed(v0)))
    cand = SamplingGrid.dense_expert(box).candidates()
    if not _LEAVE_EV:
        _LEAVE_EV.append(BatchEvaluator(device="cpu", cpu_threads=1))
    ev = _LEAVE_EV[0]
    ev.set_problem(scene.problem(scene.initial_state, int(scene.t_start)))
    reasons = np.asarray(ev.evaluate(cand).reasons)
    limits = reasons & ~(REJECT_COLLISION | REJECT_OFF_ROAD)
    if (limits == 0).any():
        return ""
    bits = [name for bit, name in REJECT_NAMES.items() if bit not in (REJECT_COLLISION, REJECT_OFF_ROAD)
            and (limits & bit).any()]
    return (f"none of the {len(cand)} end states of the box (T {LEAVE_T_RANGE[0]:g}-{LEAVE_T_RANGE[1]:g} s) keeps "
            f"the vehicle's limits from the start (violated: {', '.join(bits)}; start heading "
            f"{math.degrees(scene.start_heading_error):.0f} deg off the path)")


def spawn_conflicts(scene: Scene, window_s: float = 1.0, min_gap_m: float = 1.0, brake: float = 8.0) -> str:
    """Why the start is not clear, or "".  Two data artefacts make a start unsolvable whatever
    the planner does (the recorded traffic does not react):

    1. an obstacle first appears (enters the recording) within ``window_s`` after the start
       closer than ``min_gap_m`` (exact rectangles) to where the ego would be driving on at its
       initial velocity: in highD-style files vehicles materialise at the edge of the recorded
       area, sometimes inside or right in front of an ego that starts there;
    2. braking straight at ``brake`` m/s^2 from the start, the ego still overlaps an obstacle
       within ``window_s`` (e.g. a start 0.3 m behind a slower car).
    Such scenes are reported apart from the reachable population instead of counted as planner
    failures."""
    ob = scene.obstacles
    x0, y0, th0, v0 = (float(u) for u in scene.initial_pose)
    t0 = int(scene.t_start)
    k_end = min(t0 + int(round(window_s / scene.dt)), ob.n_steps - 1)
    c, s_ = math.cos(th0), math.sin(th0)
    for k in range(t0 + 1, k_end + 1):
        tau = (k - t0) * scene.dt
        t_stop = min(tau, v0 / brake)
        dist = v0 * t_stop - 0.5 * brake * t_stop ** 2
        v = ob.valid[k]
        if v.any():
            hit = rect_overlap(x0 + dist * c, y0 + dist * s_, th0, EGO_LENGTH, EGO_WIDTH, ob.center[k, v, 0],
                               ob.center[k, v, 1], ob.heading[k, v], ob.length[v], ob.width[v])
            if hit.any():
                j = int(np.nonzero(v)[0][np.argmax(hit)])
                oid = int(ob.ids[j]) if ob.ids is not None else j
                return f"braking at {brake:g} m/s^2 from the start still hits obstacle {oid} {tau:.1f} s after the start"
        new = np.nonzero(ob.valid[k] & ~ob.valid[k - 1])[0]
        if len(new) == 0:
            continue
        tau = (k - t0) * scene.dt
        ex, ey = x0 + v0 * tau * math.cos(th0), y0 + v0 * tau * math.sin(th0)
        for j in new:
            d = _rect_distance(ex, ey, th0, EGO_LENGTH, EGO_WIDTH, ob.center[k, j, 0], ob.center[k, j, 1],
                               ob.heading[k, j], ob.length[j], ob.width[j])
            if d < min_gap_m:
                oid = int(ob.ids[j]) if ob.ids is not None else j
                return f"obstacle {oid} appears {tau:.1f} s after the start {d:.2f} m from the ego's path"
    return ""


def _rect_distance(x1, y1, h1, l1, w1, x2, y2, h2, l2, w2) -> float:
    import shapely

    a = shapely.polygons(rect_corners(x1, y1, h1, l1, w1))
    b = shapely.polygons(rect_corners(x2, y2, h2, l2, w2))
    return float(shapely.distance(a, b))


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


def _shape_geometry(shape):
    """shapely geometry of a CommonRoad shape (ShapeGroup: union of its shapes)."""
    import shapely

    subs = getattr(shape, "shapes", None)
    if subs is not None:
        return shapely.union_all([_shape_geometry(s) for s in subs])
    return shape.shapely_object


def _interval(iv) -> Optional[tuple[float, float]]:
    if iv is None:
        return None
    if hasattr(iv, "start"):
        return float(iv.start), float(iv.end)
    return float(iv), float(iv)


def _heading_in(theta: np.ndarray, iv: tuple[float, float], tol: float) -> np.ndarray:
    """Whether headings (rad) lie in the orientation interval [lo - tol, hi + tol] modulo 2 pi."""
    lo, hi = iv
    if hi - lo >= 2 * math.pi - 2 * tol:
        return np.ones(np.shape(theta), bool)
    u = np.mod(theta - (lo - tol), 2 * math.pi)
    return u <= (hi - lo) + 2 * tol


def _travel_bounds(v0: float, tau: np.ndarray, a: float, v_cap: float) -> tuple[np.ndarray, np.ndarray]:
    """[m] least and most distance travelled in time tau [s] from speed v0: braking at ``a`` to a
    stop (then waiting), and accelerating at ``a`` up to ``v_cap`` (holding v0 if v0 > v_cap)."""
    tau = np.asarray(tau, dtype=float)
    tb = v0 / a
    lo = np.where(tau <= tb, v0 * tau - 0.5 * a * tau ** 2, 0.5 * v0 * v0 / a)
    if v0 >= v_cap:
        hi = v0 * tau
    else:
        t1 = (v_cap - v0) / a
        hi = np.where(tau <= t1, v0 * tau + 0.5 * a * tau ** 2, v0 * t1 + 0.5 * a * t1 ** 2 + v_cap * (tau - t1))
    return lo, hi


def goal_speed_cap(v0: float, v_max: Optional[float] = None) -> float:
    """[m/s] the fastest a scene's ego may drive to its goal: the top speed of its sampling box
    (``adaptive_top_speed(v0)``, or ``v_max``), or its initial speed where that is higher.  The one
    rule of ``goal_reachable`` and of the goal timing's target speed (``warp_sp.sim.goal_timing``)."""
    return max(float(v0), float(adaptive_top_speed(v0) if v_max is None else v_max))


def goal_reachable(scene: Scene, a_max: float = A_REACH, v_max: Optional[float] = None,
                   heading_tol: float = 0.25) -> tuple[bool, str]:
    """Can the goal be reached inside the scene's time window by a vehicle within the planner's
    limits?  -> (reachable, reason).  This decides the population on which "reach the goal" is
    measured; the rule is deliberately optimistic (necessary conditions only).

    The ego moves forward along the reference path (its arc length s), from v0, with
    |acceleration| <= ``a_max`` (3 m/s^2) and speed <= max(v0, ``v_max``) (default: the top speed
    of the scene's speed-adaptive sampling box, ``warp_sp.core.params.adaptive_top_speed(v0)``; an ego
    faster than that is allowed to keep v0).  At absolute step k, i.e.
    tau = (k - t_start) * 0.1 s after the start, it can then be anywhere in
    [s0 + braking-to-a-stop distance, s0 + full-acceleration distance] (``_travel_bounds``; it may
    stop and wait).  The closed loop checks the goal after each move, at steps
    t_start + 1 .. n_steps, and ends the run at the path end (3 m before the route end), which
    must not come first.  A goal state (the goal is met if any of its states is) is reachable when
    1. its time interval (in 0.1 s steps) meets the steps t_start + 1 .. n_steps;
    2. its velocity interval, if any, meets [0, v_max] (the box cannot hold faster end speeds);
    3. with a position: some path point with s before the path end, at a lateral offset inside
       the box's d range (-1.7 .. 1.7 m, five offsets), lies in the goal shape, with the path
       heading inside the goal orientation interval (+- ``heading_tol``, for lane-change
       headings) if it has one; and at some step of 1. the reachable s range contains such a
       point.  Without a position: at the first step of 1. the ego can still be before the path
       end (it can brake to a stop in time).
    Speeds are checked only against the box, not jointly with time and position."""
    sc = scene
    s0 = float(sc.initial_state.s)
    v0 = float(sc.initial_pose[3])
    if v_max is None:
        v_max = adaptive_top_speed(v0)
    v_cap = goal_speed_cap(v0, v_max)
    s_stop = float(sc.s_route_end) - PATH_END_TOL  # the path-end test fires at s >= s_stop
    k_first, k_last = int(sc.t_start) + 1, int(sc.n_steps)
    f = sc.dt_source / sc.dt  # goal steps (file time base) -> 0.1 s steps
    d_lo, d_hi = SAMPLING_BOX.d_range
    offsets = np.linspace(d_lo, d_hi, 5)
    reasons = []
    for gi, st in enumerate(sc.goal.state_list):
        tag = f"goal state {gi}"
        ts = _interval(getattr(st, "time_step", None))
        if ts is None:
            k_lo, k_hi = k_first, k_last
        else:
            k_lo = max(k_first, int(math.ceil(ts[0] * f - 1e-6)))
            k_hi = min(k_last, int(math.floor(ts[1] * f + 1e-6))) if math.isfinite(ts[1]) else k_last
        if k_lo > k_hi:
            a_s, b_s = ((u * f - sc.t_start) * sc.dt for u in ts)
            reasons.append(f"{tag}: time window {a_s:.1f} .. {b_s:.1f} s after the start misses the scene's "
                           f"{(k_first - sc.t_start) * sc.dt:.1f} .. {(k_last - sc.t_start) * sc.dt:.1f} s")
            continue
        vel = _interval(getattr(st, "velocity", None))
        if vel is not None and vel[0] > v_max + 1e-9:
            reasons.append(f"{tag}: speed interval [{vel[0]:.1f}, {vel[1]:.1f}] m/s above the box's {v_max:g} m/s")
            continue
        ks = np.arange(k_lo, k_hi + 1)
        lo, hi = _travel_bounds(v0, (ks - sc.t_start) * sc.dt, a_max, v_cap)
        lo, hi = s0 + lo, s0 + hi
        pos = getattr(st, "position", None)
        if pos is None:
            if lo[0] < s_stop:
                return True, (f"{tag}: time-only goal, window {(k_lo - sc.t_start) * sc.dt:.1f} .. "
                              f"{(k_hi - sc.t_start) * sc.dt:.1f} s after the start")
            reasons.append(f"{tag}: time-only goal opens {(k_lo - sc.t_start) * sc.dt:.1f} s after the start, "
                           f"but braking at {a_max:g} m/s^2 still reaches the path end")
            continue
        import shapely

        geom = _shape_geometry(pos)
        path = sc.path
        m = (path.s >= s0) & (path.s < s_stop + v_cap * sc.dt)
        s_c, x_c, y_c, th_c = path.s[m], path.x[m], path.y[m], path.theta[m]
        inside = np.zeros(len(s_c), bool)
        for d in offsets:
            inside |= shapely.intersects_xy(geom, x_c - d * np.sin(th_c), y_c + d * np.cos(th_c))
        ori = _interval(getattr(st, "orientation", None))
        if ori is not None:
            inside &= _heading_in(th_c, ori, heading_tol)
        g = s_c[inside]
        if len(g) == 0:
            reasons.append(f"{tag}: the route does not pass the goal region"
                           + (" with the goal orientation" if ori is not None else ""))
            continue
        # smallest goal point >= lo at every step; reachable where it is <= hi
        idx = np.searchsorted(g, lo, side="left")
        ok = idx < len(g)
        ok[ok] &= g[idx[ok]] <= hi[ok]
        if ok.any():
            k = int(ks[np.argmax(ok)])
            return True, (f"{tag}: goal region {g[0] - s0:.1f} m ahead along the route, reachable "
                          f"{(k - sc.t_start) * sc.dt:.1f} s after the start")
        if g[0] > hi[-1]:
            reasons.append(f"{tag}: goal region {g[0] - s0:.1f} m ahead, but at most {hi[-1] - s0:.1f} m "
                           f"coverable by {(k_hi - sc.t_start) * sc.dt:.1f} s (v0 {v0:.1f} m/s, "
                           f"<= {v_cap:g} m/s, {a_max:g} m/s^2)")
        else:
            reasons.append(f"{tag}: goal region passed before its time window opens (braking at {a_max:g} m/s^2)")
    return False, "; ".join(reasons) if reasons else "the goal has no goal state (CommonRoad's goal test never succeeds)"


def reached_path_end(scene: Scene, s: float, tol: float = PATH_END_TOL) -> bool:
    """The ego's arc length is within ``tol`` (3 m) of the route end (the usable path near the
    goal, i.e. before the extension that keeps the planning horizon on the path)."""
    return bool(s >= scene.s_route_end - tol)


# ---------------------------------------------------------------------------------------------
# independent collision check (exact oriented rectangles)
# ---------------------------------------------------------------------------------------------

def _obstacle_polygons(scene: Scene, step: int):
    import shapely

    ob = scene.obstacles
    if step < 0 or step >= ob.n_steps:
        return np.empty(0, dtype=object), np.empty(0, dtype=int)
    idx = np.nonzero(ob.valid[step])[0]
    if len(idx) == 0:
        return np.empty(0, dtype=object), idx
    corners = rect_corners(ob.center[step, idx, 0], ob.center[step, idx, 1], ob.heading[step, idx],
                           ob.length[idx], ob.width[idx])
    return shapely.polygons(corners), idx


def _ego_polygon(x, y, heading, ego_length, ego_width):
    import shapely

    return shapely.polygons(rect_corners(x, y, heading, ego_length, ego_width))


def collides(scene: Scene, x: float, y: float, heading: float, step: int,
             ego_length: float = EGO_LENGTH, ego_width: float = EGO_WIDTH) -> bool:
    """Whether the ego rectangle (centred at (x, y), rotated by heading) intersects the true
    oriented rectangle of any obstacle present at absolute step ``step`` (touching counts).

    Computed with ``rect_overlap`` (NumPy separating axes), which agrees with shapely's
    ``intersects`` on the rectangles (tested on 20 000 random and near-contact pairs) and is
    faster: median 49 vs 63 us per call, p95 58 vs 101 us, on the bundled scenes
    (``tools/bench_collides.py``, this project's 2-core CPU)."""
    ob = scene.obstacles
    if step < 0 or step >= ob.n_steps:
        return False
    v = ob.valid[step]
    if not v.any():
        return False
    return bool(np.any(rect_overlap(x, y, heading, ego_length, ego_width, ob.center[step, v, 0], ob.center[step, v, 1],
                                    ob.heading[step, v], ob.length[v], ob.width[v])))


def collides_shapely(scene: Scene, x: float, y: float, heading: float, step: int,
                     ego_length: float = EGO_LENGTH, ego_width: float = EGO_WIDTH) -> bool:
    """``collides`` computed with shapely polygons (``intersects``): the reference it is checked
    against."""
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


# ---------------------------------------------------------------------------------------------
# road boundary (lanelet polygons)
# ---------------------------------------------------------------------------------------------

def drivable_area(scene: Scene):
    """The drivable area of the scene: the union of all lanelet polygons of its lanelet network
    (shapely geometry, made valid), closed morphologically by 1 cm (grown, united, shrunk back:
    numeric gaps between neighbouring lanelets vanish, the outline stays), built once and cached
    in ``scene.drivable``."""
    if scene.drivable is None:
        import shapely

        eps = 0.01
        polys = []
        for ll in scene.scenario.lanelet_network.lanelets:
            p = shapely.make_valid(ll.polygon.shapely_object)
            if not p.is_empty:
                polys.append(p.buffer(eps, join_style="mitre"))
        scene.drivable = (shapely.union_all(polys).buffer(-eps, join_style="mitre") if polys
                          else shapely.Polygon())
    return scene.drivable


def _drivable_buffered(scene: Scene, tol: float):
    import shapely

    key = round(float(tol), 6)
    g = scene._drivable_buffered.get(key)
    if g is None:
        g = drivable_area(scene)
        if key > 0:
            g = g.buffer(key)
        shapely.prepare(g)
        scene._drivable_buffered[key] = g
    return g


def off_road(scene: Scene, x: float, y: float, heading: float, ego_length: float = EGO_LENGTH,
             ego_width: float = EGO_WIDTH, tol: float = 0.3) -> bool:
    """Whether the ego rectangle (centred at (x, y), rotated by heading) is not inside the
    drivable area (``drivable_area``: union of the lanelet polygons) grown by ``tol`` metres.

    The tolerance absorbs lanelet polygons that do not quite cover the lane (coarse vertices,
    small gaps) and mirrors a vehicle's mirrors / body overhanging a kerb line."""
    import shapely

    return not bool(shapely.covers(_drivable_buffered(scene, tol), _ego_polygon(x, y, heading, ego_length, ego_width)))


def off_road_distance(scene: Scene, x: float, y: float, heading: float, ego_length: float = EGO_LENGTH,
                      ego_width: float = EGO_WIDTH, spacing: float = 0.25) -> float:
    """[m] how far the ego footprint reaches outside the drivable area (no tolerance): the largest
    distance to the area over points of the rectangle's boundary every ``spacing`` metres
    (0 when the footprint is inside)."""
    import shapely

    area = _drivable_buffered(scene, 0.0)
    c = rect_corners(x, y, heading, ego_length, ego_width)
    pts = []
    for a, b in zip(c, np.roll(c, -1, axis=0)):
        n = max(int(math.ceil(np.linalg.norm(b - a) / spacing)), 1)
        f = (np.arange(n) / n)[:, None]
        pts.append(a + f * (b - a))
    p = np.concatenate(pts)
    return float(np.max(shapely.distance(area, shapely.points(p))))



__all__ = ["ScenarioError", "Scene", "DtEstimate", "load_scenario", "load_scenario_bytes", "build_scene",
           "planning_problem_ids", "build_obstacles", "obstacle_boxes", "ego_duplicate_ids", "estimate_dt",
           "effective_dt", "extension_needed", "goal_reachable", "goal_speed_cap", "start_cannot_be_left", "is_goal_reached", "reached_path_end", "collides",
           "collides_shapely", "rect_overlap", "min_obstacle_distance", "min_center_distance", "drivable_area", "off_road",
           "off_road_distance", "scenario_id_of", "DT", "MAX_WINDOW_STEPS", "MAX_GOAL_WINDOW_STEPS", "PLAUSIBLE_DT", "V_BOX_MAX", "A_REACH"]
