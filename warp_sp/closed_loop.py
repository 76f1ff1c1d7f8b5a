"""Closed-loop simulation of a planner on a scene (method notes 1.6, the FISS+ protocol).

Every cycle (0.1 s) the planner gets the current Frenet state as a ``PlanningProblem``; the ego
then jumps to row 1 of the chosen plan (0.1 s later) and that row's full Frenet state is the
next start state: no re-projection, controller or noise.  A cycle without a plan ends the run
as a failure (an old plan is never kept alive).  After each move the executed pose is checked
independently of the planner against the obstacles' true oriented rectangles (shapely), then
the CommonRoad goal, then the end of the reference path, then the time budget.

Outcomes (``record["reason"]``):
  success: "goal_reached" (CommonRoad GoalRegion.is_reached), "path_end" (within 3 m of the
           route end), "window_end" (the end of a capped 15 s window reached without failure,
           only for scenes with ``scene.capped``; see ``warp_sp.scenario``);
  failure: "no_feasible_trajectory", "collision", "timeout", "planner_error" (an exception in
           ``plan``, its text in ``record["error"]``).
"""
from __future__ import annotations

import json
import math
import os
import time
import traceback
from pathlib import Path
from typing import Callable, Iterable, Optional, Union

import numpy as np

from .containers import TRAJ, EgoState
from .params import CostWeights
from .planning import PlanContext
from .scenario import (EGO_LENGTH, EGO_WIDTH, Scene, ScenarioError, build_scene, collides, is_goal_reached,
                       min_center_distance, min_obstacle_distance, reached_path_end, scenario_id_of)

SUCCESS_REASONS = ("goal_reached", "path_end", "window_end")
FAILURE_REASONS = ("no_feasible_trajectory", "collision", "timeout", "planner_error")


def executed_cost(v_target: float, s_d, s_dd, d, d_dd, s_ddd, d_ddd, min_center_dist,
                  weights: CostWeights = CostWeights(), dt: float = 0.1) -> dict:
    """Eq. 7 of the executed trajectory (n executed 0.1 s states).

    J = w_V sum (v_t - s_d)^2 dt + w_A sum (s_dd^2 + d_dd^2) dt + w_J sum (s_ddd^2 + d_ddd^2) dt
      + w_D sum max_i exp(-w_dist dist_i) dt + w_LC sum d^2 dt + w_T t_f,     t_f = n dt.

    All inputs are (n,) arrays per executed step [SI units]; min_center_dist is the smallest
    ego-obstacle centre distance at that step [m] (inf where no obstacle is present, giving 0;
    max_i exp(-w dist_i) = exp(-w min_i dist_i)).  Returns the terms (named as
    ``warp_sp.params.COST_TERMS``) and "total"."""
    w = weights
    a = [np.asarray(x, dtype=np.float64).reshape(-1) for x in (s_d, s_dd, d, d_dd, s_ddd, d_ddd, min_center_dist)]
    n = len(a[0])
    if any(len(x) != n for x in a):
        raise ValueError("executed_cost: all arrays must have the same length")
    s_d, s_dd, d, d_dd, s_ddd, d_ddd, dist = a
    prox = np.where(np.isfinite(dist), np.exp(-w.w_dist * np.where(np.isfinite(dist), dist, 0.0)), 0.0)
    terms = {
        "speed": w.w_v * float(np.sum((v_target - s_d) ** 2)) * dt,
        "accel": w.w_a * float(np.sum(s_dd ** 2 + d_dd ** 2)) * dt,
        "jerk": w.w_j * float(np.sum(s_ddd ** 2 + d_ddd ** 2)) * dt,
        "obstacle": w.w_d * float(np.sum(prox)) * dt,
        "lateral": w.w_lc * float(np.sum(d ** 2)) * dt,
        "time": w.w_t * n * dt,
    }
    terms["total"] = float(sum(terms.values()))
    return terms


def _stats(ms: list) -> dict:
    if not ms:
        return {"mean_cycle_ms": None, "p95_cycle_ms": None, "std_cycle_ms": None, "max_cycle_ms": None}
    a = np.asarray(ms)
    return {"mean_cycle_ms": float(a.mean()), "p95_cycle_ms": float(np.percentile(a, 95)),
            "std_cycle_ms": float(a.std()), "max_cycle_ms": float(a.max())}


def _finite_or_none(x: float) -> Optional[float]:
    return float(x) if x is not None and math.isfinite(x) else None


