#!/usr/bin/env python
"""Time the closed loop's exact collision test: ``collides`` (NumPy separating axes,
``rect_overlap``) against ``collides_shapely`` (shapely polygons), on the bundled scenarios.

For every bundled scene, ``--poses`` random ego poses within 20 m of the start at random steps
of its window are tested with both; the answers must agree (exit 1 otherwise).  Each call is
timed after ``--warmup`` untimed calls; the JSON (default runs/bench/collides_cpu.json) holds
median and p95 per call [us], hit counts, versions, thread settings and the commit.

Usage: python tools/bench_collides.py [--poses 500] [--warmup 50] [--out runs/bench/collides_cpu.json]
"""
from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # single-threaded NumPy: the loop calls this once per step

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="collides (NumPy) vs collides_shapely timing")
    ap.add_argument("--poses", type=int, default=500, help="random poses per bundled scene")
    ap.add_argument("--warmup", type=int, default=50, help="untimed calls before timing")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "runs" / "bench" / "collides_cpu.json"))
    a = ap.parse_args(argv)
    if a.poses < 1 or a.warmup < 0:
        print("bench_collides: --poses must be >= 1 and --warmup >= 0", file=sys.stderr)
        return 2
    import shapely

    from warp_sp.app.provenance import git_commit
    from warp_sp.scenes.scenario import build_scene, collides, collides_shapely

    files = sorted((ROOT / "data" / "scenarios").glob("*.xml.gz"))
    if not files:
        print("bench_collides: no bundled scenarios in data/scenarios", file=sys.stderr)
        return 2
    rng = np.random.default_rng(a.seed)
    cases = []
    for f in files:
        sc = build_scene(f)
        x0, y0 = sc.initial_pose[:2]
        for _ in range(a.poses):
            cases.append((sc, x0 + rng.uniform(-20, 20), y0 + rng.uniform(-20, 20), rng.uniform(-np.pi, np.pi),
                          int(rng.integers(sc.t_start, sc.n_steps))))
    res = {}
    answers = {}
    for name, fn in (("numpy_sat", collides), ("shapely", collides_shapely)):
        for sc, x, y, h, k in cases[: a.warmup]:
            fn(sc, x, y, h, k)
        ts, out = [], []
        for sc, x, y, h, k in cases:
            t = time.perf_counter()
            out.append(fn(sc, x, y, h, k))
            ts.append(time.perf_counter() - t)
        us = np.asarray(ts) * 1e6
        res[name] = {"median_us": float(np.median(us)), "p95_us": float(np.percentile(us, 95)), "hits": int(sum(out))}
        answers[name] = out
    disagree = int(sum(p != q for p, q in zip(answers["numpy_sat"], answers["shapely"])))
    doc = {"calls": len(cases), "scenes": len(files), "disagreements": disagree, "results": res,
           "speedup_median": res["shapely"]["median_us"] / res["numpy_sat"]["median_us"],
           "device": f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)",
           "threads": {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")},
           "versions": {"python": platform.python_version(), "numpy": np.__version__, "shapely": shapely.__version__},
           "commit": git_commit()}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    print(json.dumps({k: doc[k] for k in ("calls", "disagreements", "results", "speedup_median")}, indent=2))
    return 1 if disagree else 0


if __name__ == "__main__":
    sys.exit(main())
