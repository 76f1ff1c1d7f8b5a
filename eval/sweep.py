"""``python -m eval.sweep``: the paper's N-table for FOP, FISS+ and SP, closed loop.

With no arguments it runs on the scenarios bundled in ``data/scenarios`` with the bundled
checkpoint, on the CPU, with a reduced N list (FOP/FISS+ at 125 and 1000, SP at 16 and 64),
writes ``results/<date>_<name>/`` and draws the figures into ``figures/``.

Output folder:
    manifest.json      planners, grids, checkpoint, scenarios, device, versions, commit
    records/<planner>-<N>.jsonl   one closed-loop record per scenario (resumable)
    table.md / table.csv / table.json   the N-table
    records.json       every per-scenario record (without the executed states)
"""
from __future__ import annotations

import argparse
import csv
import datetime as _dt
import json
import multiprocessing as mp
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from warp_sp.provenance import git_commit  # noqa: F401  (also used by eval.sp_timing)

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "data" / "scenarios"


def _specs() -> dict:
    from warp_sp.registry import planner_specs
    return {s.kind: s for s in planner_specs()}


def device_name(device: str) -> str:
    if device.startswith("cuda"):
        try:
            import torch
            return torch.cuda.get_device_name(0)
        except Exception:  # pragma: no cover
            return device
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip() + f" ({os.cpu_count()} cores)"
    except OSError:  # pragma: no cover
        pass
    return platform.processor() or "cpu"


def versions() -> dict:
    out = {"python": platform.python_version()}
    for mod in ("warp", "torch", "numpy", "commonroad"):
        try:
            m = __import__(mod)
            out[mod] = getattr(m, "__version__", "?")
        except Exception:  # pragma: no cover
            out[mod] = None
    try:
        from importlib.metadata import version
        out["commonroad-io"] = version("commonroad-io")
    except Exception:  # pragma: no cover
        pass
    return out


# --- workers ------------------------------------------------------------------------------------
_W: dict = {}


def _init(device: str, checkpoint: str, threads: int, options: dict | None = None) -> None:
    os.environ.setdefault("WARP_CACHE_PATH", str(REPO / ".warp_cache"))
    import torch
    torch.set_num_threads(max(threads, 1))
    _W.update(device=device, checkpoint=checkpoint, threads=threads, planners={}, scenes={}, options=options or {})


def planner_options(opts: dict, checkpoint: str | None):
    """``PlannerOptions`` from the sweep's plain-dict options (picklable across worker processes)."""
    from warp_sp.params import sampling_box
    from warp_sp.registry import PlannerOptions
    from warp_sp.safety import SafetyConfig
    return PlannerOptions(box=sampling_box(t_range=tuple(opts.get("t_range", (3.0, 5.0)))),
                          safety=SafetyConfig(enabled=bool(opts.get("safety", True))), checkpoint=checkpoint,
                          adaptive_speed=opts.get("speed_box", "adaptive") == "adaptive")


def _planner(kind: str, n: int):
    key = (kind, n)
    if key not in _W["planners"]:
        from warp_sp.evaluator import BatchEvaluator
        from warp_sp.params import EvalConfig
        from warp_sp.registry import make_planner
        ev = BatchEvaluator(EvalConfig(), device=_W["device"], cpu_threads=_W["threads"])
        _W["planners"][key] = make_planner(kind, n, ev, planner_options(_W["options"], _W["checkpoint"]))
    return _W["planners"][key]


def _scene(path: str):
    from warp_sp.scenario import build_scene
    sc = _W["scenes"]
    if path not in sc:
        if len(sc) > 4:
            sc.pop(next(iter(sc)))
        sc[path] = build_scene(path)
    return sc[path]


def _job(args):
    kind, n, path = args
    from warp_sp.closed_loop import run_scenario
    from warp_sp.scenario import scenario_id_of
    sid = scenario_id_of(path)
    try:
        scene = _scene(path)
    except Exception as e:  # noqa: BLE001  a scenario that fails to load is skipped, never fatal
        return kind, n, {"scenario_id": sid, "skipped": True, "reason": f"{type(e).__name__}: {e}"}
    rec = run_scenario(scene, _planner(kind, n))
    rec["planner_kind"], rec["N"] = kind, n
    return kind, n, rec


