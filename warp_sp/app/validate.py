"""CommonRoad's own checkers on an executed closed-loop run (``--validate commonroad``).

Needs the optional extra ``commonroad-drivability-checker`` (``pip install -e '.[commonroad]'``);
``commonroad_dc`` is imported only here and only when a validation is asked for, so the default
path never loads it.  ``validate_run(record, scene)`` checks the run's CommonRoad solution
(``warp_sp.app.export``: point-mass states ``VehicleModel.PM``, vehicle type ``VW_VANAGON``, on the
scenario file's time steps) with two of CommonRoad's checkers and returns a ``CommonRoadValidation``:

* **collision-free** (``COLLISION_CHECK``): CommonRoad's collision checker
  (``commonroad_dc.pycrcc.CollisionChecker``) holding every obstacle of the scenario as
  ``create_collision_object`` makes it (dynamic obstacles time-variant over their recorded time
  steps, with their own shapes: rectangles, circles, polygons; static ones at every time step),
  against the ego as a time-variant object of the solution's states with the vehicle type's
  rectangle (``TrajectoryPrediction`` of the solution's trajectory, as
  ``commonroad_dc.feasibility.solution_checker.obstacle_collision`` builds it).  Two deliberate
  departures from ``obstacle_collision``: each ego state gets the executed heading (a point-mass
  state has none, and CommonRoad would take atan2(v_y, v_x), which turns a standing ego to 0 rad;
  while it moves the two are the same angle), and the obstacles that *are* the recorded ego
  (``Scene.ego_duplicate_ids``, removed from our scenes too) are left out.
* **feasible** (``FEASIBILITY_CHECK``): CommonRoad's trajectory feasibility checker
  (``commonroad_dc.feasibility.feasibility_checker.trajectory_feasibility``) for the solution's
  vehicle model and type (``VehicleDynamics.PM(VW_VANAGON)``: for each pair of consecutive states an
  acceleration within the friction circle |a| <= a_max = 11.5 m/s^2 must reproduce the next
  position and velocity within 0.02), with dt the file's real time step (``Scene.dt_source``;
  CommonRoad's ``valid_solution`` takes the header's dt, which is wrong in some recorded data
  sets, e.g. SinD's files say 0.1 s and are recorded at 0.5 s).
* **valid**: both.  This is not CommonRoad's whole ``valid_solution``, which also asks for the
  goal and for staying inside the road boundary: the record's own outcome says those.

A scene without CommonRoad objects (a ``warp_sp.scenes.scene_cache.CachedScene``) is validated
from its scenario file where one is given and exists, else it is "not validated (no CommonRoad
scenario)".  The result's ``as_record()`` gives the few record keys of ``RECORD_KEYS``.
"""
from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Optional

import numpy as np

from ..core.errors import UsageError

#: the choices of ``--validate``
VALIDATE_MODES = ("none", "commonroad")
EXTRA_HINT = "pip install -e '.[commonroad]'"
#: the one-line error of ``--validate commonroad`` without the extra
MISSING_EXTRA = f"--validate commonroad needs the extra: {EXTRA_HINT}"
COLLISION_CHECK = "commonroad_dc.pycrcc.CollisionChecker (create_collision_object of the scenario's obstacles)"
FEASIBILITY_CHECK = "commonroad_dc.feasibility.feasibility_checker.trajectory_feasibility"
#: the keys a validated record gets (``CommonRoadValidation.as_record``)
RECORD_KEYS = ("cr_valid", "cr_collision_free", "cr_feasible", "cr_reason", "cr_ms")
NO_SCENARIO = "not validated (no CommonRoad scenario)"


