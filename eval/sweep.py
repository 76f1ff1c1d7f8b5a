"""``python -m eval.sweep``: the paper's N-table for FOP, FISS+ and SP, closed loop.

With no arguments it runs on the scenarios bundled in ``data/scenarios`` with the bundled
checkpoint, on the CPU, with a reduced N list (FOP/FISS+ at 125 and 1000, SP at 16 and 64),
and writes ``runs/<date>_<name>/`` (git-ignored) with its figures in ``<run>/figures/`` (``--figures-dir``
puts them elsewhere, e.g. the repository's ``figures/``).

Every planner is warmed up (one throw-away cycle on its first scene) before any cycle is
timed; the warm-up times, thread counts, settings (``--config``), device, dependency versions
and commit go into the manifest.  A scenario file that cannot be read is reported, recorded as
skipped and counted; the sweep goes on.  The exit status is 3 when no scenario run succeeded.
``--validate commonroad`` checks every executed run with CommonRoad's collision and feasibility
checkers (``warp_sp.app.validate``; in the worker right after the run, or after a lockstep run):
the records get ``cr_valid`` and its parts, the table a "CommonRoad-valid" row.

Output folder:
    manifest.json      status (started / finished / failed), planners, N lists, checkpoint,
                       scenarios (merged over resumed runs), config, threads, warm-up, device,
                       versions, commit, counts, skipped files
    records/<planner>-<N>.jsonl   one closed-loop record per scenario (resumable)
    table.md / table.csv / table.json   the N-table
    records.json       every per-scenario record (without the executed states)
    figures/           the figures (unless --no-figures or --figures-dir)
"""
from __future__ import annotations

import argparse
import csv
import datetime as _dt
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from warp_sp.app.meta import device_name, git_commit, versions  # noqa: F401  (eval.sp_timing imports them from here)
from warp_sp.app.results import load_run

from warp_sp.core.paths import RUNS  # noqa: E402  (run folders, git-ignored)
REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "data" / "scenarios"


def _specs() -> dict:
    """{kind: PlannerSpec} of the planner registry (``warp_sp.planners.registry``), in table order."""
    from warp_sp.planners.registry import planner_specs
    return {s.kind: s for s in planner_specs()}


def _label(kind: str) -> str:
    from warp_sp.planners.registry import label_of
    return label_of(kind)


# --- workers ------------------------------------------------------------------------------------
_W: dict = {}


def planner_options(opts: dict, checkpoint: str | None, box=None):
    """``PlannerOptions`` from the sweep's plain-dict options (picklable across worker processes);
    ``box`` is the config file's sampling box (its T range is replaced by ``opts["t_range"]``)."""
    from warp_sp.core.params import SAMPLING_BOX, sampling_box
    from warp_sp.planners.options import SP_UNIFORM_SHARE
    from warp_sp.planners.registry import SP_TEMPERATURE, PlannerOptions
    from warp_sp.planners.safety import SafetyConfig
    b = box or SAMPLING_BOX
    t_range = tuple(opts.get("t_range") or b.t_range)
    return PlannerOptions(box=sampling_box(t_range=t_range, d_range=b.d_range, v_range=b.v_range),
                          safety=SafetyConfig(enabled=bool(opts.get("safety", True))), checkpoint=checkpoint,
                          adaptive_speed=opts.get("speed_box", "adaptive") == "adaptive",
                          warm_start=opts.get("warm_start", "on") == "on",
                          sp_temperature=float(opts.get("sp_temperature", SP_TEMPERATURE)),
                          sp_refine=int(opts.get("sp_refine", 0)), fallback_n=int(opts.get("sp_fallback_n", 125)),
                          sp_refine_when=opts.get("sp_refine_when", "always"),
                          sp_uniform_share=float(opts.get("sp_uniform_share", SP_UNIFORM_SHARE)))


def _validation_manifest(mode: str) -> dict:
    """The manifest's ``validate``: the mode and, for commonroad, the checker and its checks."""
    if mode != "commonroad":
        return {"mode": mode}
    from warp_sp.app.validate import COLLISION_CHECK, FEASIBILITY_CHECK, checker_version
    return {"mode": mode, "checker": f"commonroad-drivability-checker {checker_version()}",
            "collision": COLLISION_CHECK, "feasibility": f"{FEASIBILITY_CHECK} (PM, VW_VANAGON, dt = the file's step)"}


def fallback_label(n: int) -> str | None:
    """The manifest's name of SP's fallback grid: "FOP-125 (5x5x5)", or None without one."""
    if not n:
        return None
    from warp_sp.core.params import SamplingGrid
    g = SamplingGrid.for_n(n)
    return f"FOP-{n} ({g.n_d}x{g.n_v}x{g.n_t})"


def _init(device: str, checkpoint: str, threads: dict, config=None, verbose: bool = False,
          options: dict | None = None, scene_cache: str | None = None, population: str | None = None) -> None:
    from warp_sp.app.cli import apply_threads, init_warp_quietly
    from warp_sp.core.config import RunConfig
    from warp_sp.sim.lockstep import open_scene_cache

    init_warp_quietly(verbose)
    counts = apply_threads(threads)
    from warp_sp.planners.registry import register_from
    for ref in (options or {}).get("plugins", ()):  # the user's planners, in this (worker) process too
        register_from(ref)
    _W.update(device=device, checkpoint=checkpoint, threads=threads["warp_cpu"], thread_counts=counts,
              config=config or RunConfig(), planners={}, scenes={}, options=options or {},
              cache=open_scene_cache(scene_cache), population=population)