def run_lockstep_jobs(jobs: list, run_dir: Path, device: str, checkpoint: str, threads: int, options: dict,
                      batch: int, scene_cache: str | None) -> tuple:
    """``--lockstep P``: the jobs of every batchable planner (FOP, SP) run with ``warp_sp.lockstep``,
    P scenarios per evaluator call, records streamed to the same ``records/<kind>-<N>.jsonl``
    (lockstep records carry ``"timing": "lockstep"`` and no per-problem cycle times).  Returns the
    jobs left for the per-scenario loop (FISS+: its sequential search has no batched form) and the
    lockstep statistics (batch time per cycle, problem-cycles per second) per planner and N."""
    from warp_sp.lockstep import Lockstep, open_scene_cache, run_lockstep, scene_items

    cache = open_scene_cache(scene_cache)
    _init(device, checkpoint, threads, options)
    by: dict = {}
    for kind, n, path in jobs:
        by.setdefault((kind, n), []).append(path)
    rest, stats = [], {}
    for (kind, n), paths in by.items():
        planner = _planner(kind, n)
        try:
            Lockstep(planner, 1, progress=False)
        except TypeError:  # FISS+
            rest += [(kind, n, p) for p in paths]
            continue
        items = scene_items(paths, cache)
        Lockstep(planner, 1, max_cycles=2, progress=False).run(items[:1], lambda r, s: None)  # warm-up
        label = _specs()[kind].label
        stats[f"{kind}-{n}"] = run_lockstep(planner, items, run_dir / "records" / f"{kind}-{n}.jsonl", batch=batch,
                                            resume=True, extra={"planner_kind": kind, "N": n}, desc=f"{label}-{n}")
    return rest, stats


# --- table --------------------------------------------------------------------------------------
def load_run(run_dir: Path) -> dict:
    """{(kind, N): [records]} of a run folder (skipped scenarios excluded)."""
    out = {}
    for f in sorted((run_dir / "records").glob("*.jsonl")):
        kind, n = f.stem.rsplit("-", 1)
        recs = []
        for line in open(f):
            line = line.strip()
            if line:
                try:
                    recs.append(json.loads(line))
                except json.JSONDecodeError:
                    pass
        out[(kind, int(n))] = recs
    return out


#: endings of a run, in table order (success first); see warp_sp.closed_loop
OUTCOMES = ("goal_reached", "path_end", "window_end", "collision", "off_road", "timeout",
            "no_feasible_trajectory", "planner_error")


def _planner_failed(r: dict) -> bool:
    """The paper's failure: the planner itself found no feasible trajectory in some cycle."""
    if "planner_failed" in r:
        return bool(r["planner_failed"])
    return r.get("reason") == "no_feasible_trajectory"


def _row(kind: str, n: int, recs: list, ids: set) -> dict:
    from warp_sp.safety import LAYERS
    spec = _specs().get(kind)
    label = spec.label if spec else kind
    times = np.concatenate([np.asarray(r.get("cycle_times_ms", []), float) for r in recs]) if recs else np.zeros(0)
    cycles = sum(len(r.get("cycle_times_ms", [])) for r in recs)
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
        "failures": {k: sum(1 for r in recs if not r.get("success") and r.get("reason") == k)
                     for k in sorted({r.get("reason") for r in recs if not r.get("success")})},
        "layer_steps": layer_steps,
        "safety_share": (1.0 - layer_steps["planner"] / executed) if executed else None,
        "mean_n_evaluated": float(np.mean([r["mean_n_evaluated"] for r in recs if r.get("mean_n_evaluated")]))
        if any(r.get("mean_n_evaluated") for r in recs) else None,
        "stage_ms": {k: float(np.mean(v)) for k, v in stage.items()},
    }


