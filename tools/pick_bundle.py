#!/usr/bin/env python
"""Pick the bundled test-split scenarios (``data/scenarios/``) and write their SOURCES.md.

Candidates: usable test-split files (``data/usable.csv``) under a permissive license
(MIT / BSD / Apache / CC).  Each candidate is built and described by its traffic along the
route: a lead vehicle (an obstacle ahead of the ego, within 80 m, |d| < 1.5 m at the start),
the number of obstacles within 30 m of the path, and a drive-brake-drive lead (the lead's speed
drops below 50 % of its start speed and later rises by > 2 m/s).  A varied set is chosen greedily
by data family and traffic type; ``--describe`` only prints the table.

Usage: python tools/pick_bundle.py [--n 14] [--max-mb 4] [--copy]
"""
from __future__ import annotations

import argparse
import csv
import shutil
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from warp_sp.core.refpath import project  # noqa: E402
from warp_sp.scenes.scenario import build_scene  # noqa: E402

from warp_sp.scenes.splits import SHARED_SCENARIOS as SRC  # noqa: E402
PERMISSIVE = ("MIT", "BSD", "Apache", "CC")
#: files per data family (SUMO first: the paper's demo scenarios are SUMO scenes)
QUOTA = {"SUMO": 5, "highD": 3, "NGSIM": 3, "SinD": 2, "inD": 1, "other": 1}


def describe(path: Path) -> dict:
    sc = build_scene(path)
    ob = sc.obstacles
    j0 = sc.t_start
    lead, near, dbd = None, 0, False
    best = np.inf
    for m in range(ob.n_obstacles):
        if not ob.valid[j0, m]:
            continue
        s, d = project(sc.path, *ob.center[j0, m])
        if s <= sc.path.s[0] + 0.5 or s >= sc.path.s[-1] - 0.5:
            continue
        if abs(d) < 30:
            near += 1
        gap = s - sc.initial_state.s
        if 3.0 < gap < 80.0 and abs(d) < 1.5 and gap < best:
            best, lead = gap, m
    if lead is not None:
        steps = np.nonzero(ob.valid[:sc.n_steps, lead])[0]
        c = ob.center[steps, lead]
        v = np.linalg.norm(np.diff(c, axis=0), axis=1) / sc.dt
        if len(v) > 10:
            v0 = float(np.mean(v[:3]))
            k = int(np.argmin(v))
            dbd = bool(v0 > 3.0 and v[k] < 0.5 * v0 and np.max(v[k:]) > v[k] + 2.0)
    return {"n_steps": sc.n_steps - sc.t_start, "v0": sc.initial_pose[3], "n_obst": ob.n_obstacles,
            "near": near, "lead_gap": None if lead is None else round(float(best), 1), "dbd": dbd,
            "dt": sc.dt_source, "capped": sc.capped}


_FOP = None