def _planner(kind: str, n: int, scene):
    """The worker's planner (kind, n), built and warmed up on ``scene`` at its first use.
    Returns (planner, warm-up info or None)."""
    key = (kind, n)
    if key in _W["planners"]:
        return _W["planners"][key], None
    from warp_sp.app.cli import CliError, warm_up
    from warp_sp.core.evaluator import BatchEvaluator
    from warp_sp.planners.registry import make_planner

    cfg = _W["config"]
    try:
        ev = BatchEvaluator(cfg.evaluator, device=_W["device"], cpu_threads=_W["threads"])
        p = make_planner(kind, n, ev, planner_options(_W["options"], _W["checkpoint"], cfg.box))
    except Exception as e:  # noqa: BLE001  the same for every scenario: the sweep stops with one line
        raise CliError(f"{_label(kind)}-{n} cannot be built: {type(e).__name__}: {str(e).splitlines()[0][:300]}") from None
    s = warm_up(p, scene)
    _W["planners"][key] = p
    return p, {"planner": f"{_label(kind)}-{n}", "scenario_id": scene.scenario_id, "warmup_s": round(s, 4),
               "pid": os.getpid(), "threads": _W["thread_counts"]}


def _scene(path: str, data: bytes | None = None):
    """The worker's scene of ``path`` (the last few are kept: the jobs come scenario-major), from the
    run's scene cache where it holds it, checked against the run's population (``--filter``)."""
    from warp_sp.sim.runner import load_run_scene
    sc = _W["scenes"]
    if path not in sc:
        if len(sc) > 4:
            sc.pop(next(iter(sc)))
        try:
            sc[path] = load_run_scene(path, data, cache=_W["cache"], population=_W["population"])
        except Exception as e:  # noqa: BLE001  kept, so the scenario's other jobs skip it alike
            sc[path] = e
    if isinstance(sc[path], Exception):
        raise sc[path]
    return sc[path]


def _job(args, data: bytes | None = None):
    """One (planner, N, scenario) closed-loop run; ``data``: the scenario file's bytes when the
    Ray backend ships them (``warp_sp.sim.runner``)."""
    kind, n, path = args
    from warp_sp.sim.closed_loop import run_scenario
    from warp_sp.scenes.scenario import scenario_id_of
    sid = scenario_id_of(path)
    try:
        scene = _scene(path, data)
    except Exception as e:  # noqa: BLE001  a scenario that fails to load is skipped, never fatal
        from warp_sp.app.cli import skip_reason
        from warp_sp.sim.lockstep import skip_record
        rec = skip_record(sid, e)
        if "filtered" not in rec:
            rec["reason"] = skip_reason(path, e)
        return kind, n, {**rec, "file": str(path)}, None
    planner, warm = _planner(kind, n, scene)
    from warp_sp.app.cli import prepare_scene
    setup_s = prepare_scene(planner, scene)  # a new sampling box's planner: built before the timed cycles
    veh = _W["config"].vehicle
    rec = run_scenario(scene, planner, weights=_W["config"].weights, ego_length=veh.length, ego_width=veh.width)
    rec["setup_ms"] = round(1e3 * setup_s, 3)
    rec["planner_kind"], rec["N"] = kind, n
    if _W["options"].get("validate") == "commonroad":  # after the run: no timed cycle contains it
        from warp_sp.app.validate import validation_fields
        rec.update(validation_fields(rec, scene, path))
    return kind, n, rec, warm


def refresh_scene_cache(files: list, folder: str, workers: int = 1) -> dict:
    """Build the entries of ``files`` that the scene cache ``folder`` lacks (``build_cache``: the
    up-to-date entries are kept), where CommonRoad is installed and the files exist; otherwise the
    run loads what the cache holds.  A folder written by other scene code is refused, not rebuilt.
    Returns counts."""
    import importlib.util

    from warp_sp.scenes.scene_cache import INDEX, SceneCache, build_cache
    if (Path(folder) / INDEX).is_file():
        SceneCache(folder)  # a cache of other scene code is refused (CacheError: one line), never rebuilt
    real = [f for f in files if Path(f).is_file()]
    if not real or importlib.util.find_spec("commonroad") is None:
        return {"built": 0, "note": "not refreshed (no scenario files or no CommonRoad here)"}
    res = build_cache(real, folder, workers=workers)
    return {k: v for k, v in res.items() if isinstance(v, (int, float, str))}


def _first_scene(items):
    """The first scene of ``items`` that loads (and lies in the run's population), or None."""
    for it in items:
        try:
            return it.load()
        except Exception:  # noqa: BLE001  its record says why, when the lockstep driver meets it
            continue
    return None


def run_lockstep_jobs(jobs: list, run_dir: Path, device: str, checkpoint: str, threads: dict, config, verbose: bool,
                      options: dict, batch: int, scene_cache: str | None, population: str | None = None) -> tuple:
    """``--lockstep P``: the jobs of every batchable planner (FOP, SP) run with ``warp_sp.sim.lockstep``,
    P scenarios per evaluator call, records streamed to the same ``records/<kind>-<N>.jsonl``
    (lockstep records carry ``"timing": "lockstep"`` and no per-problem cycle times).  Returns the
    jobs left for the per-scenario loop (FISS+: its sequential search has no batched form) and the
    lockstep statistics (batch time per cycle, problem-cycles per second) per planner and N."""
    from warp_sp.sim.lockstep import Lockstep, run_lockstep, scene_items

    _init(device, checkpoint, threads, config, verbose, options, scene_cache, population)
    by: dict = {}
    for kind, n, path in jobs:
        by.setdefault((kind, n), []).append(path)
    rest, stats = [], {}
    for (kind, n), paths in by.items():
        items = scene_items(paths, _W["cache"], population)
        first = _first_scene(items)
        if first is None:  # nothing loads (or lies in the population): a skipped record each, saying why
            from warp_sp.sim.lockstep import skip_record
            with open(run_dir / "records" / f"{kind}-{n}.jsonl", "a") as fh:
                for it in items:
                    try:
                        it.load()
                    except Exception as e:  # noqa: BLE001
                        fh.write(json.dumps({**skip_record(it.scenario_id, e), "planner_kind": kind, "N": n}) + "\n")
            continue
        planner, _ = _planner(kind, n, first)  # built and warmed up on the first scene
        try:
            Lockstep(planner, 1, progress=False)
        except TypeError:  # FISS+
            rest += [(kind, n, p) for p in paths]
            continue
        Lockstep(planner, 1, max_cycles=2, progress=False).run(items[:1], lambda r, s: None)  # warm-up
        label = _specs()[kind].label
        out = run_dir / "records" / f"{kind}-{n}.jsonl"
        stats[f"{kind}-{n}"] = run_lockstep(planner, items, out, batch=batch, resume=True,
                                            extra={"planner_kind": kind, "N": n}, desc=f"{label}-{n}")
        if options.get("validate") == "commonroad":  # after the lockstep run, outside its timed cycles
            validate_records(out, items, paths)
    return rest, stats