def summarize(run: dict) -> dict:
    """The N-table's numbers.  J_bar is the mean executed cost over the scenarios that every
    planner and N completes successfully (the paper's common-success subset); J_plan_bar the mean
    cost of the chosen plan per cycle over the same subset (Eq. 7 over the plan's own horizon).
    Rows follow the planner registry's order; kinds that are not registered come last."""
    valid = {k: [r for r in v if not r.get("skipped")] for k, v in run.items()}
    skipped = {k: [r for r in v if r.get("skipped")] for k, v in run.items()}
    ids = None
    for recs in valid.values():
        s = {r["scenario_id"] for r in recs if r.get("success")}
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
    for recs in skipped.values():
        for r in recs:
            skip_reasons.setdefault(r["scenario_id"], r.get("reason", "?"))
    loaded = set().union(*[{r["scenario_id"] for r in v} for v in valid.values()]) if valid else set()
    return {"rows": rows, "common_ids": sorted(ids),
            "population": {"run": len(loaded), "skipped": len(skip_reasons),
                           "skip_reasons": _count_reasons(skip_reasons.values())}}


def _count_reasons(reasons) -> dict:
    out: dict = {}
    for r in reasons:
        k = str(r).split(":")[1].strip()[:60] if ":" in str(r) else str(r)[:60]
        out[k] = out.get(k, 0) + 1
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def _pct(v) -> str | None:
    return None if v is None else f"{100 * v:.1f}"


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
    for p in planners:
        out += line("goal (%)", p, lambda r: _pct(r.get("goal_rate")))
    if any(r.get("n_reachable") for r in rows):
        for p in planners:
            out += line("goal, reachable (%)", p, lambda r: _pct(r.get("goal_rate_reachable")))
    for p in planners:
        out += line("success (%)", p, lambda r: _pct(r["success_rate"]))
    for p in planners:
        out += line("safety steps (%)", p, lambda r: _pct(r.get("safety_share")))
    out += ("\nJ̄: executed cost (Eq. 7 summed over the executed run), and J̄ plan: mean cost of the chosen plan "
            f"per cycle, both over the {len(summary['common_ids'])} scenarios that every planner and N completes "
            "successfully. t̄: mean per-cycle planning time (p95, standard deviation). N_fail: scenarios in which "
            "the planner itself (with its fallback) found no feasible trajectory in some cycle (the paper's "
            "measure; the safety layer then drove on). goal: the CommonRoad goal was reached; success also counts "
            "the route's end and the end of a capped window. safety steps: executed steps planned by the safety "
            "layer.\n")
    # outcomes per planner and N
    out += "\n| Planner | N | runs | " + " | ".join(OUTCOMES) + " | previous | stop | emergency |\n"
    out += "|---|---|---|" + "---|" * (len(OUTCOMES) + 3) + "\n"
    for r in rows:
        ls = r.get("layer_steps") or {}
        out += (f"| {r['planner']} | {r['N']} | {r['n_scenarios']} | "
                + " | ".join(str(r.get("outcomes", {}).get(k, 0)) for k in OUTCOMES)
                + f" | {ls.get('previous', 0)} | {ls.get('stop', 0)} | {ls.get('emergency', 0)} |\n")
    pop = summary.get("population") or {}
    out += (f"\nOutcome counts per run; the last three columns count executed steps per safety layer. "
            f"Scenarios run: {pop.get('run', '?')}, skipped at load: {pop.get('skipped', 0)}"
            + (" (" + ", ".join(f"{k}: {v}" for k, v in (pop.get("skip_reasons") or {}).items()) + ")"
               if pop.get("skipped") else "") + ".\n")
    return out


def write_outputs(run_dir: Path) -> dict:
    run = load_run(run_dir)
    summary = summarize(run)
    md = markdown_table(summary)
    (run_dir / "table.md").write_text(md)
    (run_dir / "table.json").write_text(json.dumps(summary, indent=2))
    with open(run_dir / "table.csv", "w", newline="") as f:
        keys = ["planner", "N", "n_scenarios", "J_bar", "J_plan_bar", "n_common", "t_mean_ms", "t_p95_ms",
                "t_std_ms", "p_B", "N_fail", "goal_rate", "goal_rate_reachable", "success_rate", "safety_share",
                "mean_n_evaluated"]
        w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        for r in summary["rows"]:
            w.writerow(r)
    slim = [{k: v for k, v in r.items() if k not in ("executed", "cycle_times_ms")} | {"planner_kind": k_[0], "N": k_[1]}
            for k_, recs in run.items() for r in recs]
    (run_dir / "records.json").write_text(json.dumps(slim))
    return summary


