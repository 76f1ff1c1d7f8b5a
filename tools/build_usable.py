#!/usr/bin/env python
"""Build ``data/usable.csv``: which scenarios load, route and last >= 3 s at 0.1 s.

For every file of the manifest, ``warp_sp.scenario.build_scene`` is run (2 worker processes,
a per-file timeout via SIGALRM so one huge file cannot stall the run).  Columns:
file, split, usable (1/0), reason (the ScenarioError message without the path, or "ok"),
n_steps (time budget in 0.1 s steps from the start), capped (1 if the budget was cut to the
15 s window), dt_header (the file's dt), dt_source (the step the trajectories really use,
``warp_sp.scenario.effective_dt``), path_length_m (route length ahead of the ego), n_obstacles,
v0 (initial speed [m/s]), v_target, start_clearance_m (rectangle distance ego - nearest
obstacle at the start [m]; below ~0.9 m the evaluator's disc covers already overlap, so every
candidate is infeasible in the first cycle), load_s (seconds for load + route + tables).

Long recordings: ``build_scene`` caps the time budget at 150 steps (15 s) from the start, so every
scenario is a 3-15 s window as in the paper; reaching the end of a capped window without failure
counts as success "window_end" in the closed loop (reported separately from goal / path end).

Usage: python tools/build_usable.py [--workers 2] [--timeout 30] [--limit N] [--out data/usable.csv]
"""
from __future__ import annotations

import argparse
import csv
import os
import signal
import sys
import time
from multiprocessing import Pool
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from warp_sp.scenario import ScenarioError, build_scene, min_obstacle_distance  # noqa: E402
from warp_sp.splits import DEFAULT_MANIFEST, SPLITS_CSV, split_of_files, write_splits  # noqa: E402

FIELDS = ["file", "split", "usable", "reason", "n_steps", "capped", "dt_header", "dt_source", "path_length_m",
          "n_obstacles", "v0", "v_target", "start_clearance_m", "load_s"]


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
        row.update(usable=1, reason="ok", n_steps=sc.n_steps - sc.t_start, capped=int(sc.capped),
                   dt_header=sc.dt_header, dt_source=sc.dt_source, path_length_m=round(sc.path_length_m, 1),
                   n_obstacles=sc.n_obstacles, v0=round(sc.initial_pose[3], 2), v_target=round(sc.v_target, 2))
        x, y, th, _ = sc.initial_pose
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
    row["load_s"] = round(time.perf_counter() - t, 3)
    row["reason"] = row["reason"].replace("\n", " ")
    return row


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--manifest", default=str(DEFAULT_MANIFEST))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--timeout", type=int, default=30)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--out", default=str(ROOT / "data" / "usable.csv"))
    a = ap.parse_args()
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
    with Pool(a.workers, maxtasksperchild=50) as pool, open(tmp, "w", newline="") as fp:
        w = csv.DictWriter(fp, fieldnames=FIELDS)
        w.writeheader()
        for i, row in enumerate(pool.imap_unordered(check_one, jobs, chunksize=1)):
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


if __name__ == "__main__":
    main()