def validate_records(path: Path, items: list, files: list) -> int:
    """``--validate commonroad`` of a lockstep run: each record in ``path`` of a scenario of ``items``
    (``warp_sp.sim.lockstep.SceneItem``; ``files``: their scenario files) that has no verdict yet gets
    one (``warp_sp.app.validate.validation_fields``, the scene loaded again); the file is rewritten
    atomically.  Returns how many records were validated."""
    from warp_sp.app.validate import validation_fields
    from warp_sp.scenes.scenario import scenario_id_of
    from warp_sp.sim.records import read_records

    by_id = {it.scenario_id: it for it in items}
    file_of = {scenario_id_of(f): f for f in files}
    recs = read_records(path)
    n = changed = 0
    for r in recs:
        it = by_id.get(r.get("scenario_id"))
        if it is None or r.get("skipped") or "cr_valid" in r:
            continue
        changed += 1
        try:
            scene = it.load()
        except Exception as e:  # noqa: BLE001  loaded for the run, so only a file changed since fails here
            from warp_sp.app.validate import not_validated
            r.update(not_validated(f"not validated (the scene does not load again: {type(e).__name__})").as_record())
            continue
        r.update(validation_fields(r, scene, file_of.get(it.scenario_id)))
        n += 1
    if changed:
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in recs), encoding="utf-8")
        os.replace(tmp, path)
    return n


# --- table --------------------------------------------------------------------------------------
from warp_sp.app.results import OUTCOMES  # noqa: E402  how a run can end, successes first


#: [m] a run whose smallest footprint-to-footprint gap to an obstacle fell below this came close
CLOSE_GAP_M = 0.5


def _planner_failed(r: dict) -> bool:
    """The paper's failure: the planner itself found no feasible trajectory in some cycle."""
    if "planner_failed" in r:
        return bool(r["planner_failed"])
    return r.get("reason") == "no_feasible_trajectory"


def _row(kind: str, n: int, recs: list, ids: set) -> dict:
    from warp_sp.app.validate import valid_share
    from warp_sp.planners.safety import LAYERS
    spec = _specs().get(kind)
    label = spec.label if spec else kind
    times = np.concatenate([np.asarray(r.get("cycle_times_ms", []), float) for r in recs]) if recs else np.zeros(0)
    # planning cycles (lockstep records carry no per-problem times: their executed cycles count)
    cycles = sum(len(r.get("cycle_times_ms") or []) or int(r.get("n_cycles", 0) or 0) for r in recs)
    fallbacks = sum(int(r.get("n_fallback", 0) or 0) for r in recs)
    common = [r for r in recs if r["scenario_id"] in ids and r.get("J_total") is not None]
    n = len(recs)
    n_succ = sum(1 for r in recs if r.get("success"))
    n_goal = sum(1 for r in recs if r.get("reason") == "goal_reached")
    layer_steps = {k: sum(int((r.get("n_layers") or {}).get(k, 0)) for r in recs) for k in LAYERS}
    executed = sum(int(r.get("n_cycles", 0)) for r in recs)
    reach = [r for r in recs if r.get("goal_reachable")]
    stage = {}
    for r in recs:
        for k, v in (r.get("stage_ms") or {}).items():
            stage.setdefault(k, []).append(v)
    plan_costs = [r["mean_plan_cost"] for r in common if r.get("mean_plan_cost") is not None]
    return {
        "planner": label, "kind": kind, "N": n, "n_scenarios": n,
        "J_bar": float(np.mean([r["J_total"] for r in common])) if common else None, "n_common": len(common),
        "J_plan_bar": float(np.mean(plan_costs)) if plan_costs else None,
        "t_mean_ms": float(times.mean()) if times.size else None,
        "t_p95_ms": float(np.percentile(times, 95)) if times.size else None,
        "t_std_ms": float(times.std()) if times.size else None,
        "p_B": (fallbacks / cycles if cycles else None) if (spec is not None and spec.has_fallback) else None,
        "N_fail": sum(1 for r in recs if _planner_failed(r)) / n if n else None,
        "success_rate": n_succ / n if n else None,
        "goal_rate": n_goal / n if n else None,
        "n_reachable": len(reach),
        "goal_rate_reachable": (sum(1 for r in reach if r.get("reason") == "goal_reached") / len(reach))
        if reach else None,
        "outcomes": {k: sum(1 for r in recs if r.get("reason") == k) for k in OUTCOMES},
        # collisions the ego is at fault for (warp_sp.sim.closed_loop.classify_collision; records
        # written before the classification count as at fault)
        "collisions_at_fault": sum(1 for r in recs if r.get("reason") == "collision"
                                   and (r.get("collision") or {}).get("at_fault", True)),
        # the safety margin: runs whose footprint came within CLOSE_GAP_M of an obstacle's
        "close_share": (sum(1 for r in recs if r.get("min_obstacle_distance") is not None
                            and r["min_obstacle_distance"] < CLOSE_GAP_M) / n) if n else None,
        "min_ttc_median_s": (float(np.median([r["min_ttc_s"] for r in recs if r.get("min_ttc_s") is not None]))
                             if any(r.get("min_ttc_s") is not None for r in recs) else None),
        "failures": {k: sum(1 for r in recs if not r.get("success") and r.get("reason") == k)
                     for k in sorted({r.get("reason") for r in recs if not r.get("success")})},
        "layer_steps": layer_steps,
        "safety_share": (1.0 - layer_steps["planner"] / executed) if executed else None,
        "mean_n_evaluated": float(np.mean([r["mean_n_evaluated"] for r in recs if r.get("mean_n_evaluated")]))
        if any(r.get("mean_n_evaluated") for r in recs) else None,
        "stage_ms": {k: float(np.mean(v)) for k, v in stage.items()},
        # --validate commonroad: the share of the validated runs that CommonRoad's checkers accept
        **dict(zip(("cr_valid_share", "n_cr_validated"), valid_share(recs))),
    }