def run_scenario(scene: Scene, planner, max_cycles: Optional[int] = None, progress: Optional[Callable] = None,
                 weights: CostWeights = CostWeights(), ego_length: float = EGO_LENGTH,
                 ego_width: float = EGO_WIDTH, window_end_is_success: bool = True,
                 keep_plans: bool = False) -> dict:
    """Run ``planner`` closed loop on ``scene``; returns a JSON-serialisable record.

    planner: ``warp_sp.planning.Planner`` (``reset()`` is called first).
    max_cycles: stop after this many cycles (failure "timeout" unless a success came first).
    progress: optional callback(step, record_so_far) after every cycle.
    weights: cost weights of the executed cost (Eq. 7).
    window_end_is_success: for capped scenes, reaching n_steps is "window_end" (success)
      instead of "timeout".
    keep_plans: also store every cycle's chosen trajectory (large) under "plans".

    Record keys: scenario_id, planner, success, reason, n_cycles, final_step, cycle_times_ms,
    mean/p95/std/max_cycle_ms, J_total, J_terms, mean_plan_cost, min_obstacle_distance
    (rectangle distance [m], None if never any obstacle), n_fallback, fallback_rate,
    mean_n_evaluated, mean_n_validated, mean_n_feasible, stage_ms (mean ms per timing key),
    executed (list of [step, x, y, heading, v, s, d], initial state first), goal_reached,
    path_end_reached, capped, n_steps, t_start, v_target, error."""
    planner.reset()
    dt = scene.dt
    step = int(scene.t_start)
    ego = EgoState(**vars(scene.initial_state))
    x, y, th, v = (float(u) for u in scene.initial_pose)
    poses = [[x, y, th]]
    executed = [[step, x, y, th, v, ego.s, ego.d]]
    cycle_ms: list = []
    plan_costs: list = []
    n_eval: list = []
    n_val: list = []
    n_feas: list = []
    n_fallback = 0
    stage_sum: dict = {}
    # per executed step (the start state of each cycle = row 0 of that cycle's plan)
    rows0: list = []
    dists: list = []
    min_rect = math.inf
    plans: list = []
    reason, success, error = None, False, None
    goal_hit = path_end_hit = False
    limit = scene.n_steps - scene.t_start
    if max_cycles is not None:
        limit = min(limit, int(max_cycles))
    n_cycles = 0
    while True:
        if n_cycles >= limit:
            if scene.capped and window_end_is_success and step >= scene.n_steps:
                reason, success = "window_end", True
            else:
                reason = "timeout"
            break
        ctx = PlanContext(problem=scene.problem(ego, t0=step), step=step,
                          ego_poses=np.asarray(poses, dtype=np.float64), scene=scene)
        t = time.perf_counter()
        try:
            res = planner.plan(ctx)
        except Exception as e:  # noqa: BLE001 - a crashing planner is a recorded failure
            cycle_ms.append((time.perf_counter() - t) * 1e3)
            reason, error = "planner_error", f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=5)}"
            break
        cycle_ms.append((time.perf_counter() - t) * 1e3)
        n_eval.append(int(res.n_evaluated))
        n_val.append(int(res.n_validated))
        n_feas.append(int(res.n_feasible))
        n_fallback += int(bool(res.fallback))
        for k, val in (res.timings or {}).items():
            stage_sum[k] = stage_sum.get(k, 0.0) + float(val)
        traj = None if res.trajectory is None else np.asarray(res.trajectory, dtype=np.float64)
        if not res.success or traj is None or traj.ndim != 2 or len(traj) < 2:
            reason = "no_feasible_trajectory"
            break
        n_cycles += 1
        plan_costs.append(float(res.cost))
        if keep_plans:
            plans.append(traj.tolist())
        r0, r1 = traj[0], traj[1]
        rows0.append(r0)
        dists.append(min_center_distance(scene, float(r0[TRAJ["x"]]), float(r0[TRAJ["y"]]), step))
        # move: the ego jumps to plan point 1 with its full Frenet state
        ego = EgoState(s=float(r1[TRAJ["s"]]), s_d=float(r1[TRAJ["s_d"]]), s_dd=float(r1[TRAJ["s_dd"]]),
                       d=float(r1[TRAJ["d"]]), d_d=float(r1[TRAJ["d_d"]]), d_dd=float(r1[TRAJ["d_dd"]]))
        x, y, th, v = (float(r1[TRAJ[k]]) for k in ("x", "y", "theta", "v"))
        step += 1
        poses.append([x, y, th])
        executed.append([step, x, y, th, v, ego.s, ego.d])
        min_rect = min(min_rect, min_obstacle_distance(scene, x, y, th, step, ego_length, ego_width))
        if progress is not None:
            progress(step, {"n_cycles": n_cycles})
        if collides(scene, x, y, th, step, ego_length, ego_width):
            reason = "collision"
            break
        if is_goal_reached(scene, x, y, th, v, step):
            reason, success, goal_hit = "goal_reached", True, True
            break
        if reached_path_end(scene, ego.s):
            reason, success, path_end_hit = "path_end", True, True
            break

    if rows0:
        R = np.asarray(rows0)
        terms = executed_cost(scene.v_target, R[:, TRAJ["s_d"]], R[:, TRAJ["s_dd"]], R[:, TRAJ["d"]],
                              R[:, TRAJ["d_dd"]], R[:, TRAJ["s_ddd"]], R[:, TRAJ["d_ddd"]], np.asarray(dists),
                              weights, dt)
    else:
        terms = executed_cost(scene.v_target, *([[]] * 7), weights=weights, dt=dt)
    n_plans = max(len(cycle_ms), 1)
    rec = {
        "scenario_id": scene.scenario_id,
        "planner": getattr(planner, "name", type(planner).__name__),
        "success": bool(success),
        "reason": reason,
        "n_cycles": n_cycles,
        "final_step": step,
        "t_start": scene.t_start,
        "n_steps": scene.n_steps,
        "capped": bool(scene.capped),
        "v_target": float(scene.v_target),
        "goal_reached": goal_hit,
        "path_end_reached": path_end_hit,
        "cycle_times_ms": [round(c, 4) for c in cycle_ms],
        **_stats(cycle_ms),
        "J_total": terms["total"],
        "J_terms": {k: v_ for k, v_ in terms.items() if k != "total"},
        "mean_plan_cost": float(np.mean(plan_costs)) if plan_costs else None,
        "min_obstacle_distance": _finite_or_none(min_rect),
        "n_fallback": int(n_fallback),
        "fallback_rate": n_fallback / n_plans if cycle_ms else None,
        "mean_n_evaluated": float(np.mean(n_eval)) if n_eval else None,
        "mean_n_validated": float(np.mean(n_val)) if n_val else None,
        "mean_n_feasible": float(np.mean(n_feas)) if n_feas else None,
        "stage_ms": {k: 1e3 * s / n_plans for k, s in stage_sum.items()},
        "executed": [[int(e[0])] + [round(float(u), 5) for u in e[1:]] for e in executed],
        "error": error,
    }
    if keep_plans:
        rec["plans"] = plans
    return rec