def parse_n(text: str, kinds) -> dict:
    """"125,1000" for all, or "fop=125,1000;sp=16,64"."""
    if "=" not in text:
        vals = tuple(int(v) for v in text.split(",") if v)
        return {k: vals for k in kinds}
    out = {}
    for part in text.split(";"):
        k, v = part.split("=")
        out[k.strip()] = tuple(int(x) for x in v.split(",") if x)
    return out


def scenario_files(arg: str | None, limit: int | None) -> list:
    if arg is None:
        files = sorted(str(p) for p in BUNDLED.glob("*.xml*"))
    elif Path(arg).is_dir():
        files = sorted(str(p) for p in Path(arg).glob("*.xml*"))
    elif Path(arg).is_file():
        files = [arg]
    else:
        from warp_sp.splits import scenario_paths
        files = scenario_paths(arg)
    return files[:limit] if limit else files


def main(argv=None) -> int:
    from tqdm import tqdm

    ap = argparse.ArgumentParser(description="closed-loop N-table of FOP, FISS+ and SP")
    ap.add_argument("--scenarios", default=None, help="folder, file or split name (default: bundled data/scenarios)")
    ap.add_argument("--planners", default="fop,fiss,sp")
    ap.add_argument("--n", default=None, help='N list: "125,1000" or "fop=125,1000;fiss=125;sp=16,64"; '
                                              'default fop/fiss 125,1000 and sp 16,64; "paper" = the full table')
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--checkpoint", default=None, help="SP checkpoint (default: the bundled one)")
    ap.add_argument("--out", default=None, help="run folder (default results/<date>_<name>)")
    ap.add_argument("--name", default="default")
    ap.add_argument("--resume", action="store_true", help="continue the run in --out")
    ap.add_argument("--limit", type=int, default=None, help="at most this many scenarios")
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--t-range", default="3,5", help="planning horizon range T_min,T_max [s] of every grid planner "
                                                      "and the SP fallback (default 3,5: the paper's)")
    ap.add_argument("--safety", choices=("on", "off"), default="on",
                    help="the safety layer (on, default) or the paper's behaviour (off: a cycle without a feasible "
                         "plan ends the run)")
    ap.add_argument("--speed-box", choices=("adaptive", "paper"), default="adaptive",
                    help="sampling box speed range: adaptive (default; the paper's 0-14 m/s, widened for scenes that "
                         "start faster than 11.2 m/s) or paper (always 0-14 m/s)")
    from warp_sp.lockstep import add_lockstep_args
    add_lockstep_args(ap)
    args = ap.parse_args(argv)

    specs = _specs()
    kinds = [k.strip() for k in args.planners.split(",") if k.strip()]
    for k in kinds:
        if k not in specs:
            ap.error(f"--planners: unknown planner {k!r} ({', '.join(specs)})")
    try:
        t_range = tuple(float(v) for v in args.t_range.split(","))
        if len(t_range) != 2 or not (0 < t_range[0] <= t_range[1] <= 5.0):
            raise ValueError
    except ValueError:
        ap.error(f"--t-range: expected T_min,T_max with 0 < T_min <= T_max <= 5, got {args.t_range!r}")
    options = {"t_range": list(t_range), "safety": args.safety == "on", "speed_box": args.speed_box}
    if args.n == "paper":
        nmap = {k: specs[k].paper_n for k in kinds}
    elif args.n:
        nmap = parse_n(args.n, kinds)
    else:
        nmap = {k: specs[k].default_n for k in kinds}
    from warp_sp.sparse import DEFAULT_CHECKPOINT
    ckpt = args.checkpoint or str(DEFAULT_CHECKPOINT)
    if "sp" in kinds and not Path(ckpt).is_file():
        ap.error(f"--checkpoint: {ckpt} not found")
    files = scenario_files(args.scenarios, args.limit)
    if not files:
        ap.error(f"--scenarios: no scenario files found in {args.scenarios or BUNDLED}")
    run_dir = Path(args.out) if args.out else REPO / "results" / f"{_dt.date.today().isoformat()}_{args.name}"
    if run_dir.exists() and not args.resume and any((run_dir / "records").glob("*.jsonl")):
        if args.out:
            ap.error(f"--out: {run_dir} already holds results; pass --resume to continue it")
        run_dir = run_dir.with_name(run_dir.name + time.strftime("_%H%M%S"))
    (run_dir / "records").mkdir(parents=True, exist_ok=True)
    manifest = {"planners": {k: list(nmap.get(k, ())) for k in kinds}, "fallback": "FOP-125 (5x5x5)",
                "checkpoint": ckpt if "sp" in kinds else None, "scenarios": [Path(f).name for f in files],
                "scenario_source": args.scenarios or "bundled", "device": args.device,
                "device_name": device_name(args.device), "workers": args.workers, "versions": versions(),
                "commit": git_commit(), "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "planner_options": planner_options(options, ckpt).as_dict()}
    man_path = run_dir / "manifest.json"
    if args.resume and man_path.exists():  # a resumed or extended run keeps what ran before
        old = json.loads(man_path.read_text())
        merged = dict(old.get("planners", {}))
        for k, ns in manifest["planners"].items():
            merged[k] = sorted(set(merged.get(k, [])) | set(ns))
        manifest["planners"] = merged
        manifest["checkpoint"] = manifest["checkpoint"] or old.get("checkpoint")
        manifest["earlier_runs"] = old.get("earlier_runs", []) + [{k: old.get(k) for k in
                                                                   ("started", "finished", "commit", "wall_s")}]
    man_path.write_text(json.dumps(manifest, indent=2))

    from warp_sp.closed_loop import done_ids
    from warp_sp.scenario import scenario_id_of
    jobs = []
    for k in kinds:
        for n in nmap.get(k, ()):
            done = done_ids(run_dir / "records" / f"{k}-{n}.jsonl")
            jobs += [(k, n, p) for p in files if scenario_id_of(p) not in done]
    # scenario-major order keeps each worker's scene cache warm
    jobs.sort(key=lambda j: (j[2], j[0], j[1]))
    threads = 1 if args.workers > 1 else min(2, os.cpu_count() or 1)
    handles = {}
    t0 = time.perf_counter()
    if args.lockstep or args.scene_cache:
        jobs, manifest["lockstep"] = run_lockstep_jobs(jobs, run_dir, args.device, ckpt, min(2, os.cpu_count() or 1),
                                                       options, max(args.lockstep, 1), args.scene_cache)
        (run_dir / "lockstep.json").write_text(json.dumps({"device": args.device, "device_name": device_name(
            args.device), "versions": versions(), "commit": git_commit(), "runs": manifest["lockstep"]}, indent=2))
    with tqdm(total=len(jobs), desc="sweep", unit="run") as bar:
        if args.workers <= 1 or args.device != "cpu":
            _init(args.device, ckpt, threads, options)
            it = map(_job, jobs)
            pool = None
        else:
            pool = mp.get_context("spawn").Pool(args.workers, initializer=_init, initargs=(args.device, ckpt, threads, options))
            it = pool.imap_unordered(_job, jobs, chunksize=1)
        try:
            for kind, n, rec in it:
                key = (kind, n)
                if key not in handles:
                    handles[key] = open(run_dir / "records" / f"{kind}-{n}.jsonl", "a")
                handles[key].write(json.dumps(rec) + "\n")
                handles[key].flush()
                bar.set_postfix_str(f"{specs[kind].label}-{n} {rec['scenario_id'][:24]} "
                                    f"{'skip' if rec.get('skipped') else rec.get('reason')}")
                bar.update(1)
        finally:
            for h in handles.values():
                h.close()
            if pool is not None:
                pool.terminate()
    manifest["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    manifest["wall_s"] = time.perf_counter() - t0
    (run_dir / "manifest.json").write_text(json.dumps(manifest, indent=2))
    summary = write_outputs(run_dir)
    print(markdown_table(summary))
    print(f"results: {run_dir}")
    if not args.no_figures:
        from eval.figures import make_figures
        make_figures(run_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