def summarize(run: dict) -> dict:
    """The N-table's numbers.  J_bar is the mean executed cost over the scenarios in which every
    planner and N reached the goal (the paper's common-success subset, with success the goal
    itself: a run ended at the route's or the window's end is shorter and so cheaper); J_plan_bar
    the mean cost of the chosen plan per cycle over the same subset (Eq. 7 over the plan's own horizon).
    Rows follow the planner registry's order; kinds that are not registered come last."""
    valid = {k: [r for r in v if not r.get("skipped")] for k, v in run.items()}
    skipped = {k: [r for r in v if r.get("skipped")] for k, v in run.items()}
    ids = None
    for recs in valid.values():  # the runs where every planner and N reached the goal
        s = {r["scenario_id"] for r in recs if r.get("reason") == "goal_reached"}
        ids = s if ids is None else ids & s
    ids = ids or set()
    order = list(_specs())
    key = lambda kv: (order.index(kv[0][0]) if kv[0][0] in order else len(order), kv[0][0], kv[0][1])  # noqa: E731
    rows = []
    for (kind, n), recs in sorted(valid.items(), key=key):
        row = _row(kind, n, recs, ids)
        row["N"] = n
        row["n_skipped"] = len(skipped.get((kind, n), []))
        rows.append(row)
    skip_reasons: dict = {}
    filtered: dict = {}
    for recs in skipped.values():
        for r in recs:
            (filtered if r.get("filtered") else skip_reasons).setdefault(r["scenario_id"], r.get("filtered") or
                                                                         r.get("reason", "?"))
    loaded = set().union(*[{r["scenario_id"] for r in v} for v in valid.values()]) if valid else set()
    return {"rows": rows, "common_ids": sorted(ids),
            "population": {"run": len(loaded), "skipped": len(skip_reasons),
                           "skip_reasons": _count_reasons(skip_reasons.values()), "filtered": len(filtered),
                           "filter": next(iter(filtered.values()), None)}}


def _count_reasons(reasons) -> dict:
    out: dict = {}
    for r in reasons:
        k = str(r).split(":")[1].strip()[:60] if ":" in str(r) else str(r)[:60]
        out[k] = out.get(k, 0) + 1
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def _pct(v) -> str | None:
    return None if v is None else f"{100 * v:.1f}"


def run_context(manifest: dict) -> dict:
    """What a table says about how its numbers were made: the cost preset (``cost_preset_of`` of
    the manifest's weights), the machine and its load (``warp_sp.app.meta.timing_warning``)."""
    from warp_sp.app.meta import timing_warning
    from warp_sp.core.params import CostWeights, cost_preset_of
    w = ((manifest.get("config") or {}).get("weights")) or None
    try:
        preset = cost_preset_of(CostWeights(**w)) if w else None
    except TypeError:
        preset = "custom"
    return {"cost": preset, "cpu": manifest.get("cpu"), "device_name": manifest.get("device_name"),
            "warning": timing_warning(manifest)}