def done_ids(out_jsonl: Path) -> set:
    """Scenario ids already in a JSON-lines results file (a line cut by a kill is ignored)."""
    out_jsonl = Path(out_jsonl)
    done = set()
    if not out_jsonl.exists():
        return done
    with open(out_jsonl) as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                done.add(json.loads(line)["scenario_id"])
            except (json.JSONDecodeError, KeyError):
                continue  # a line cut by a kill: redone
    return done


def _repair_tail(out_jsonl: Path) -> None:
    """Drop a last line cut by a kill (no trailing newline / invalid JSON) before appending."""
    if not out_jsonl.exists():
        return
    data = out_jsonl.read_bytes()
    if not data or data.endswith(b"\n"):
        return
    cut = data.rfind(b"\n") + 1
    with open(out_jsonl, "wb") as f:
        f.write(data[:cut])


def run_many(scenes_or_paths: Iterable[Union[Scene, str, os.PathLike]], make_planner: Callable[[], object],
             out_jsonl: Union[str, os.PathLike], resume: bool = True, progress: bool = True,
             scene_kwargs: Optional[dict] = None, **run_kwargs) -> list:
    """Run many scenarios, one JSON line per scenario in ``out_jsonl`` (flushed after each).

    scenes_or_paths: Scene objects or scenario file paths (loaded with ``build_scene``).
    make_planner: () -> Planner, called once; ``run_scenario`` resets it per scenario.
    resume: skip scenario ids already in the file (otherwise the file is overwritten).
    A file that fails to load is written as {"scenario_id", "skipped": true, "reason"}.
    Returns the records written by this call."""
    from tqdm import tqdm

    out = Path(out_jsonl)
    out.parent.mkdir(parents=True, exist_ok=True)
    items = list(scenes_or_paths)
    if resume:
        _repair_tail(out)
        done = done_ids(out)
    else:
        done = set()
        out.write_text("")
    planner = make_planner()
    written = []

    def _sid(it) -> str:
        return it.scenario_id if isinstance(it, Scene) else scenario_id_of(it)

    todo = [it for it in items if _sid(it) not in done]
    bar = tqdm(todo, disable=not progress, desc="scenarios", unit="scn")
    n_ok = 0
    with open(out, "a") as f:
        for it in bar:
            sid = _sid(it)
            if isinstance(it, Scene):
                scene = it
            else:
                try:
                    scene = build_scene(it, **(scene_kwargs or {}))
                except ScenarioError as e:
                    rec = {"scenario_id": sid, "skipped": True, "reason": str(e)}
                    f.write(json.dumps(rec) + "\n")
                    f.flush()
                    written.append(rec)
                    continue
            rec = run_scenario(scene, planner, **run_kwargs)
            n_ok += int(rec["success"])
            f.write(json.dumps(rec) + "\n")
            f.flush()
            written.append(rec)
            bar.set_postfix(success=f"{n_ok}/{len(written)}")
    return written


def load_records(path: Union[str, os.PathLike]) -> list:
    """All JSON-line records of a results file (skipped ones included)."""
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


__all__ = ["run_scenario", "run_many", "executed_cost", "load_records", "SUCCESS_REASONS", "FAILURE_REASONS"]
