"""Classify the failed closed-loop runs of a sweep: what blocked or hit the ego, and when.

``python tools/classify_failures.py RUN_DIR [--planner fop-1000] [--scenarios ROOT]``

For every record that did not reach the goal (or the planner's first failing cycle, for runs the
safety layer kept alive) the scene is rebuilt and the obstacle nearest to the ego footprint at that
step is classified in the ego frame: ahead / behind / beside, and same direction / oncoming /
crossing by relative heading.  Prints a table and writes ``failures.json`` into RUN_DIR.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from pathlib import Path

import numpy as np


def classify(scene, x, y, th, step) -> dict:
    """The nearest obstacle (rectangle distance) at ``step`` relative to the ego pose."""
    from warp_sp.scenes.scenario import _ego_polygon, _obstacle_polygons
    import shapely

    polys, idx = _obstacle_polygons(scene, step)
    if len(polys) == 0:
        return {"where": "none"}
    dist = shapely.distance(_ego_polygon(x, y, th, 4.569, 1.844), polys)
    k = int(np.argmin(dist))
    j = int(idx[k])
    ob = scene.obstacles
    ox, oy = ob.center[step, j]
    oh = ob.heading[step, j]
    rel = np.array([ox - x, oy - y])
    lon = rel @ np.array([math.cos(th), math.sin(th)])
    lat = rel @ np.array([-math.sin(th), math.cos(th)])
    dh = (oh - th + math.pi) % (2 * math.pi) - math.pi
    prev = ob.center[max(step - 1, 0), j]
    v_obs = float(np.linalg.norm(ob.center[step, j] - prev) / scene.dt) if step > 0 and ob.valid[step - 1, j] else None
    where = "ahead" if lon > abs(lat) else ("behind" if -lon > abs(lat) else "beside")
    motion = "same" if abs(dh) < math.pi / 6 else ("oncoming" if abs(dh) > 5 * math.pi / 6 else "crossing")
    if v_obs is not None and v_obs < 0.3:
        motion = "stationary"
    return {"where": where, "motion": motion, "gap_m": float(dist[k]), "lon_m": float(lon), "lat_m": float(lat),
            "v_obstacle": v_obs, "length": float(ob.length[j]), "width": float(ob.width[j])}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run_dir", type=Path, help="a sweep run folder (with records/)")
    ap.add_argument("--planner", default=None, help="records file stem, e.g. fop-1000 (default: all)")
    ap.add_argument("--scenarios", default=None, help="scenario folder (default: the collection beside the checkout)")
    args = ap.parse_args(argv)
    from warp_sp.scenes.scenario import build_scene
    from warp_sp.scenes.splits import DEFAULT_MANIFEST
    root = Path(args.scenarios) if args.scenarios else DEFAULT_MANIFEST.parent
    files = sorted((args.run_dir / "records").glob(f"{args.planner or '*'}.jsonl"))
    if not files:
        print(f"no records in {args.run_dir / 'records'}", file=sys.stderr)
        return 2
    out = []
    for f in files:
        for line in open(f):
            r = json.loads(line)
            if r.get("skipped") or r.get("reason") == "goal_reached":
                continue
            if r.get("success") and not r.get("planner_failed"):
                continue
            path = root / f"{r['scenario_id']}.xml.gz"
            if not path.exists():
                path = Path("data/scenarios") / f"{r['scenario_id']}.xml.gz"
            scene = build_scene(path, check_start=False)
            ex = r["executed"]
            # the failing moment: the planner's first failing cycle if any, else the end of the run
            i = r["first_fail_cycle"] if r.get("first_fail_cycle") is not None else len(ex) - 1
            i = min(i, len(ex) - 1)
            step, x, y, th, v = ex[i][:5]
            c = classify(scene, x, y, th, int(step))
            c.update(scenario_id=r["scenario_id"], run=f.stem, reason=r["reason"], cycle=i, ego_speed=v,
                     v0=scene.initial_pose[3], v_target=scene.v_target, end_reason_cycle=len(ex) - 1)
            out.append(c)
    cnt = Counter((c["reason"], c.get("where"), c.get("motion")) for c in out)
    print("| reason | nearest obstacle | its motion | runs |\n|---|---|---|---|")
    for (reason, where, motion), n in cnt.most_common():
        print(f"| {reason} | {where} | {motion} | {n} |")
    (args.run_dir / "failures.json").write_text(json.dumps(out, indent=1), encoding="utf-8")
    print(f"{len(out)} runs classified; details in {args.run_dir / 'failures.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
