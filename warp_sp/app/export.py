"""CommonRoad solution export of an executed closed-loop trajectory (``--export-solution DIR``).

The executed states of a record (``record["executed"]``: [step, x, y, heading, v, s, d] every
0.1 s from the initial state) become a ``commonroad.common.solution.Solution`` with one
``PlanningProblemSolution`` for the scene's planning problem, written with
``CommonRoadSolutionWriter``, so that results can be checked with CommonRoad's own tools.

* Vehicle model: point mass (``VehicleModel.PM``: position, velocity, velocity_y, the
  velocity split along the executed heading); vehicle type ``VW_VANAGON`` (the ego's
  dimensions, ``warp_sp.core.params.VehicleParams``); cost function ``CostFunction.WX1`` is a label
  required by the format (our cost is Eq. 7 of the paper, recorded in the run's records).
* Time steps are those of the scenario file: where the recorded trajectories have another step
  than 0.1 s (``Scene.dt_source``), the executed states are interpolated linearly onto the
  file's steps k * dt_source, from the planning problem's initial time step on.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Optional

import numpy as np


def file_step_rows(record: dict, scene) -> np.ndarray:
    """(n, 5) float64 [time_step, x, y, heading, speed] of the executed states on the scenario
    file's time steps (k * dt_source from the planning problem's initial time step on, linear
    interpolation between executed 0.1 s states, the heading unwrapped): the states of the
    exported solution, with the executed heading that a point-mass state does not carry.
    ``scene`` needs ``dt``, ``dt_source`` and ``planning_problem`` (CommonRoad's)."""
    ex = np.asarray(record.get("executed") or [], float)
    if ex.ndim != 2 or len(ex) < 1:
        raise ValueError(f"{record.get('scenario_id')}: the record has no executed states")
    steps = ex[:, 0]
    r = float(scene.dt_source) / float(scene.dt)  # source step -> scene step
    init = scene.planning_problem.initial_state
    k0 = init.time_step.start if hasattr(init.time_step, "start") else init.time_step
    k0 = int(k0 or 0)
    k_end = int(math.floor(steps[-1] / r + 1e-6))
    ks = np.arange(k0, max(k_end, k0) + 1)
    j = np.clip(ks * r, steps[0], steps[-1])  # scene steps of the file's steps
    return np.stack([ks.astype(float), np.interp(j, steps, ex[:, 1]), np.interp(j, steps, ex[:, 2]),
                     np.interp(j, steps, np.unwrap(ex[:, 3])), np.interp(j, steps, ex[:, 4])], axis=1)


def solution_states(record: dict, scene) -> list:
    """(time_step, x, y, vx, vy) rows in the scenario file's time steps (``file_step_rows``, the
    speed split along the executed heading)."""
    return [(int(k), float(a), float(b), float(s * math.cos(t)), float(s * math.sin(t)))
            for k, a, b, t, s in file_step_rows(record, scene)]


def make_solution(record: dict, scene, computation_time: Optional[float] = None):
    """The CommonRoad ``Solution`` of one executed run."""
    from commonroad.common.solution import (CostFunction, PlanningProblemSolution, PMState, Solution, VehicleModel,
                                            VehicleType)
    from commonroad.scenario.trajectory import Trajectory

    rows = solution_states(record, scene)
    states = [PMState(time_step=k, position=np.array([x, y]), velocity=vx, velocity_y=vy) for k, x, y, vx, vy in rows]
    traj = Trajectory(initial_time_step=rows[0][0], state_list=states)
    pps = PlanningProblemSolution(planning_problem_id=int(scene.planning_problem.planning_problem_id),
                                  vehicle_model=VehicleModel.PM, vehicle_type=VehicleType.VW_VANAGON,
                                  cost_function=CostFunction.WX1, trajectory=traj)
    return Solution(scene.scenario.scenario_id, [pps], computation_time=computation_time)


def write_solution(record: dict, scene, out_dir, computation_time: Optional[float] = None) -> Path:
    """Write ``solution_<vehicle/cost id>_<scenario id>.xml`` (CommonRoad's naming) into out_dir;
    returns its path."""
    from commonroad.common.solution import CommonRoadSolutionWriter

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sol = make_solution(record, scene, computation_time)
    name = f"solution_{sol.benchmark_id}.xml"
    CommonRoadSolutionWriter(sol).write_to_file(output_path=str(out_dir), filename=name, overwrite=True)
    return out_dir / name


def read_solution(path):
    """The ``Solution`` in a CommonRoad solution XML."""
    from commonroad.common.solution import CommonRoadSolutionReader

    return CommonRoadSolutionReader.open(str(path))


__all__ = ["file_step_rows", "solution_states", "make_solution", "write_solution", "read_solution"]
