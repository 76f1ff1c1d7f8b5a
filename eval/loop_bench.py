"""Closed-loop throughput: problem-cycles per second of the lockstep loop against P.

    python -m eval.loop_bench --scene-cache build/scene_cache/test --planner fop --n 1000 \\
        --p 1,16,64,256 --device cpu --threads 1 --out runs/loop_bench_cpu.json

For each P of ``--p``, the planner drives the same scenarios of a scene cache (all of them, or the
first ``--limit`` in the cache's order) through ``warp_sp.sim.lockstep.Lockstep`` with batch P, and
the whole run is timed: wall, problem-cycles per second, and where the time went
(``stage_s``: scene set-up, sampling, evaluation, fallback, roll-out, the safety layer, the step
checks; the rest of the wall is the host loop's per-scenario work: the planning problems, the
records, the slots' refills).  ``--checks kernels,scene`` runs each P with the step checks as the
kernels of ``kernels.episode`` and with the scenes' own NumPy methods (the baseline), in one process.  The
planner is built once and warmed up (kernels compiled, buffers allocated) before the first timed
run, and each P gets an untimed two-cycle run first.  The records are not written.  The JSON
carries the device, versions, commit, thread counts and load (``warp_sp.app.meta.run_metadata``).

The driver is still a Python loop over the slots around the batched evaluator and the batched
step checks; the numbers say how far it is from a loop written wholly as kernels.
"""
from __future__ import annotations

import argparse
import os
import sys
import time


def _ints(s: str) -> list:
    """Comma-separated integers >= 1 (``warp_sp.app.cli.positive_int`` each)."""
    from warp_sp.app.cli import positive_int
    out = [positive_int(x) for x in s.split(",") if x.strip()]
    if not out:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers >= 1, got {s!r}")
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m eval.loop_bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene-cache", required=True, metavar="DIR", help="a scene cache folder (tools/scene_cache.py)")
    ap.add_argument("--planner", default="fop", help="a registered planner kind (fop, sp, rnd, a plug-in)")
    ap.add_argument("--n", type=int, default=1000, help="the planner's N")
    ap.add_argument("--p", type=_ints, default=[1, 16, 64, 256], metavar="P,P,...", help="lockstep batch sizes")
    ap.add_argument("--limit", type=int, default=0, help="the first K scenarios of the cache (0: all)")
    ap.add_argument("--max-cycles", type=int, default=None, help="cycles per scenario at most (default: the scenario's)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda[:k]")
    ap.add_argument("--threads", type=int, default=1, help="torch and Warp CPU threads (recorded)")
    ap.add_argument("--checks", default="kernels", metavar="MODE[,MODE]",
                    help="the step checks: kernels (kernels.episode, batched over the slots; the default), scene "
                         "(each scene's own NumPy methods, the reference), or both: kernels,scene runs every P twice")
    ap.add_argument("--checkpoint", default=None, help="SP: the CVAE checkpoint (default: the bundled one)")
    ap.add_argument("--out", default=None, metavar="FILE.json", help="write the result here")
    return ap


def run(args) -> dict:
    from warp_sp.app.cli import CliError, apply_threads, init_warp_quietly, warm_up, write_json
    from warp_sp.app.meta import load_average, run_metadata
    from warp_sp.core.config import RunConfig
    from warp_sp.core.evaluator import BatchEvaluator
    from warp_sp.planners.registry import make_planner
    from warp_sp.sim.lockstep import Lockstep, SceneItem, open_scene_cache

    from warp_sp.sim.closed_loop import CHECK_MODES
    modes = [m.strip() for m in args.checks.split(",") if m.strip()]
    bad = [m for m in modes if m not in CHECK_MODES]
    if bad or not modes:
        raise CliError(f"--checks: {','.join(bad) or args.checks!r} is not one of {', '.join(CHECK_MODES)}")
    init_warp_quietly()
    threads = apply_threads({"torch": args.threads, "warp_cpu": args.threads})
    cache = open_scene_cache(args.scene_cache)
    ids = list(cache.ids)
    if args.limit > 0:
        ids = ids[:args.limit]
    if not ids:
        raise CliError(f"{args.scene_cache}: the scene cache holds no scenario")
    items = [SceneItem(sid, lambda sid=sid: cache.load(sid)) for sid in ids]
    cfg = RunConfig()
    ev = BatchEvaluator(cfg.evaluator, device=args.device, cpu_threads=args.threads)
    from eval.sweep import planner_options  # the sweep's defaults: warm start, safety layer, speed box
    planner = make_planner(args.planner, args.n, ev, planner_options({}, args.checkpoint, cfg.box))
    meta = run_metadata(args.device, threads)
    t = time.perf_counter()
    warm_up(planner, items[0].load())
    warm_s = time.perf_counter() - t
    result = {"benchmark": "closed-loop lockstep", "command": ["eval.loop_bench", *sys.argv[1:]],
              "planner": f"{args.planner}-{args.n}", "scene_cache": os.fspath(args.scene_cache),
              "n_scenarios": len(items), "max_cycles": args.max_cycles, "warmup_s": warm_s, **meta, "rows": [],
              "note": "wall: the whole lockstep run of the scenarios (scene loading included, as stage_s.setup); "
                      "host_loop_s: wall minus the stages, the per-scenario Python work"}
    rows = result["rows"]
    for P, mode in ((P, m) for P in args.p for m in modes):
        Lockstep(planner, P, max_cycles=2, progress=False, checks=mode).run(items[:min(P, len(items))],
                                                                            lambda r, s: None)
        load0 = load_average()
        ls = Lockstep(planner, P, max_cycles=args.max_cycles, progress=False, checks=mode)
        t = time.perf_counter()
        st = ls.run(items, lambda r, s: None)
        wall = time.perf_counter() - t
        stage = st.get("stage_s", {})
        loop_s = wall - sum(stage.values())
        row = {"P": P, "checks": mode, "wall_s": wall, "problem_cycles": st["problem_cycles"],
               "problem_cycles_per_s": st["problem_cycles"] / wall if wall > 0 else None,
               "iterations": st["iterations"], "mean_active": st.get("mean_active"),
               "stage_s": stage, "host_loop_s": loop_s, "iteration_ms": st.get("iteration_ms"),
               "load_average_start": load0, "load_average_end": load_average()}
        rows.append(row)
        print(f"P {P:5d} {mode:7s}: {row['problem_cycles']:6d} problem-cycles in {wall:7.2f} s = "
              f"{row['problem_cycles_per_s']:8.1f} /s | " + ", ".join(f"{k} {v:.2f} s" for k, v in stage.items())
              + f", host loop {loop_s:.2f} s", flush=True)
        if args.out:  # after every P: a run cut short keeps the finished rows
            write_json(args.out, result)
    return result


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from warp_sp.app.cli import CliError
    try:
        run(args)
    except (CliError, ValueError, KeyError, OSError) as e:
        print(f"eval.loop_bench: {e}", file=sys.stderr)
        return 2
    if args.out:  # written after every P by run()
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
