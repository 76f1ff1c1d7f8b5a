"""cProfile of one lockstep run: where the closed loop's host time goes.

    python tools/loop_profile.py --scene-cache build/scene_cache/test --device cpu --p 64 --limit 60

Builds the planner as ``eval.loop_bench`` does (the sweep's defaults), warms it up, runs the
scenarios once untimed for two cycles, then profiles one full lockstep run and prints the stage
times and the top functions by cumulative and by own time.  A diagnostic, not a benchmark: the
profiler slows the Python parts.
"""
from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene-cache", required=True)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--planner", default="fop")
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--p", type=int, default=64)
    ap.add_argument("--limit", type=int, default=0, help="the first K scenarios (0: all)")
    ap.add_argument("--checks", default="kernels", choices=("kernels", "scene"))
    ap.add_argument("--top", type=int, default=45)
    args = ap.parse_args(argv)

    from eval.sweep import planner_options
    from warp_sp.app.cli import apply_threads, init_warp_quietly, warm_up
    from warp_sp.core.config import RunConfig
    from warp_sp.core.evaluator import BatchEvaluator
    from warp_sp.planners.registry import make_planner
    from warp_sp.sim.lockstep import Lockstep, SceneItem, open_scene_cache

    init_warp_quietly()
    apply_threads({"torch": 1, "warp_cpu": 1})
    cache = open_scene_cache(args.scene_cache)
    ids = list(cache.ids)[:args.limit] if args.limit > 0 else list(cache.ids)
    items = [SceneItem(s, lambda s=s: cache.load(s)) for s in ids]
    cfg = RunConfig()
    ev = BatchEvaluator(cfg.evaluator, device=args.device, cpu_threads=1)
    pl = make_planner(args.planner, args.n, ev, planner_options({}, None, cfg.box))
    warm_up(pl, items[0].load())
    Lockstep(pl, args.p, max_cycles=2, progress=False, checks=args.checks).run(items[:args.p], lambda r, s: None)
    prof = cProfile.Profile()
    t = time.perf_counter()
    prof.enable()
    st = Lockstep(pl, args.p, progress=False, checks=args.checks).run(items, lambda r, s: None)
    prof.disable()
    print(f"wall {time.perf_counter() - t:.2f} s, {st['problem_cycles']} problem-cycles, stages "
          + ", ".join(f"{k} {v:.2f} s" for k, v in st["stage_s"].items()))
    pstats.Stats(prof).sort_stats("cumulative").print_stats(args.top)
    pstats.Stats(prof).sort_stats("tottime").print_stats(args.top // 2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