@dataclass(frozen=True)
class CommonRoadValidation:
    """What CommonRoad's checkers say about one executed run (see the module docstring).

    valid / collision_free / feasible: None when the run was not validated (``reason`` says why).
    reason: "" for a valid run, else one line (the first colliding time step and obstacles, the
      first infeasible transition and what it needs, or why nothing was validated).
    collision_step: the first time step of the scenario file at which the ego meets an obstacle,
      collision_obstacles their ids; infeasible_step: the time step the first infeasible transition
      starts at.  n_states: solution states checked; dt: [s] the feasibility checker's step;
      seconds: the validation's wall time."""

    valid: Optional[bool]
    collision_free: Optional[bool]
    feasible: Optional[bool]
    reason: str = ""
    collision_step: Optional[int] = None
    collision_obstacles: tuple = ()
    infeasible_step: Optional[int] = None
    n_states: int = 0
    dt: Optional[float] = None
    seconds: float = 0.0

    def __post_init__(self) -> None:
        verdicts = (self.valid, self.collision_free, self.feasible)
        if all(v is None for v in verdicts):
            if not self.reason:
                raise ValueError("CommonRoadValidation: a run that was not validated needs a reason")
            return
        if any(v is None for v in verdicts):
            raise ValueError(f"CommonRoadValidation: valid, collision_free and feasible are all set or all None, "
                             f"got {verdicts}")
        if bool(self.valid) != (bool(self.collision_free) and bool(self.feasible)):
            raise ValueError(f"CommonRoadValidation: valid must be collision_free and feasible, got {verdicts}")
        if (self.collision_step is None) != bool(self.collision_free):
            raise ValueError("CommonRoadValidation: collision_step is set exactly when there is a collision")
        if (self.infeasible_step is None) != bool(self.feasible):
            raise ValueError("CommonRoadValidation: infeasible_step is set exactly when a transition is infeasible")
        if self.valid == bool(self.reason):
            raise ValueError("CommonRoadValidation: the reason is empty exactly for a valid run")

    @property
    def validated(self) -> bool:
        return self.valid is not None

    def as_record(self) -> dict:
        """The record keys (``RECORD_KEYS``)."""
        return {"cr_valid": self.valid, "cr_collision_free": self.collision_free, "cr_feasible": self.feasible,
                "cr_reason": self.reason, "cr_ms": round(1e3 * self.seconds, 3)}


def not_validated(reason: str) -> CommonRoadValidation:
    """The result of a run that was not validated, saying why."""
    return CommonRoadValidation(None, None, None, reason=reason)


def check_available() -> None:
    """Raise ``UsageError`` (``MISSING_EXTRA``: one line) where commonroad_dc cannot be imported."""
    try:
        import commonroad_dc.pycrcc  # noqa: F401
        import commonroad_dc.feasibility.feasibility_checker  # noqa: F401
    except ImportError:
        raise UsageError(MISSING_EXTRA) from None


def checker_version() -> str:
    """The installed commonroad-drivability-checker version (for the manifest)."""
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("commonroad-drivability-checker")
    except PackageNotFoundError:
        return "?"


def add_validate_argument(ap) -> None:
    """``--validate {none,commonroad}`` of ``eval.sweep`` and ``eval.closed_loop``."""
    ap.add_argument("--validate", choices=VALIDATE_MODES, default="none",
                    help="check every executed run with CommonRoad's own collision checker and trajectory "
                         "feasibility checker (commonroad: the record gets cr_valid, cr_collision_free, cr_feasible, "
                         f"cr_reason, cr_ms; needs the extra: {EXTRA_HINT}) or not (none, default)")


# ------------------------------------------------------------------------------------------------
# the scenario of a scene
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _CommonRoadView:
    """What the export and the checkers read from a scene (``warp_sp.app.export`` takes it as a scene)."""

    scenario: object
    planning_problem: object
    dt: float
    dt_source: float
    exclude_ids: frozenset


@functools.lru_cache(maxsize=4)
def _read_file(path: str):
    from ..scenes.scenario import load_scenario
    return load_scenario(path)


def _view(scene, scenario_file=None) -> Optional[_CommonRoadView]:
    """The scene's CommonRoad scenario and planning problem: its own (a built ``Scene``), else read
    from ``scenario_file`` (the planning problem the scene was built for, by default the smallest
    id, as ``build_scene`` picks it); None without either."""
    exclude = frozenset(int(i) for i in (getattr(scene, "ego_duplicate_ids", None) or ()))
    scenario, pp = getattr(scene, "scenario", None), getattr(scene, "planning_problem", None)
    if scenario is None or pp is None:
        if not scenario_file or not Path(scenario_file).is_file():
            return None
        scenario, pps = _read_file(str(scenario_file))
        ppd = pps.planning_problem_dict
        pid = getattr(scene, "planning_problem_id", None)
        pp = ppd[pid] if pid in ppd else ppd[sorted(ppd)[0]]
    return _CommonRoadView(scenario, pp, float(scene.dt), float(scene.dt_source), exclude)


