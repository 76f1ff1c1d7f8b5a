"""Pictures of one closed-loop run: ``python -m eval.closed_loop ... --plot`` (PNG) and
``--animate`` (GIF with matplotlib's PillowWriter, or MP4 with ffmpeg).

Recording: ``CycleRecorder`` wraps a planner (what ``run_scenario`` sees) and an
``EvaluatorTap`` wraps the evaluator the planner was built on.  Per cycle they keep, on the
host, every candidate end state the planner had evaluated (all of a FISS+ search, SP's samples
and its fallback grid), its cost (+inf where infeasible) and rejection bitmask
(``warp_sp.core.containers.REJECT_*``), the chosen plan and whether it came from the fallback.
The copies are N floats per call; a run recorded this way is not a timing run (the manifest
says so).  Candidate trajectories are rolled out only for the cycles that are drawn, after
the run, with the same evaluator (``candidate_paths``).

Drawing: ``plot_run`` (overview of the run + one cycle in detail) and ``animate_run`` (one
frame per cycle): road, obstacles with their motion, the ego footprint, each cycle's candidate
set coloured by cost (feasible) or by rejection reason (infeasible), and the chosen plan.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from ..core.containers import REJECT_NAMES, TRAJ

#: Colour per rejection reason (the lowest set bit of the mask decides).
REASON_COLORS = {"speed": "tab:purple", "accel": "tab:orange", "curvature": "tab:olive", "off_path": "tab:brown",
                 "collision": "tab:red", "invalid": "black", "off_road": "tab:pink"}
OBSTACLE_COLOR = "0.35"


def _host(x) -> np.ndarray:
    """A torch tensor (CPU or CUDA), warp array or numpy value as a numpy array."""
    if hasattr(x, "detach"):
        return x.detach().cpu().numpy()
    if hasattr(x, "numpy") and not isinstance(x, np.ndarray):
        return np.asarray(x.numpy())
    return np.asarray(x)


@dataclass
class CycleTrace:
    """One planning cycle as recorded (host arrays)."""

    step: int  # absolute scenario step
    pose: np.ndarray  # (3,) [x, y, heading] of the ego at the start of the cycle
    problem: object  # the cycle's PlanningProblem (for rolling out the candidates)
    candidates: np.ndarray  # (M, 3) float32 [d_f, s_d_f, T] of every evaluated candidate
    cost: np.ndarray  # (M,) float32, +inf where infeasible
    reasons: np.ndarray  # (M,) int32 rejection bitmask (0 = feasible)
    batch: np.ndarray  # (M,) int16 which evaluate() call of the cycle (SP: 0 samples, 1 fallback)
    success: bool = False
    fallback: bool = False
    plan: Optional[np.ndarray] = None  # (K, len(TRAJ_FIELDS)) the chosen plan
    cost_chosen: float = float("inf")


@dataclass
class RunTrace:
    """All cycles of one scenario."""

    scenario_id: str = ""
    planner: str = ""
    cycles: list = field(default_factory=list)


class EvaluatorTap:
    """Passes everything to the wrapped evaluator and keeps a host copy of what every
    ``evaluate`` call was given and returned, until ``take()``."""

    def __init__(self, evaluator):
        self.inner = evaluator
        self._calls: list = []

    def __getattr__(self, name):  # device, config, set_problem, rollout, ...
        return getattr(self.inner, name)

    def evaluate(self, candidates, *args, **kwargs):
        res = self.inner.evaluate(candidates, *args, **kwargs)
        cand = _host(candidates).reshape(-1, 3).astype(np.float32, copy=True)
        self._calls.append((cand, _host(res.cost).reshape(-1).astype(np.float32, copy=True),
                            _host(res.reasons).reshape(-1).astype(np.int32, copy=True)))
        return res

    def take(self) -> tuple:
        calls, self._calls = self._calls, []
        if not calls:
            z = np.zeros(0, np.float32)
            return np.zeros((0, 3), np.float32), z, np.zeros(0, np.int32), np.zeros(0, np.int16)
        batch = np.concatenate([np.full(len(c[0]), i, np.int16) for i, c in enumerate(calls)])
        return (np.concatenate([c[0] for c in calls]), np.concatenate([c[1] for c in calls]),
                np.concatenate([c[2] for c in calls]), batch)


class CycleRecorder:
    """A planner wrapper that records each cycle into ``self.trace`` (a new trace per reset)."""

    def __init__(self, planner, tap: EvaluatorTap):
        self.inner = planner
        self.tap = tap
        self.name = getattr(planner, "name", type(planner).__name__)
        self.trace = RunTrace(planner=self.name)

    def reset(self) -> None:
        self.inner.reset()
        self.tap.take()
        self.trace = RunTrace(planner=self.name)

    def plan(self, ctx):
        self.tap.take()
        res = self.inner.plan(ctx)
        cand, cost, reasons, batch = self.tap.take()
        pose = np.asarray(ctx.ego_poses[-1], np.float64) if ctx.ego_poses is not None else np.zeros(3)
        if ctx.scene is not None and not self.trace.scenario_id:
            self.trace.scenario_id = getattr(ctx.scene, "scenario_id", "")
        self.trace.cycles.append(CycleTrace(
            step=int(ctx.step), pose=pose, problem=ctx.problem, candidates=cand, cost=cost, reasons=reasons,
            batch=batch, success=bool(res.success), fallback=bool(res.fallback),
            plan=None if res.trajectory is None else np.asarray(res.trajectory, np.float64).copy(),
            cost_chosen=float(res.cost)))
        return res


def candidate_paths(evaluator, cycle: CycleTrace, max_candidates: Optional[int] = 2000) -> tuple:
    """A list of (n_k, 2) xy polylines of the cycle's candidates, rolled out by ``evaluator``
    (the one the planner used) on the cycle's problem.  At most ``max_candidates`` (evenly
    chosen) are rolled out; returns (paths, indices into the cycle's arrays)."""
    ev = getattr(evaluator, "inner", evaluator)
    m = len(cycle.candidates)
    if m == 0:
        return [], np.zeros(0, int)
    idx = np.arange(m) if not max_candidates or m <= max_candidates else \
        np.unique(np.linspace(0, m - 1, max_candidates).astype(int))
    ev.set_problem(cycle.problem)
    roll = ev.rollout(np.ascontiguousarray(cycle.candidates[idx]), validate=False)
    traj = np.asarray(_host(roll.traj))
    n = np.asarray(_host(roll.n_steps)).reshape(-1)
    xi, yi = TRAJ["x"], TRAJ["y"]
    return [traj[i, : max(int(n[i]), 1)][:, [xi, yi]].astype(np.float64) for i in range(len(idx))], idx


def reason_name(mask: int) -> str:
    """Name of the lowest set rejection bit ("feasible" for 0)."""
    mask = int(mask)
    if mask == 0:
        return "feasible"
    bit = mask & -mask
    return REJECT_NAMES.get(bit, "invalid")


# ------------------------------------------------------------------------------------------------
# drawing
# ------------------------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _rect(x, y, th, length, width) -> np.ndarray:
    from ..scenes.bev import box_corners

    return box_corners(np.array([[x, y, th, length, width]]))[0]


def draw_road(ax, scene, lo, hi) -> None:
    from matplotlib.patches import Polygon

    for l in scene.scenario.lanelet_network.lanelets:
        poly = np.vstack([l.left_vertices, l.right_vertices[::-1]])
        if np.any((poly >= lo).all(1) & (poly <= hi).all(1)):
            ax.add_patch(Polygon(poly, closed=True, fc="0.92", ec="0.75", lw=0.5, zorder=0))
    ax.plot(scene.path.xy[:, 0], scene.path.xy[:, 1], "--", color="0.55", lw=0.7, zorder=1)


def draw_obstacles(ax, scene, step: int, until: int, boxes=None, valid=None) -> None:
    """Obstacles at ``step`` (filled) and their motion up to ``until`` (centre lines, faded
    footprints every second)."""
    from matplotlib.patches import Polygon

    from ..scenes.scenario import obstacle_boxes

    if boxes is None:
        boxes, valid = obstacle_boxes(scene)
    S = boxes.shape[0]
    step = min(max(int(step), 0), S - 1)
    until = min(max(int(until), step), S - 1)
    for j in range(boxes.shape[1]):
        seg = np.nonzero(valid[step: until + 1, j])[0] + step
        if len(seg) > 1:
            ax.plot(boxes[seg, j, 0], boxes[seg, j, 1], "-", color=OBSTACLE_COLOR, lw=0.8, alpha=0.5, zorder=2)
            for k in seg[10::10]:
                ax.add_patch(Polygon(_rect(*boxes[k, j]), closed=True, fc="none", ec=OBSTACLE_COLOR, lw=0.5,
                                     alpha=0.35, zorder=2))
        if valid[step, j]:
            ax.add_patch(Polygon(_rect(*boxes[step, j]), closed=True, fc=OBSTACLE_COLOR, ec="black", lw=0.6,
                                 alpha=0.8, zorder=3))


def _draw_cycle(ax, evaluator, cycle: CycleTrace, vehicle, cmap="viridis", max_candidates: int = 2000):
    """Candidates (feasible by cost, infeasible by reason), chosen plan, ego footprint.
    Returns the ScalarMappable of the cost colours (or None)."""
    import matplotlib as mpl
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Polygon

    paths, idx = candidate_paths(evaluator, cycle, max_candidates) if evaluator is not None else ([], [])
    sm = None
    if paths:
        cost = cycle.cost[idx]
        feas = np.isfinite(cost)
        reasons = [reason_name(r) for r in cycle.reasons[idx]]
        bad = [p for p, f in zip(paths, feas) if not f]
        if bad:
            cols = [REASON_COLORS.get(r, "black") for r, f in zip(reasons, feas) if not f]
            ax.add_collection(LineCollection(bad, colors=cols, linewidths=0.4, alpha=0.35, zorder=4))
        if feas.any():
            c = cost[feas]
            norm = mpl.colors.Normalize(vmin=float(c.min()), vmax=float(np.percentile(c, 95)) if len(c) > 1
                                        else float(c.min()) + 1.0)
            sm = mpl.cm.ScalarMappable(norm=norm, cmap=cmap)
            good = [p for p, f in zip(paths, feas) if f]
            ax.add_collection(LineCollection(good, colors=sm.to_rgba(c), linewidths=0.6, alpha=0.8, zorder=5))
    if cycle.plan is not None:
        ax.plot(cycle.plan[:, TRAJ["x"]], cycle.plan[:, TRAJ["y"]], "-", color="magenta", lw=2.2, zorder=7)
    x, y, th = cycle.pose
    ax.add_patch(Polygon(_rect(x, y, th, vehicle.length, vehicle.width), closed=True, fc="tab:blue", ec="navy",
                         lw=0.8, zorder=8))
    return sm


def _legend_handles():
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    h = [Patch(fc="tab:blue", ec="navy", label="ego"), Patch(fc=OBSTACLE_COLOR, ec="black", label="obstacle"),
         Line2D([], [], color=OBSTACLE_COLOR, alpha=0.5, label="obstacle motion (boxes every 1 s)"),
         Line2D([], [], color="magenta", lw=2.2, label="chosen plan"),
         Line2D([], [], color="tab:green", lw=1.0, label="feasible (colour: cost)")]
    h += [Line2D([], [], color=c, lw=1.0, label=f"rejected: {n}") for n, c in REASON_COLORS.items()
          if n != "invalid"]
    return h


def _window(center, half: float = 35.0):
    c = np.asarray(center[:2], float)
    return c - half, c + half


def plot_run(trace: RunTrace, scene, record: dict, path, evaluator=None, vehicle=None, cycle: Optional[int] = None,
             dpi: int = 130) -> Path:
    """PNG of one run: left the whole run (road, obstacles at the start with their motion, the
    executed path); right one cycle in detail (default the last one, e.g. the failing cycle)."""
    from ..core.params import VehicleParams

    plt = _plt()
    vehicle = vehicle or VehicleParams()
    ex = np.asarray(record.get("executed") or [[scene.t_start, *scene.initial_pose[:3], 0, 0, 0]], float)
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(13, 5.6))
    lo, hi = ex[:, 1:3].min(0) - 30, ex[:, 1:3].max(0) + 30
    draw_road(a0, scene, lo, hi)
    from ..scenes.scenario import obstacle_boxes

    boxes, valid = obstacle_boxes(scene)
    draw_obstacles(a0, scene, int(ex[0, 0]), int(ex[-1, 0]), boxes, valid)
    sc = a0.scatter(ex[:, 1], ex[:, 2], c=ex[:, 4], s=6, cmap="plasma", zorder=6)
    fig.colorbar(sc, ax=a0, fraction=0.04, pad=0.02, label="ego speed [m/s]")
    for i in (0, -1):
        from matplotlib.patches import Polygon

        a0.add_patch(Polygon(_rect(ex[i, 1], ex[i, 2], ex[i, 3], vehicle.length, vehicle.width), closed=True,
                             fc="tab:blue" if i == 0 else "none", ec="navy", lw=1.0, zorder=8))
    a0.set_xlim(lo[0], hi[0])
    a0.set_ylim(lo[1], hi[1])
    a0.set_aspect("equal")
    a0.set_title(f"{trace.scenario_id or record.get('scenario_id')}: {record.get('planner')}, "
                 f"{record.get('reason')} after {record.get('n_cycles')} cycles")
    a0.set_xlabel("x [m]")
    a0.set_ylabel("y [m]")
    if trace.cycles:
        k = len(trace.cycles) - 1 if cycle is None else int(np.clip(cycle if cycle >= 0 else len(trace.cycles) + cycle,
                                                                     0, len(trace.cycles) - 1))
        cy = trace.cycles[k]
        lo1, hi1 = _window(cy.pose)
        draw_road(a1, scene, lo1, hi1)
        draw_obstacles(a1, scene, cy.step, cy.step + 50, boxes, valid)
        sm = _draw_cycle(a1, evaluator, cy, vehicle)
        if sm is not None:
            fig.colorbar(sm, ax=a1, fraction=0.04, pad=0.02, label="candidate cost J")
        a1.set_xlim(lo1[0], hi1[0])
        a1.set_ylim(lo1[1], hi1[1])
        a1.set_aspect("equal")
        n_f = int(np.isfinite(cy.cost).sum())
        a1.set_title(f"cycle {k} (step {cy.step}): {n_f}/{len(cy.cost)} feasible"
                     f"{', fallback' if cy.fallback else ''}{'' if cy.success else ', no plan'}")
        a1.set_xlabel("x [m]")
    else:
        a1.set_axis_off()
    fig.legend(handles=_legend_handles(), loc="lower center", ncol=6, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def animation_writer(fmt: str, fps: int = 10):
    """(writer, suffix) for "gif" (PillowWriter) or "mp4" (FFMpegWriter, needs ffmpeg)."""
    from matplotlib import animation

    if fmt == "mp4":
        if not animation.writers.is_available("ffmpeg"):
            raise RuntimeError("--animate mp4 needs ffmpeg on the PATH; use --animate gif")
        return animation.FFMpegWriter(fps=fps), ".mp4"
    if fmt == "gif":
        return animation.PillowWriter(fps=fps), ".gif"
    raise ValueError(f"unknown animation format {fmt!r} (gif, mp4)")


def animate_run(trace: RunTrace, scene, path, evaluator=None, vehicle=None, fmt: str = "gif", fps: int = 10,
                every: int = 1, dpi: int = 80, max_candidates: int = 600) -> Path:
    """One frame per cycle (every ``every``-th): the view follows the ego."""
    from ..core.params import VehicleParams
    from ..scenes.scenario import obstacle_boxes

    plt = _plt()
    vehicle = vehicle or VehicleParams()
    writer, suffix = animation_writer(fmt, fps)
    path = Path(path).with_suffix(suffix)
    path.parent.mkdir(parents=True, exist_ok=True)
    boxes, valid = obstacle_boxes(scene)
    fig, ax = plt.subplots(figsize=(7, 5.6))
    frames = trace.cycles[:: max(int(every), 1)] or []
    with writer.saving(fig, str(path), dpi):
        for k, cy in enumerate(frames):
            ax.clear()
            lo, hi = _window(cy.pose)
            draw_road(ax, scene, lo, hi)
            draw_obstacles(ax, scene, cy.step, cy.step + 30, boxes, valid)
            _draw_cycle(ax, evaluator, cy, vehicle, max_candidates=max_candidates)
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
            ax.set_aspect("equal")
            n_f = int(np.isfinite(cy.cost).sum())
            ax.set_title(f"{trace.scenario_id} {trace.planner}  t = {cy.step * scene.dt:.1f} s  "
                         f"{n_f}/{len(cy.cost)} feasible{'  fallback' if cy.fallback else ''}", fontsize=9)
            if k == 0:
                fig.legend(handles=_legend_handles(), loc="lower center", ncol=4, fontsize=7, frameon=False)
                fig.subplots_adjust(bottom=0.18)
            writer.grab_frame()
    plt.close(fig)
    return path


__all__ = ["CycleTrace", "RunTrace", "EvaluatorTap", "CycleRecorder", "candidate_paths", "reason_name",
           "plot_run", "animate_run", "animation_writer", "REASON_COLORS"]
