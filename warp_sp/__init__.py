"""warp_sp: the Sparse Planner and its baselines on a batched NVIDIA Warp evaluator.

The public face, imported lazily (``import warp_sp`` loads neither Warp nor torch)::

    from warp_sp import BatchEvaluator, EvalConfig, PlanningProblem, make_planner

The rooms: ``warp_sp.core`` (parameters, containers, Eq. 7, the evaluator and its float64
oracle), ``warp_sp.scenes`` (CommonRoad scenes, the scene cache, splits, the BEV),
``warp_sp.planners`` (FOP, FISS+, SP and its CVAE, the safety layer, the registry),
``warp_sp.sim`` (the closed loop, lockstep, local and Ray runners) and ``warp_sp.app`` (command-line
plumbing, run folders, plots, solution export), which the library itself never imports.
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    "BatchEvaluator": "core.evaluator",
    "EvalConfig": "core.params", "CostWeights": "core.params", "VehicleParams": "core.params",
    "SamplingGrid": "core.params", "COST_PRESETS": "core.params",
    "EgoState": "core.containers", "ObstaclePrediction": "core.containers", "PlanningProblem": "core.containers",
    "ReferencePath": "core.containers",
    "reference_path_from_polyline": "core.refpath",
    "PlanContext": "planners.base", "PlanResult": "planners.base", "Sampler": "planners.base",
    "Planner": "planners.base",
    "GridSampler": "planners.sampling", "SamplingPlanner": "planners.sampling",
    "PlannerOptions": "planners.registry", "PlannerSpec": "planners.registry", "register": "planners.registry",
    "make_planner": "planners.registry", "planner_specs": "planners.registry",
    "SafetyConfig": "planners.safety",
    "SceneLike": "scenes.protocol", "build_scene": "scenes.scenario", "SceneCache": "scenes.scene_cache",
    "run_scenario": "sim.closed_loop", "Episode": "sim.closed_loop", "Lockstep": "sim.lockstep",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    where = _EXPORTS.get(name)
    if where is None:
        raise AttributeError(f"module 'warp_sp' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{where}"), name)
    globals()[name] = value
    return value


def __dir__() -> list:
    return sorted(set(globals()) | set(__all__))