# ------------------------------------------------------------------------------------------------
# the checks
# ------------------------------------------------------------------------------------------------
def validate_run(record: dict, scene, scenario_file=None) -> CommonRoadValidation:
    """CommonRoad's verdict on one executed run: ``record["executed"]`` (a closed-loop record) on
    ``scene`` (the scene it ran on; ``scenario_file``: where a scene without CommonRoad objects
    comes from).  Raises ``UsageError`` without the extra; a checker that raises gives a result
    that was not validated, with the exception in its reason."""
    check_available()
    t0 = time.perf_counter()
    if not record.get("executed"):
        return not_validated("not validated (the record has no executed states)")
    view = _view(scene, scenario_file)
    if view is None:
        return not_validated(NO_SCENARIO)
    from .export import file_step_rows, make_solution

    try:
        rows = file_step_rows(record, view)
        sol = make_solution(record, view)
        pps = sol.planning_problem_solutions[0]
        hit = _first_collision(view, pps, rows)
        bad = _first_infeasible(pps, view.dt_source)
    except Exception as e:  # noqa: BLE001  a checker failing on one run is recorded, never fatal
        msg = str(e).strip().splitlines()[0][:200] if str(e).strip() else ""
        return not_validated(f"not validated (CommonRoad checker failed: {type(e).__name__}: {msg})")
    reasons = []
    if hit is not None:
        step, ids = hit
        reasons.append(f"collision at time step {step} with obstacle {', '.join(str(i) for i in ids) or '?'}")
    if bad is not None:
        reasons.append(bad[1])
    return CommonRoadValidation(valid=hit is None and bad is None, collision_free=hit is None, feasible=bad is None,
                                reason="; ".join(reasons), collision_step=None if hit is None else hit[0],
                                collision_obstacles=() if hit is None else tuple(hit[1]),
                                infeasible_step=None if bad is None else bad[0], n_states=len(rows),
                                dt=view.dt_source, seconds=time.perf_counter() - t0)


def validation_fields(record: dict, scene, scenario_file=None) -> dict:
    """The record keys (``RECORD_KEYS``) of ``validate_run``; {} for a skipped record."""
    if record.get("skipped"):
        return {}
    return validate_run(record, scene, scenario_file).as_record()


def _obstacle_objects(scenario, exclude: frozenset) -> list:
    """[(obstacle id, pycrcc collision object)] of the scenario's obstacles, as
    ``create_collision_checker`` adds them (dynamic: time-variant; static: their initial shape)."""
    from commonroad_dc.collision.collision_detection.pycrcc_collision_dispatch import create_collision_object

    return [(int(ob.obstacle_id), create_collision_object(ob))
            for ob in list(scenario.dynamic_obstacles) + list(scenario.static_obstacles)
            if int(ob.obstacle_id) not in exclude]


def _ego_object(pps, rows: np.ndarray):
    """The ego's time-variant collision object: the solution's states with the executed heading
    (``rows[:, 3]``) and the vehicle type's rectangle, through CommonRoad's ``TrajectoryPrediction``."""
    from commonroad.prediction.prediction import TrajectoryPrediction
    from commonroad.scenario.state import CustomState
    from commonroad.scenario.trajectory import Trajectory
    from commonroad_dc.collision.collision_detection.pycrcc_collision_dispatch import create_collision_object
    from commonroad_dc.feasibility.vehicle_dynamics import VehicleDynamics

    shape = VehicleDynamics.from_model(pps.vehicle_model, pps.vehicle_type).shape
    # a PMState's orientation is atan2(v_y, v_x) (0 rad for a standing ego): the same states with
    # the executed heading instead
    states = [CustomState(time_step=int(st.time_step), position=np.array(st.position, float),
                          orientation=float(math.remainder(float(th), 2 * math.pi)))
              for st, th in zip(pps.trajectory.state_list, rows[:, 3])]
    traj = Trajectory(initial_time_step=states[0].time_step, state_list=states)
    return create_collision_object(TrajectoryPrediction(trajectory=traj, shape=shape))