def markdown_table(summary: dict) -> str:
    """The paper's N-table (J̄, t̄, p_B, N_fail) plus our outcome and safety-layer rows."""
    rows = summary["rows"]
    ns = sorted({r["N"] for r in rows})
    cell = {(r["planner"], r["N"]): r for r in rows}
    planners = list(dict.fromkeys(r["planner"] for r in rows))
    fallback_planners = [p for p in planners if any(r["planner"] == p and r["p_B"] is not None for r in rows)]
    head = "| Metric | Method | " + " | ".join(str(n) for n in ns) + " |\n|---|---|" + "---|" * len(ns) + "\n"
    out = head

    def line(metric, p, fn):
        vals = []
        for n in ns:
            r = cell.get((p, n))
            v = fn(r) if r else None
            vals.append("–" if v is None else v)
        return f"| {metric} | {p} | " + " | ".join(vals) + " |\n"

    for p in planners:
        out += line("J̄", p, lambda r: None if r["J_bar"] is None else f"{r['J_bar']:.2f}")
    for p in planners:
        out += line("J̄ plan", p, lambda r: None if r.get("J_plan_bar") is None else f"{r['J_plan_bar']:.2f}")
    for p in planners:
        out += line("t̄ [ms]", p, lambda r: None if r["t_mean_ms"] is None else
                    f"{r['t_mean_ms']:.1f} (p95 {r['t_p95_ms']:.1f}, σ {r['t_std_ms']:.1f})")
    for p in fallback_planners:
        out += line("p_B (%)", p, lambda r: _pct(r["p_B"]))
    for p in planners:
        out += line("N_fail (%)", p, lambda r: _pct(r["N_fail"]))
    if any(r.get("n_reachable") for r in rows):
        for p in planners:
            out += line("goal, reachable (%)", p, lambda r: _pct(r.get("goal_rate_reachable")))
    for p in planners:
        out += line("goal (%)", p, lambda r: _pct(r.get("goal_rate")))
    for p in planners:
        out += line("success (%)", p, lambda r: _pct(r["success_rate"]))
    validated = any(r.get("n_cr_validated") for r in rows)
    if validated:
        for p in planners:
            out += line("CommonRoad-valid (%)", p, lambda r: None if r.get("cr_valid_share") is None else
                        _pct(r["cr_valid_share"]) + ("" if r["n_cr_validated"] == r["n_scenarios"] else
                                                     f" (of {r['n_cr_validated']} validated)"))
    for p in planners:
        out += line(f"gap < {CLOSE_GAP_M:g} m (%)", p, lambda r: _pct(r.get("close_share")))
    for p in planners:
        out += line("safety steps (%)", p, lambda r: _pct(r.get("safety_share")))
    for p in planners:
        out += line("emergency steps", p, lambda r: str((r.get("layer_steps") or {}).get("emergency", 0)))
    out += ("\nJ̄: executed cost (Eq. 7 summed over the executed run), and J̄ plan: mean cost of the chosen plan "
            f"per cycle, both over the {len(summary['common_ids'])} scenarios in which every planner and N reached "
            "the goal. t̄: mean per-cycle planning time (p95, standard deviation). p_B: share of cycles planned by "
            "SP's fallback. N_fail: scenarios in which the planner itself (with its fallback) found no feasible "
            "trajectory in some cycle (the paper's measure; the safety layer then drove on). goal, reachable: the "
            "CommonRoad goal was reached, over the scenarios whose goal can be reached in the recorded window (the "
            "headline); goal: over all. success: the goal, or the route's end where the route does not meet the goal, "
            "or the end of a capped window (warp_sp.sim.outcomes). "
            + ("CommonRoad-valid: the validated runs (--validate commonroad) that CommonRoad's collision checker "
               "finds collision-free and its trajectory feasibility checker feasible for the exported point-mass "
               "solution (warp_sp.app.validate). " if validated else "")
            + "gap: runs whose footprint came within "
            f"{CLOSE_GAP_M:g} m of an obstacle's. safety steps: executed steps planned by the safety layer; emergency "
            "steps: those braking at the limit.\n")
    # outcomes per planner and N
    out += ("\n| Planner | N | runs | " + " | ".join(OUTCOMES) + " | collision at fault | previous | stop | emergency |\n")
    out += "|---|---|---|" + "---|" * (len(OUTCOMES) + 4) + "\n"
    for r in rows:
        ls = r.get("layer_steps") or {}
        out += (f"| {r['planner']} | {r['N']} | {r['n_scenarios']} | "
                + " | ".join(str(r.get("outcomes", {}).get(k, 0)) for k in OUTCOMES)
                + f" | {r.get('collisions_at_fault', 0)}"
                + f" | {ls.get('previous', 0)} | {ls.get('stop', 0)} | {ls.get('emergency', 0)} |\n")
    ctx = summary.get("context") or {}
    if ctx.get("cost"):
        out += (f"\nPriced with the cost preset \"{ctx['cost']}\" (warp_sp.core.params.COST_PRESETS; \"ours\": Eq. 7 "
                "with w_V = 1 and a 5 s speed cost-to-go, the default; \"paper\": Eq. 7 as published)"
                + (f"; {ctx['device_name']}" if ctx.get("device_name") else "") + ".\n")
    if ctx.get("warning"):
        out += f"\n{ctx['warning']}\n"
    pop = summary.get("population") or {}
    out += (f"\nOutcome counts per run; collision at fault: the collisions of the ego's making (nuPlan's "
            "rule: not when the ego stands or is hit from behind); the last three columns count executed steps "
            "per safety layer. "
            f"Scenarios run: {pop.get('run', '?')}, skipped at load: {pop.get('skipped', 0)}"
            + (" (" + ", ".join(f"{k}: {v}" for k, v in (pop.get("skip_reasons") or {}).items()) + ")"
               if pop.get("skipped") else "")
            + (f", outside the population ({pop.get('filter')}): {pop['filtered']}" if pop.get("filtered") else "")
            + ".\n")
    return out


