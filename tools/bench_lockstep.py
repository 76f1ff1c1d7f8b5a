#!/usr/bin/env python
"""Lockstep against per-scenario closed loops on one machine, same run, interleaved repeats.

Case "closed_loop": FOP-N (default 1000, registry planner: adaptive boxes, safety layer) over the bundled
scenarios (scenes built once, before timing): per scenario in one process (2 threads), per scenario in
2 worker processes (1 thread each: today's sweep), and lockstep with P = all scenarios (2 threads).
Case "recorder": the dense expert (19040 grid) over a few bundled scenarios with --max-cycles:
today's recorder with 2 worker processes against ``--lockstep P`` (scene building included in both).

Reports per mode the wall times (median, p95 over the repeats) and problem-cycles per second, whether
the lockstep records equal the per-scenario ones (reason, cycles, layers, executed states; J within
1e-6 relative), and writes JSON with device, versions and commit.

    python tools/bench_lockstep.py --out runs/bench/lockstep_cpu.json
    # GPU machine (no CommonRoad): scenes from a carried cache folder
    python tools/bench_lockstep.py --device cuda --scene-cache DIR --skip recorder --repeats 2 --out $OUT/ls.json
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

_W: dict = {}


def _init(n: int, threads: int, files: tuple = ()) -> None:
    from warp_sp.core.evaluator import BatchEvaluator
    from warp_sp.core.params import EvalConfig
    from warp_sp.planners.registry import PlannerOptions, make_planner
    from warp_sp.scenes.scenario import build_scene

    _W["planner"] = make_planner("fop", n, BatchEvaluator(EvalConfig(), device="cpu", cpu_threads=threads),
                                 PlannerOptions())
    _W["scenes"] = {f: build_scene(f) for f in files}  # built before any timing
    _W["build"] = build_scene


def _one(path: str) -> int:
    from warp_sp.sim.closed_loop import run_scenario
    sc = _W["scenes"].get(path) or _W["build"](path)
    _W["scenes"][path] = sc
    return run_scenario(sc, _W["planner"])["n_cycles"]


def _stats(a) -> dict:
    a = np.asarray(a, dtype=np.float64)
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "runs": [round(float(x), 3) for x in a]}


def _same(a: dict, b: dict) -> bool:
    from warp_sp.sim.lockstep import TIMING_KEYS
    skip = set(TIMING_KEYS) | {"timing", "lockstep", "error", "J_total", "J_terms", "mean_plan_cost",
                               "min_obstacle_distance"}
    ok = all(a[k] == b.get(k) for k in a if k not in skip)
    return ok and abs(a["J_total"] - b["J_total"]) <= 1e-6 * max(abs(a["J_total"]), 1e-12)


def closed_loop(files: list, n: int, repeats: int, device: str = "cpu", cache_dir: str | None = None,
                batch: int | None = None) -> dict:
    """Per-scenario against lockstep on the same scenes; on the CPU also today's 2 worker processes.
    With ``cache_dir`` the scenes come from a scene cache (no CommonRoad needed: the GPU machine)."""
    from warp_sp.sim.closed_loop import run_scenario
    from warp_sp.core.evaluator import BatchEvaluator
    from warp_sp.sim.lockstep import Lockstep, SceneItem
    from warp_sp.core.params import EvalConfig
    from warp_sp.planners.registry import PlannerOptions, make_planner

    if cache_dir:
        from warp_sp.scenes.scene_cache import SceneCache
        c = SceneCache(cache_dir)
        scenes = [c.load(sid) for sid in c.ids if c.entries[sid]["status"] == "ok"]
    else:
        from warp_sp.scenes.scenario import build_scene
        scenes = [build_scene(f) for f in files]
    pl = make_planner("fop", n, BatchEvaluator(EvalConfig(), device=device, cpu_threads=2), PlannerOptions())
    P = batch or len(scenes)
    items = [SceneItem(s.scenario_id, (lambda s=s: s)) for s in scenes]
    run_scenario(scenes[0], pl, max_cycles=3)  # warm-up (kernels, buffers)
    Lockstep(pl, P, max_cycles=2, progress=False).run(items, lambda r, sc: None)
    modes = ["per_scenario_1proc_2threads", "lockstep_1proc_2threads"]
    pool = None
    if device == "cpu" and not cache_dir:
        modes.insert(1, "per_scenario_2procs_1thread")
        pool = mp.get_context("spawn").Pool(2, initializer=_init, initargs=(n, 1, tuple(files)))
        pool.map(_one, files, chunksize=1)  # warm-up: every worker has built its scenes and compiled once
    walls = {m: [] for m in modes}
    cycles, batch_ms, st = {}, [], {}
    ref = got = None
    try:
        for _ in range(repeats):
            t = time.perf_counter()
            ref = {s.scenario_id: run_scenario(s, pl) for s in scenes}
            walls[modes[0]].append(time.perf_counter() - t)
            cycles[modes[0]] = sum(r["n_cycles"] for r in ref.values())
            if pool is not None:
                t = time.perf_counter()
                cyc = pool.map(_one, files, chunksize=1)
                walls[modes[1]].append(time.perf_counter() - t)
                cycles[modes[1]] = sum(cyc)
            got = {}
            t = time.perf_counter()
            st = Lockstep(pl, P, progress=False).run(items, lambda r, sc: got.__setitem__(r["scenario_id"], r))
            walls[modes[-1]].append(time.perf_counter() - t)
            cycles[modes[-1]] = sum(r["n_cycles"] for r in got.values())
            batch_ms.append(st["batch_ms"])
    finally:
        if pool is not None:
            pool.terminate()
    out = {"planner": pl.name, "device": device, "n_scenarios": len(scenes), "batch": P,
           "scenes": "cache " + str(cache_dir) if cache_dir else "built", "modes": {}}
    for k, w in walls.items():
        out["modes"][k] = {"wall_s": _stats(w), "executed_cycles": cycles[k],
                           "cycles_per_s_median": cycles[k] / float(np.median(w))}
    out["lockstep_batch_ms"] = batch_ms[-1]
    out["lockstep_problem_cycles_per_s"] = st["problem_cycles_per_s"]
    out["lockstep_max_groups"] = st["max_groups"]
    diff = sorted(sid for sid in ref if not _same(ref[sid], got[sid]))
    out["records_identical"] = {"n": len(ref) - len(diff), "of": len(ref), "differing": diff[:20]}
    return out


def recorder(files: list, max_cycles: int, repeats: int, lockstep: int) -> dict:
    from training.record import main as record

    walls = {"per_scenario_2procs": [], f"lockstep_P{lockstep}": []}
    rates = {k: [] for k in walls}
    for _ in range(repeats):
        for mode, extra in (("per_scenario_2procs", ["--workers", "2"]),
                            (f"lockstep_P{lockstep}", ["--lockstep", str(lockstep)])):
            with tempfile.TemporaryDirectory() as d:
                t = time.perf_counter()
                record(["--files", *files, "--grid", "19040", "--max-cycles", str(max_cycles), "--out", d, *extra])
                walls[mode].append(time.perf_counter() - t)
                rates[mode].append(json.loads((Path(d) / "manifest.json").read_text(encoding="utf-8"))["cycles_per_s_this_run"])
    return {"grid": 19040, "n_scenarios": len(files), "max_cycles": max_cycles,
            "modes": {k: {"wall_s": _stats(walls[k]), "cycles_per_s": _stats(rates[k])} for k in walls},
            "note": "cycles_per_s as the recorder reports it (scene building included in both modes)"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=1000, help="FOP grid size of the closed-loop case")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--recorder-files", type=int, default=4, help="bundled scenarios of the recorder case")
    ap.add_argument("--recorder-cycles", type=int, default=40)
    ap.add_argument("--skip", default="", help="comma-separated cases to skip (closed_loop, recorder)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda (the closed-loop case; the recorder case is CPU only)")
    ap.add_argument("--scene-cache", default=None, metavar="DIR",
                    help="closed-loop case on the scenes of this cache folder instead of the bundled files")
    ap.add_argument("--batch", type=int, default=None, help="lockstep P (default: all scenarios at once)")
    ap.add_argument("--out", default=str(ROOT / "runs" / "bench" / "lockstep_cpu.json"))
    args = ap.parse_args(argv)
    os.environ.setdefault("WARP_CACHE_PATH", str(ROOT / ".warp_cache"))
    from warp_sp.app.provenance import git_commit
    from eval.sweep import device_name, versions

    files = sorted(str(p) for p in (ROOT / "data" / "scenarios").glob("*.xml.gz"))
    res = {"schema": "warp_sp.bench_lockstep/1", "date": time.strftime("%Y-%m-%dT%H:%M:%S"), "device": args.device,
           "device_name": device_name(args.device), "host": platform.node(), "load_avg_start": os.getloadavg(),
           "versions": versions(), "commit": git_commit(), "argv": sys.argv[1:], "cases": {}}
    skip = set(args.skip.split(","))
    if "closed_loop" not in skip:
        res["cases"]["closed_loop"] = closed_loop(files, args.n, args.repeats, args.device, args.scene_cache,
                                                  args.batch)
    if "recorder" not in skip and args.device == "cpu" and not args.scene_cache:
        sel = [f for f in files if Path(f).name.startswith(("DEU_Flensburg", "USA_US101", "CHN"))][: args.recorder_files]
        res["cases"]["recorder"] = recorder(sel, args.recorder_cycles, args.repeats, len(sel))
    res["load_avg_end"] = os.getloadavg()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2), encoding="utf-8")
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