def _first_collision(view: _CommonRoadView, pps, rows: np.ndarray) -> Optional[tuple]:
    """None when CommonRoad's collision checker finds the ego free of every obstacle, else (the
    first colliding time step, the ids of the obstacles it meets there)."""
    from commonroad_dc.pycrcc import CollisionChecker, TimeVariantCollisionObject

    objects = _obstacle_objects(view.scenario, view.exclude_ids)
    cc = CollisionChecker()
    for _, co in objects:
        cc.add_collision_object(co)
    ego = _ego_object(pps, rows)
    if not cc.collide(ego):
        return None
    for k in range(ego.time_start_idx(), ego.time_end_idx() + 1):  # where and with what, step by step
        ego_k = ego.obstacle_at_time(k)
        if ego_k is None or not cc.time_slice(k).collide(ego_k):
            continue
        ids = []
        for oid, co in objects:
            co_k = co.obstacle_at_time(k) if isinstance(co, TimeVariantCollisionObject) else co
            if co_k is not None and co_k.collide(ego_k):
                ids.append(oid)
        return k, ids
    return ego.time_start_idx(), []  # the checker's verdict stands even where no single step shows it


def _first_infeasible(pps, dt: float) -> Optional[tuple]:
    """None when CommonRoad's trajectory feasibility checker accepts every transition of the
    solution, else (the time step the first infeasible transition starts at, one line: what that
    transition needs, computed from the two states for the message only)."""
    from commonroad_dc.feasibility.feasibility_checker import trajectory_feasibility
    from commonroad_dc.feasibility.vehicle_dynamics import VehicleDynamics

    states = pps.trajectory.state_list
    if len(states) < 2:  # no transition to check (CommonRoad's checker needs one)
        return None
    vd = VehicleDynamics.from_model(pps.vehicle_model, pps.vehicle_type)
    ok, inputs = trajectory_feasibility(pps.trajectory, vd, dt)
    if ok:
        return None
    i = len(inputs.state_list) - 1  # the transition states[i] -> states[i + 1] failed
    a, b = states[i], states[i + 1]
    need = np.hypot(b.velocity - a.velocity, b.velocity_y - a.velocity_y) / dt  # the velocity change's |a|
    x0, x1 = vd.state_to_array(a)[0], vd.state_to_array(b)[0]
    u = vd.input_to_array(inputs.state_list[i])[0]  # CommonRoad's best input for the transition
    sim = vd.forward_simulation(np.array(x0, float), np.array(u, float), dt, throw=False)
    got = (f"its best input |u| = {np.linalg.norm(u):.2f} m/s^2 misses the next state by "
           f"{np.max(np.abs(np.asarray(x1, float) - sim)):.3f} (tolerance 0.02)" if sim is not None
           else f"its best input |u| = {np.linalg.norm(u):.2f} m/s^2 is not admissible")
    return int(a.time_step), (f"infeasible for {pps.vehicle_model.name} ({pps.vehicle_type.name}) from time step "
                              f"{a.time_step} to {b.time_step}: the velocity change needs |a| = {need:.2f} m/s^2 "
                              f"(friction circle {float(vd.parameters.longitudinal.a_max):g}); {got}")


# ------------------------------------------------------------------------------------------------
# tables
# ------------------------------------------------------------------------------------------------
def valid_share(records: Iterable[dict]) -> tuple:
    """(share of the validated records that are CommonRoad-valid or None, number validated): the
    table's "CommonRoad-valid" column; records without a verdict (not validated, skipped) are left out."""
    verdicts = [r.get("cr_valid") for r in records if r.get("cr_valid") is not None]
    return (sum(1 for v in verdicts if v) / len(verdicts) if verdicts else None), len(verdicts)


__all__ = ["CommonRoadValidation", "validate_run", "validation_fields", "not_validated", "check_available",
           "checker_version", "add_validate_argument", "valid_share", "VALIDATE_MODES", "RECORD_KEYS",
           "MISSING_EXTRA", "EXTRA_HINT", "NO_SCENARIO", "COLLISION_CHECK", "FEASIBILITY_CHECK"]