def fop_outcome(path: Path) -> str:
    """Closed-loop reason of FOP N=125 (CPU evaluator) on the scenario."""
    global _FOP
    from warp_sp.sim.closed_loop import run_scenario
    if _FOP is None:
        from warp_sp.core.evaluator import BatchEvaluator
        from warp_sp.core.params import EvalConfig
        from warp_sp.planners.sampling import make_fop
        _FOP = make_fop(125, BatchEvaluator(EvalConfig(), device="cpu"))
    return run_scenario(build_scene(path), _FOP)["reason"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=15)
    ap.add_argument("--max-mb", type=float, default=4.0)
    ap.add_argument("--copy", action="store_true")
    ap.add_argument("--per-map", type=int, default=1)
    ap.add_argument("--fop", action="store_true", help="keep only candidates FOP N=125 solves closed loop")
    a = ap.parse_args()
    man = {r["file"]: r for r in csv.DictReader(open(SRC / "manifest.csv"))}
    usable = [r for r in csv.DictReader(open(ROOT / "data" / "usable.csv"))
              if r["usable"] == "1" and r["split"] == "test"]
    cands = []
    for r in usable:
        m = man[r["file"]]
        if not m["source_license"].startswith(PERMISSIVE):
            continue
        try:
            info = describe(SRC / r["file"])
        except Exception as e:  # noqa: BLE001
            print("skip", r["file"], e)
            continue
        info.update(file=r["file"], family=m["data_family"], map=m["map"], size=int(m["gz_size_bytes"]),
                    license=m["source_license"], tags=m["tags"], fop=None)
        if a.fop:
            info["fop"] = fop_outcome(SRC / r["file"])
        cands.append(info)
    for c in sorted(cands, key=lambda c: (c["family"], c["file"])):
        print(f'{c["file"]:45s} {c["family"]:10s} n={c["n_steps"]:3d} v0={c["v0"]:5.1f} obst={c["n_obst"]:3d} '
              f'near={c["near"]:3d} lead={c["lead_gap"]} dbd={c["dbd"]} dt={c["dt"]} {c["size"] // 1024} kB {c["license"]} '
              f'fop={c["fop"]}')
    if not a.copy:
        return
    # greedy: drive-brake-drive first, then leads, then many obstacles; spread over families/maps
    def score(c):
        return (c["dbd"], c["lead_gap"] is not None, min(c["near"], 20), c["n_steps"] >= 60, -c["size"])
    chosen, per_map, per_fam, total = [], {}, {}, 0
    for c in sorted(cands, key=score, reverse=True):
        if len(chosen) >= a.n:
            break
        if per_map.get(c["map"], 0) >= a.per_map or per_fam.get(c["family"], 0) >= QUOTA.get(c["family"], 1):
            continue
        if c["size"] > 400_000 or total + c["size"] > a.max_mb * 1e6:
            continue
        if c["v0"] < 1.0:
            continue  # standing start: not a lane-following case
        if a.fop and c["fop"] not in ("goal_reached", "path_end", "window_end"):
            continue
        chosen.append(c)
        per_map[c["map"]] = per_map.get(c["map"], 0) + 1
        per_fam[c["family"]] = per_fam.get(c["family"], 0) + 1
        total += c["size"]
    dst = ROOT / "data" / "scenarios"
    dst.mkdir(parents=True, exist_ok=True)
    for old in dst.glob("*.xml.gz"):
        old.unlink()
    for c in chosen:
        shutil.copy2(SRC / c["file"], dst / c["file"])
    lines = ["# Bundled test-split scenarios", "",
             f"{len(chosen)} CommonRoad scenarios ({total / 1e6:.2f} MB gzip XML) copied unchanged from "
             "`../shared/scenarios` (the project's scenario collection, see its `SOURCES.md`). All are in the "
             "**test** split of `data/splits.csv` (split by map) and usable per `data/usable.csv`. Only files from "
             "repositories under a permissive license (MIT, BSD, Apache) were taken. The scenarios originate from "
             "the CommonRoad benchmark database and the data sets it converts (SUMO simulations, highD, inD, "
             "SinD, NGSIM, ...), which carry their own terms: research use within this project only.", "",
             "Picked by `tools/pick_bundle.py` for varied traffic: a lead vehicle on the route (gap at the start), "
             "obstacles near the path, a lead that brakes and drives on again (drive-brake-drive), several "
             "data families and two time steps (0.1 s and resampled ones).", "",
             "| file | family | steps (0.1 s) | trajectory dt [s] (header: 0.1 for the highD and SinD files, see `effective_dt`) | v0 [m/s] | obstacles | lead gap [m] | drive-brake-drive | "
             "source_repo | source_commit | source_path | license |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in chosen:
        m = man[c["file"]]
        lines.append(f'| {c["file"]} | {c["family"]} | {c["n_steps"]} | {c["dt"]:g} | {c["v0"]:.1f} | {c["n_obst"]} | '
                     f'{c["lead_gap"] if c["lead_gap"] is not None else "-"} | {"yes" if c["dbd"] else "no"} | '
                     f'{m["source_repo"]} | `{m["source_commit"]}` | `{m["source_path"]}` | {m["source_license"]} |')
    (dst / "SOURCES.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"copied {len(chosen)} files, {total / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
