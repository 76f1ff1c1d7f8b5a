"""What the closed loop, the planners and the recorder ask of a scene: one declared interface.

Two kinds of scene implement it: ``warp_sp.scenes.scenario.Scene`` (built from a CommonRoad file;
its checks are CommonRoad's goal test and shapely's geometry) and
``warp_sp.scenes.scene_cache.CachedScene`` (loaded from the scene cache; NumPy checks, no
CommonRoad).  Code that runs a scene calls these attributes and methods and never asks which kind
it holds.  Steps are absolute scenario steps of ``dt`` = 0.1 s; lengths in metres, angles in
radians, speeds in m/s.
"""
from __future__ import annotations

from typing import Optional, Protocol, runtime_checkable

import numpy as np

from ..core.containers import EgoState, ObstaclePrediction, PlanningProblem, ReferencePath


@runtime_checkable
class SceneLike(Protocol):
    scenario_id: str
    path: ReferencePath  # the reference path with its drivable corridor
    obstacles: ObstaclePrediction  # the recorded obstacles, a perfect prediction
    initial_state: EgoState  # the ego's Frenet start state
    initial_pose: tuple  # (x, y, heading, speed) at t_start
    v_target: float  # [m/s] the cost's target speed
    n_steps: int  # absolute end step of the time budget (the loop runs while step < n_steps)
    t_start: int  # absolute step of the initial state
    dt: float  # [s] the planner's step
    dt_source: float  # [s] the recording's own step (goal intervals are in its time base)
    capped: bool  # the time budget was cut to a 15 s window
    s_route_end: float  # [m] arc length of the route's end along the path
    s_map_end: float  # [m] arc length where the mapped road ends along the path (inf: it does not)
    goal_reachable: Optional[bool]  # the goal can be met in the window (``warp_sp.scenes.scenario.goal_reachable``)
    has_bev: bool  # whether ``bev_scene`` can be built

    def problem(self, ego: EgoState, t0: int) -> PlanningProblem:
        """The evaluator's planning problem of a plan that starts at step t0 in ``ego``."""

    def collides(self, x: float, y: float, heading: float, step: int, ego_length: float,
                 ego_width: float) -> bool:
        """Whether the ego rectangle overlaps an obstacle's rectangle at ``step`` (touching counts)."""

    def min_obstacle_distance(self, x: float, y: float, heading: float, step: int, ego_length: float,
                              ego_width: float) -> float:
        """[m] the smallest rectangle-to-rectangle distance at ``step`` (inf without obstacles)."""

    def min_center_distance(self, x: float, y: float, step: int) -> float:
        """[m] the smallest centre distance at ``step`` (the cost's proximity term; inf without obstacles)."""

    def off_road(self, x: float, y: float, heading: float, ego_length: float, ego_width: float) -> bool:
        """Whether the ego rectangle leaves the lanelets' drivable area by more than 0.3 m."""

    def is_goal_reached(self, x: float, y: float, heading: float, speed: float, step: int) -> bool:
        """CommonRoad's goal test of the ego state at ``step``."""

    def reached_path_end(self, s: float) -> bool:
        """Whether the arc length ``s`` is within 3 m of the route's end."""

    def goal_windows(self) -> list:
        """The goal states' time windows in planner steps, [(k_lo, k_hi)] (None: no time window)."""

    def goal_speeds(self) -> list:
        """The goal states' speed intervals [(v_lo, v_hi)] [m/s], in the order of ``goal_windows`` (None: none)."""

    @property
    def bev_scene(self):
        """The ``warp_sp.scenes.bev.BevScene`` (map arrays and obstacle boxes) of the scene."""

    @property
    def bev_origin(self) -> np.ndarray:
        """[m] world position of the BEV map's (0, 0)."""


__all__ = ["SceneLike"]
