"""``python -m eval.closed_loop --planner fop --n 125 --scenarios DIR``: one planner, closed loop.

Prints success rate, mean J_total and mean/p95 cycle time; records go to --out (JSON lines,
resumable)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    from eval.sweep import scenario_files
    from warp_sp.closed_loop import run_many
    from warp_sp.evaluator import BatchEvaluator
    from warp_sp.params import EvalConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--planner", default="fop", choices=("fop", "fiss", "sp"))
    ap.add_argument("--n", type=int, default=125)
    ap.add_argument("--scenarios", default=None, help="folder, file or split (default: bundled)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--out", default=None)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--no-resume", action="store_true")
    args = ap.parse_args(argv)
    files = scenario_files(args.scenarios, args.limit)
    if not files:
        ap.error(f"--scenarios: no scenario files in {args.scenarios}")
    out = Path(args.out or f"results/closed_loop/{args.planner}-{args.n}.jsonl")

    def make():
        ev = BatchEvaluator(EvalConfig(), device=args.device)
        if args.planner == "fop":
            from warp_sp.planners import make_fop
            return make_fop(args.n, ev)
        if args.planner == "fiss":
            from warp_sp.fiss import make_fiss
            return make_fiss(args.n, ev)
        from warp_sp.sparse import make_sparse_planner
        return make_sparse_planner(args.n, ev, checkpoint=args.checkpoint)

    run_many(files, make, out, resume=not args.no_resume)
    from warp_sp.closed_loop import load_records
    recs = [r for r in load_records(out) if not r.get("skipped")]
    ok = [r for r in recs if r["success"]]
    t = np.concatenate([r["cycle_times_ms"] for r in recs if r["cycle_times_ms"]]) if recs else np.zeros(1)
    print(f"{args.planner}-{args.n}: {len(ok)}/{len(recs)} succeeded "
          f"({', '.join(sorted({r['reason'] for r in recs}))}); "
          f"mean J_total (successes) {np.mean([r['J_total'] for r in ok]) if ok else float('nan'):.2f}; "
          f"cycle {t.mean():.2f} ms mean, {np.percentile(t, 95):.2f} ms p95")
    return 0


if __name__ == "__main__":
    sys.exit(main())
