#!/usr/bin/env python
"""Build ``data/usable.csv``: which scenarios load, route and last >= 3 s at 0.1 s.

For every file of the manifest, ``warp_sp.scenes.scenario.build_scene`` is run (``--workers`` processes,
default 1; a per-file timeout via SIGALRM so one huge file cannot stall the run).  Columns:

* file, split, usable (1/0), reason (the ScenarioError message without the path, or "ok");
* n_planning_problems (in the file), planning_problem_id (the one used: the smallest id);
* n_steps (time budget in 0.1 s steps from the start), capped (1 if the budget was cut to the
  15 s window);
* dt_header (the file's dt), dt_used (the step the trajectories are taken to use,
  ``warp_sp.scenes.scenario.estimate_dt``), dt_note (why);
* path_length_m (route length ahead of the ego), n_obstacles, v0 (initial speed [m/s]),
  v_target (the planner's target, clipped to the box's 14 m/s), v_target_goal (the goal's);
* start_clearance_m (rectangle distance ego - nearest obstacle at the start [m]; below ~0.9 m
  the evaluator's disc covers already overlap);
* start_on_road (1/0, ``off_road`` of the initial pose), start_off_road_m
  (``off_road_distance``), start_heading_error_deg (ego heading vs path heading), route_note;
* spawn_conflict (why the start is not clear, where the scene code reports it; "" otherwise);
* goal_reachable (1/0, ``warp_sp.scenes.scenario.goal_reachable``), goal_reason;
* load_s (seconds for load + route + tables).

For files that are not usable, n_planning_problems and dt_header are still filled when the file
parses.  At the end the per-split counts (``warp_sp.scenes.splits.population_counts``) are printed.

Usage: python tools/build_usable.py [--workers 1] [--timeout 60] [--limit N] [--out data/usable.csv]
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import signal
import sys
import time
from multiprocessing import Pool
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from warp_sp.scenes.scenario import (ScenarioError, build_scene, load_scenario, min_obstacle_distance,  # noqa: E402
                              off_road, off_road_distance)
from warp_sp.scenes.splits import DEFAULT_MANIFEST, SPLITS_CSV, population_counts, split_of_files, write_splits  # noqa: E402

FIELDS = ["file", "split", "usable", "reason", "n_planning_problems", "planning_problem_id", "n_steps", "capped",
          "dt_header", "dt_used", "dt_note", "path_length_m", "n_obstacles", "v0", "v_target", "v_target_goal",
          "start_clearance_m", "start_on_road", "start_off_road_m", "start_heading_error_deg", "route_note",
          "spawn_conflict", "goal_reachable", "goal_reason", "load_s"]


class _Timeout(Exception):
    pass


def _alarm(signum, frame):  # noqa: ARG001
    raise _Timeout()


def check_one(args) -> dict:
    path, timeout = args
    name = os.path.basename(path)
    row = {k: "" for k in FIELDS}
    row["file"] = name
    t = time.perf_counter()
    signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(int(timeout))
    try:
        sc = build_scene(path)
        x, y, th, v0 = sc.initial_pose
        row.update(usable=1, reason="ok", n_planning_problems=sc.n_planning_problems,
                   planning_problem_id=sc.planning_problem_id, n_steps=sc.n_steps - sc.t_start, capped=int(sc.capped),
                   dt_header=sc.dt_header, dt_used=sc.dt_source, dt_note=sc.dt_note,
                   path_length_m=round(sc.path_length_m, 1), n_obstacles=sc.n_obstacles, v0=round(v0, 2),
                   v_target=round(sc.v_target, 2), v_target_goal=round(sc.v_target_goal, 2),
                   start_on_road=int(not off_road(sc, x, y, th)),
                   start_off_road_m=round(off_road_distance(sc, x, y, th), 2),
                   start_heading_error_deg=round(math.degrees(sc.start_heading_error), 1), route_note=sc.route_note,
                   spawn_conflict=getattr(sc, "spawn_conflict", ""),
                   goal_reachable=int(bool(sc.goal_reachable)), goal_reason=sc.goal_reason)
        row["start_clearance_m"] = round(min(min_obstacle_distance(sc, x, y, th, sc.t_start), 999.0), 2)
    except _Timeout:
        row.update(usable=0, reason=f"timeout after {timeout} s")
    except ScenarioError as e:
        msg = str(e)
        row.update(usable=0, reason=msg.split(": ", 1)[1] if ": " in msg else msg)
    except Exception as e:  # noqa: BLE001 - record, never crash the whole run
        row.update(usable=0, reason=f"unexpected {type(e).__name__}: {str(e)[:150]}")
    finally:
        signal.alarm(0)
    if row["usable"] == 0:  # what can still be said about a skipped file
        try:
            scenario, pps = load_scenario(path)
            row.update(n_planning_problems=len(pps.planning_problem_dict), dt_header=float(scenario.dt))
        except ScenarioError:
            pass
    row["load_s"] = round(time.perf_counter() - t, 3)
    for k in ("reason", "dt_note", "route_note", "spawn_conflict", "goal_reason"):
        row[k] = str(row[k]).replace("\n", " ")
    return row


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--manifest", default=str(DEFAULT_MANIFEST))
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--timeout", type=int, default=60)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--out", default=str(ROOT / "data" / "usable.csv"))
    a = ap.parse_args()
    if not Path(a.manifest).is_file():
        print(f"build_usable: manifest {a.manifest} not found", file=sys.stderr)
        sys.exit(2)
    if a.workers < 1 or a.timeout < 1:
        print("build_usable: --workers and --timeout must be >= 1", file=sys.stderr)
        sys.exit(2)
    if not SPLITS_CSV.exists():
        write_splits(a.manifest)
    split = split_of_files()
    root = Path(a.manifest).parent
    with open(a.manifest, newline="") as f:
        files = [r["file"] for r in csv.DictReader(f)]
    if a.limit:
        files = files[: a.limit]
    # big files first would balance better, but keep manifest order for a readable log
    jobs = [(str(root / f), a.timeout) for f in files]
    rows = {}
    t0 = time.time()
    tmp = a.out + ".partial"
    def results():
        if a.workers == 1:
            yield from map(check_one, jobs)
        else:
            with Pool(a.workers, maxtasksperchild=50) as pool:
                yield from pool.imap_unordered(check_one, jobs, chunksize=1)

    with open(tmp, "w", newline="") as fp:
        w = csv.DictWriter(fp, fieldnames=FIELDS)
        w.writeheader()
        for i, row in enumerate(results()):
            row["split"] = split.get(row["file"], "")
            rows[row["file"]] = row
            w.writerow(row)
            fp.flush()
            if (i + 1) % 50 == 0:
                n_ok = sum(int(r["usable"]) for r in rows.values())
                print(f"{i + 1}/{len(jobs)} done, {n_ok} usable, {time.time() - t0:.0f} s", flush=True)
    with open(a.out, "w", newline="") as fp:
        w = csv.DictWriter(fp, fieldnames=FIELDS)
        w.writeheader()
        for f in files:
            w.writerow(rows[f])
    os.unlink(tmp)
    n_ok = sum(int(r["usable"]) for r in rows.values())
    print(f"{n_ok}/{len(rows)} usable, {time.time() - t0:.0f} s")
    print(json.dumps(population_counts(a.out), indent=1))


if __name__ == "__main__":
    main()