def write_outputs(run_dir: Path, manifest: dict | None = None) -> dict:
    """table.md / .json / .csv and records.json of a run folder; ``manifest`` (default: the folder's)
    names the cost preset the table was priced with and the load the run saw."""
    run = load_run(run_dir)
    summary = summarize(run)
    if manifest is None and (run_dir / "manifest.json").is_file():
        manifest = json.loads((run_dir / "manifest.json").read_text(encoding="utf-8"))
    summary["context"] = run_context(manifest or {})
    md = markdown_table(summary)
    (run_dir / "table.md").write_text(md, encoding="utf-8")
    (run_dir / "table.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    with open(run_dir / "table.csv", "w", newline="", encoding="utf-8") as f:
        keys = ["planner", "N", "n_scenarios", "J_bar", "J_plan_bar", "n_common", "t_mean_ms", "t_p95_ms",
                "t_std_ms", "p_B", "N_fail", "goal_rate", "goal_rate_reachable", "success_rate", "safety_share",
                "mean_n_evaluated"]
        if any(r.get("n_cr_validated") for r in summary["rows"]):  # --validate commonroad ran
            keys += ["cr_valid_share", "n_cr_validated"]
        w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        for r in summary["rows"]:
            w.writerow(r)
    slim = [{k: v for k, v in r.items() if k not in ("executed", "cycle_times_ms")} | {"planner_kind": k_[0], "N": k_[1]}
            for k_, recs in run.items() for r in recs]
    (run_dir / "records.json").write_text(json.dumps(slim), encoding="utf-8")
    return summary


def scenario_files(arg: str | None, limit: int | None) -> list:
    """The files of ``--scenarios`` (see ``warp_sp.app.cli.scenario_files``)."""
    from warp_sp.app.cli import scenario_files as _files
    return _files(arg, limit)


def build_parser() -> argparse.ArgumentParser:
    from warp_sp.app.cli import add_common_args, planner_list, positive_int

    ap = argparse.ArgumentParser(
        prog="eval.sweep", description="Closed-loop N-table of FOP, FISS+ and SP on a set of CommonRoad scenarios.",
        epilog="Split names (train, val, test, <split>-inbox) are looked up in $WARP_SP_SCENARIOS, else in "
               "../shared/scenarios beside the checkout.")
    ap.add_argument("--scenarios", default=None, metavar="PATH|SPLIT",
                    help="a folder of *.xml / *.xml.gz files, one file, or a split name (default: the bundled "
                         "data/scenarios)")
    ap.add_argument("--filter", choices=("usable", "reachable", "inbox"), default=None,
                    help="keep only the scenarios of a population, decided per scene as the split names decide it "
                         "(usable: the scene builds; reachable: its goal can be reached in the recorded window, "
                         "warp_sp.scenes.scenario.goal_reachable; inbox: v0 <= 15 m/s and a start clear by 0.9 m): "
                         "for any folder, without data/usable.csv. The others get a skipped record marked "
                         "\"filtered\" (default: every usable scenario)")
    ap.add_argument("--planners", type=planner_list, default=planner_list("fop,fiss,sp,rnd"), metavar="LIST",
                    help="comma-separated planners: the registered kinds (fop, fiss, sp, rnd and those of installed "
                         "plugins, entry-point group warp_sp.planners), or module:object for a planner of your own "
                         "on the Python path (a PlannerSpec, a list of them, or a callable returning one; see "
                         "docs/extending.md) (default: fop,fiss,sp,rnd)")
    ap.add_argument("--n", default=None, metavar="SPEC",
                    help='N lists: "125,1000" for every planner, or "fop=125,1000;fiss=125;sp=16,64"; FOP and '
                         'FISS+ take cubes k**3 or 19040, SP any N >= 1; "paper" = the paper\'s full lists '
                         '(default: fop/fiss 125,1000 and sp 16,64)')
    ap.add_argument("--workers", type=positive_int, default=min(2, os.cpu_count() or 1), metavar="K",
                    help="worker processes on the CPU (default: min(2, cores)); CUDA runs use one process")
    ap.add_argument("--checkpoint", default=None, metavar="FILE.pt",
                    help="SP checkpoint (default: the bundled warp_sp/assets/sp_default.pt)")
    ap.add_argument("--out", default=None, metavar="DIR",
                    help="run folder (default: runs/<date>_<name>, git-ignored, a new one per run)")
    ap.add_argument("--name", default="default", help="run name of the default --out (default: default)")
    ap.add_argument("--limit", type=positive_int, default=None, metavar="K", help="at most K scenarios")
    ap.add_argument("--no-figures", action="store_true", help="do not draw the figures")
    ap.add_argument("--figures-dir", default=None, metavar="DIR",
                    help="where the figures go (default: <run folder>/figures)")
    ap.add_argument("--t-range", default=None, metavar="TMIN,TMAX",
                    help="planning horizon range [s] of every grid planner and the SP fallback (default: the "
                         "config's box, 3,5 as in the paper)")
    ap.add_argument("--safety", choices=("on", "off"), default="on",
                    help="the safety layer (on, default: keep the last plan, stop, or brake when the planner finds "
                         "nothing) or the paper's behaviour (off: such a cycle ends the run)")
    ap.add_argument("--speed-box", choices=("adaptive", "paper"), default="adaptive",
                    help="speed range of the sampling box: adaptive (default: the paper's 0-14 m/s, widened to "
                         "ceil(1.25 v0) up to 40 m/s for scenes that start faster than 11.2 m/s) or paper (0-14 m/s)")
    ap.add_argument("--warm-start", choices=("on", "off"), default="on",
                    help="SP adds last cycle's chosen end state to its CVAE samples (on, default: ours; "
                         "off: the paper's SP)")
    from warp_sp.planners.registry import SP_TEMPERATURE
    ap.add_argument("--sp-temperature", type=float, default=SP_TEMPERATURE, metavar="TAU",
                    help=f"SP samples z = mu + TAU sigma eps from the CVAE prior (default {SP_TEMPERATURE:g}: ours; "
                         "1: the paper's SP, with --warm-start off)")
    from warp_sp.planners.options import SP_UNIFORM_SHARE
    ap.add_argument("--sp-uniform-share", type=float, default=SP_UNIFORM_SHARE, metavar="U",
                    help=f"share of SP's N samples drawn uniformly in the scene's box instead of from the CVAE, "
                         f"a defensive mixture (ours; default {SP_UNIFORM_SHARE:g}: the CVAE alone, as the paper); "
                         "SP-1 is always the CVAE's")
    ap.add_argument("--sp-refine", type=int, default=0, metavar="R",
                    help="SP evaluates the chosen end state's 6 neighbours up to R times and keeps a cheaper "
                         "feasible one (ours; default 0: the paper's SP)")
    ap.add_argument("--sp-refine-when", choices=("always", "fallback"), default="always",
                    help="with --sp-refine: refine every cycle (default) or only the cycles SP's fallback grid planned")
    ap.add_argument("--sp-fallback-n", type=int, default=125, metavar="N",
                    help="SP's fallback grid where no sample is feasible: a FOP grid size, a cube k**3 or 19040 "
                         "(default 125 = 5 x 5 x 5: the paper's FOP-125), or 0 for none")
    from warp_sp.app.validate import add_validate_argument
    add_validate_argument(ap)
    from warp_sp.sim.lockstep import add_lockstep_args
    add_lockstep_args(ap, device=False)  # --device comes with add_common_args
    add_common_args(ap)
    from warp_sp.sim.runner import add_runner_arguments
    add_runner_arguments(ap)
    return ap


def main(argv=None) -> int:
    from warp_sp.app.cli import run_main
    return run_main(_main, argv, prog="eval.sweep")


def _main(argv=None) -> int:
    from tqdm import tqdm

    from warp_sp.app.cli import (EXIT_NOTHING_RAN, CliError, check_checkpoint, check_device, thread_plan,
                             file_sha256, fresh_run_dir, merge_scenarios, now, parse_n_spec,
                             repo_relative, write_json)
    from warp_sp.core.config import config_to_dict, load_config
    from warp_sp.app.meta import run_metadata
    from warp_sp.app.results import holds_records

    ap = build_parser()
    args = ap.parse_args(argv)
    from warp_sp.sim.runner import TaskRunner, WorkerSpec, check_runner_args, config_from_args
    check_runner_args(ap, args)
    kinds = args.planners
    specs = _specs()
    try:
        t_range = tuple(float(v) for v in args.t_range.split(",")) if args.t_range else None
        if t_range is not None and (len(t_range) != 2 or not (0 < t_range[0] <= t_range[1] <= 5.0)):
            raise ValueError
    except ValueError:
        ap.error(f"argument --t-range: expected T_min,T_max with 0 < T_min <= T_max <= 5, got {args.t_range!r}")
    if not (math.isfinite(args.sp_uniform_share) and 0.0 <= args.sp_uniform_share <= 1.0):
        ap.error(f"argument --sp-uniform-share: expected a number in [0, 1], got {args.sp_uniform_share!r}")
    if not (math.isfinite(args.sp_temperature) and args.sp_temperature > 0):
        ap.error(f"argument --sp-temperature: expected a number > 0, got {args.sp_temperature!r}")
    if args.sp_refine < 0:
        ap.error(f"argument --sp-refine: expected an int >= 0, got {args.sp_refine}")
    if args.sp_fallback_n != 0:  # the fallback is a FOP grid: FOP's N rule (0: no fallback)
        from warp_sp.app.cli import check_n
        try:
            check_n("fop", args.sp_fallback_n)
        except ValueError as e:
            ap.error(f"argument --sp-fallback-n: {e} (0: no fallback)")
    if args.validate == "commonroad":
        from warp_sp.app.validate import check_available
        check_available()  # the extra is installed, or one line
    options = {"t_range": list(t_range) if t_range else None, "safety": args.safety == "on",
               "speed_box": args.speed_box, "warm_start": args.warm_start,
               "sp_temperature": args.sp_temperature, "sp_refine": args.sp_refine,
               "sp_uniform_share": args.sp_uniform_share,
               "sp_fallback_n": args.sp_fallback_n, "sp_refine_when": args.sp_refine_when,
               "plugins": list(getattr(args.planners, "plugins", ())), "validate": args.validate}
    if args.n == "paper":
        nmap = {k: specs[k].paper_n for k in kinds}
    elif args.n:
        try:
            nmap = parse_n_spec(args.n, kinds)
        except ValueError as e:
            ap.error(f"argument --n: {e}")
    else:
        nmap = {k: specs[k].default_n for k in kinds}
    nmap = {k: tuple(nmap.get(k, ())) for k in kinds}
    missing = [k for k in kinds if not nmap[k]]
    if missing:
        ap.error(f"argument --n: no N given for {', '.join(missing)}")
    cfg = load_config(args.config, cost=args.cost)
    learned = any(specs[k].needs_checkpoint for k in kinds)  # a planner that loads the CVAE checkpoint
    device = check_device(args.device, args.verbose, need_torch=learned)
    from warp_sp.planners.sparse import DEFAULT_CHECKPOINT
    ckpt = str(args.checkpoint or DEFAULT_CHECKPOINT)
    if learned:
        check_checkpoint(ckpt)
    try:
        files = scenario_files(args.scenarios, args.limit)
    except CliError:
        if not args.scene_cache:
            raise
        # the collection is not on this machine (a GPU call carries only the scene cache): the
        # split's file names (data/usable.csv) that the cache holds
        from warp_sp.sim.lockstep import open_scene_cache
        from warp_sp.scenes.scenario import scenario_id_of
        from warp_sp.scenes.splits import population_files
        cache = open_scene_cache(args.scene_cache)
        files = [str(Path("scenarios") / n) for n in population_files(args.scenarios) if scenario_id_of(n) in cache]
        files = files[: args.limit] if args.limit else files
    workers = args.workers if device == "cpu" or args.backend == "ray" else 1  # Ray: one actor per GPU share
    threads = thread_plan(args.threads, workers)
    run_dir = fresh_run_dir(args.out, RUNS / f"{_dt.date.today().isoformat()}_{args.name}",
                            args.resume, holds_records)
    (run_dir / "records").mkdir(parents=True, exist_ok=True)
    man_path = run_dir / "manifest.json"
    manifest = {"status": "started", "started": now(), "command": ["eval.sweep"] + list(argv if argv is not None
                                                                                       else sys.argv[1:]),
                "planners": {k: list(nmap[k]) for k in kinds}, "fallback": fallback_label(args.sp_fallback_n),
                "checkpoint": repo_relative(ckpt) if learned else None,
                "checkpoint_sha256": file_sha256(ckpt) if learned else None,
                "scenarios": [Path(f).name for f in files],
                "scenario_source": args.scenarios or "bundled", "filter": args.filter, "workers": workers,
                "threads": {**threads, "processes": workers},
                "config": config_to_dict(cfg), "planner_options": planner_options(options, ckpt, cfg.box).as_dict(),
                "validate": _validation_manifest(args.validate), **run_metadata(device)}
    if args.resume and man_path.exists():  # a resumed or extended run keeps what ran before
        old = json.loads(man_path.read_text(encoding="utf-8"))
        old_cfg = {k: v for k, v in (old.get("config") or {}).items() if k != "source"}
        new_cfg = json.loads(json.dumps({k: v for k, v in manifest["config"].items() if k != "source"}))
        if old_cfg and old_cfg != new_cfg:
            raise CliError(f"--config: the run in {run_dir} used other settings; resume it with the same --config "
                           f"or start another --out")
        merged = dict(old.get("planners", {}))
        for k, ns in manifest["planners"].items():
            merged[k] = sorted(set(merged.get(k, [])) | set(ns))
        manifest["planners"] = merged
        manifest["scenarios"] = merge_scenarios(old.get("scenarios", []), manifest["scenarios"])
        manifest["checkpoint"] = manifest["checkpoint"] or old.get("checkpoint")
        manifest["checkpoint_sha256"] = manifest["checkpoint_sha256"] or old.get("checkpoint_sha256")
        manifest["earlier_runs"] = old.get("earlier_runs", []) + [{k: old.get(k) for k in (
            "started", "finished", "status", "commit", "wall_s", "warmup", "threads", "device", "command")}]
        manifest["skipped"] = old.get("skipped", [])
    write_json(man_path, manifest)

    from warp_sp.sim.records import done_ids
    from warp_sp.scenes.scenario import scenario_id_of
    jobs = []
    for k in kinds:
        for n in nmap[k]:
            done = done_ids(run_dir / "records" / f"{k}-{n}.jsonl")
            jobs += [(k, n, p) for p in files if scenario_id_of(p) not in done]
    # scenario-major order keeps each worker's scene cache warm
    jobs.sort(key=lambda j: (j[2], j[0], j[1]))
    handles = {}
    warmups = []
    skipped = {s["file"]: s for s in manifest.get("skipped", [])}
    from warp_sp.app.cli import init_warp_quietly
    from warp_sp.core.evaluator import prepare_kernels  # compiled once, here, before any worker or timed cycle
    init_warp_quietly(args.verbose)
    prepare_kernels(device, announce=lambda s: print(s, file=sys.stderr, flush=True))
    t0 = time.perf_counter()
    if args.scene_cache:
        manifest["scene_cache"] = {"folder": repo_relative(args.scene_cache), **refresh_scene_cache(files, args.scene_cache,
                                                                                                   workers)}
    if args.lockstep:
        jobs, manifest["lockstep"] = run_lockstep_jobs(jobs, run_dir, device, ckpt, threads, cfg, args.verbose,
                                                       options, args.lockstep, args.scene_cache, args.filter)
        write_json(run_dir / "lockstep.json", {"runs": manifest["lockstep"], **run_metadata(device)})
    spec = WorkerSpec(init=_init, initargs=(device, ckpt, threads, cfg, args.verbose, options, args.scene_cache,
                                            args.filter), job=_job,
                      scenario_index=2)
    runner = TaskRunner(spec, config_from_args(args, device=device, workers=workers))
    try:
        with tqdm(total=len(jobs), desc="sweep", unit="run") as bar, runner:
            for kind, n, rec, warm in runner.imap(jobs):
                key = (kind, n)
                if warm is not None:
                    warmups.append(warm)
                if rec.get("skipped") and rec["file"] not in skipped:
                    skipped[rec["file"]] = {"file": rec["file"], "reason": rec["reason"]}
                    tqdm.write(f"{'outside --filter' if rec.get('filtered') else 'skipped'} {rec['file']}: "
                               f"{rec['reason']}", file=sys.stderr)
                if key not in handles:
                    handles[key] = open(run_dir / "records" / f"{kind}-{n}.jsonl", "a")
                handles[key].write(json.dumps(rec) + "\n")
                handles[key].flush()
                bar.set_postfix_str(f"{_label(kind)}-{n} {rec['scenario_id'][:24]} "
                                    f"{'skip' if rec.get('skipped') else rec.get('reason')}")
                bar.update(1)
    except BaseException as e:
        manifest.update(status="failed", failed=now(), error=f"{type(e).__name__}: {e}"[:500],
                        warmup=warmups, skipped=list(skipped.values()), wall_s=time.perf_counter() - t0)
        write_json(man_path, manifest)
        raise
    finally:
        for h in handles.values():
            h.close()
    for task, why in runner.lost:
        print(f"eval.sweep: not done (its worker died {runner.config.max_task_retries + 1} times; --resume retries "
              f"it): {task[0]}-{task[1]} {Path(task[2]).name}: {why}", file=sys.stderr)
    from warp_sp.app.meta import load_average
    manifest.update(finished=now(), wall_s=time.perf_counter() - t0, warmup=warmups, load_average_end=load_average(),
                    warmup_s_total=round(sum(w["warmup_s"] for w in warmups), 4), skipped=list(skipped.values()),
                    runner=runner.stats.as_dict(), lost=[{"task": list(t), "reason": why} for t, why in runner.lost])
    summary = write_outputs(run_dir, manifest)
    run = load_run(run_dir)
    recs = [r for v in run.values() for r in v]
    counts = {"runs": len(recs), "succeeded": sum(1 for r in recs if r.get("success")),
              "failed": sum(1 for r in recs if not r.get("skipped") and not r.get("success")),
              "skipped": sum(1 for r in recs if r.get("skipped")), "files_skipped": len(skipped)}
    manifest.update(status="finished", counts=counts)
    write_json(man_path, manifest)
    print(markdown_table(summary))
    print(f"{counts['runs']} scenario runs: {counts['succeeded']} succeeded, {counts['failed']} failed, "
          f"{counts['skipped']} skipped ({counts['files_skipped']} unreadable files)")
    print(f"results: {run_dir}")
    if not args.no_figures and counts["succeeded"]:
        from eval.figures import make_figures
        make_figures(run_dir, out=args.figures_dir or run_dir / "figures", summary=summary)
    if counts["succeeded"] == 0:
        print("eval.sweep: error: no scenario run succeeded (every one was skipped or failed)", file=sys.stderr)
        return EXIT_NOTHING_RAN
    return 1 if runner.lost else 0


if __name__ == "__main__":
    sys.exit(main())
