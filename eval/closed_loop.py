"""``python -m eval.closed_loop --planner fop --n 125 [--scenarios PATH|SPLIT]``: one planner, closed loop.

Runs the planner on every scenario (re-planning every 0.1 s), prints one line per unreadable
file and a summary (success rate, mean J_total, mean / p95 cycle time), and writes a run folder
(``--out``, default ``runs/closed_loop/<date>_<planner>-<N>`` (git-ignored), a new one per run unless
``--resume``)::

    manifest.json    status, planner, settings (--config), threads, warm-up, device, versions, commit
    records.jsonl    one closed-loop record per scenario (resumable)
    plots/<id>.png   with --plot: the run and one cycle's candidate set (--plot-cycle)
    plots/<id>.gif   with --animate: one frame per cycle (.mp4 with --animate mp4 and ffmpeg)

``--export-solution DIR`` writes each executed trajectory as a CommonRoad solution XML;
``--validate commonroad`` checks each executed run with CommonRoad's collision and feasibility
checkers (``warp_sp.app.validate``; the record gets ``cr_valid`` and its parts).
The planner is warmed up (one throw-away cycle on the first scene) before any cycle is timed.
Exit status: 0 when at least one scenario succeeded, 3 when every one was skipped or failed,
2 for bad arguments.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import sys
import time
from pathlib import Path

import numpy as np

from warp_sp.core.paths import RUNS  # noqa: E402  (run folders, git-ignored)
REPO = Path(__file__).resolve().parents[1]


def build_parser() -> argparse.ArgumentParser:
    from warp_sp.app.cli import add_common_args, n_value, planner_labels, positive_int

    ap = argparse.ArgumentParser(prog="eval.closed_loop", description=__doc__.split("\n")[0].strip("`"),
                                 epilog="Split names (train, val, test, <split>-inbox) are looked up in "
                                        "$WARP_SP_SCENARIOS, else in ../shared/scenarios beside the checkout.")
    ap.add_argument("--planner", default="fop", type=_one_planner, metavar="KIND",
                    help="planner: a registered kind (fop, fiss, sp, rnd, or an installed plugin's) or module:object "
                         "for one of your own (see docs/extending.md) (default: fop)")
    ap.add_argument("--n", type=n_value, default=125, metavar="N",
                    help="samples per cycle: FOP / FISS+ a cube k**3 (125, 216, 512, 1000, ...) or 19040; "
                         "SP any N >= 1 (default: 125)")
    ap.add_argument("--scenarios", default=None, metavar="PATH|SPLIT",
                    help="a folder of *.xml / *.xml.gz files, one file, or a split name (default: the bundled "
                         "data/scenarios)")
    ap.add_argument("--limit", type=positive_int, default=None, metavar="K", help="at most K scenarios")
    ap.add_argument("--checkpoint", default=None, metavar="FILE.pt",
                    help="SP checkpoint (default: the bundled warp_sp/assets/sp_default.pt)")
    ap.add_argument("--out", default=None, metavar="DIR",
                    help="run folder (default: runs/closed_loop/<date>_<planner>-<N>, git-ignored, a new one per run)")
    ap.add_argument("--max-cycles", type=positive_int, default=None, metavar="K",
                    help="stop each scenario after K cycles (a timeout unless it succeeded before)")
    ap.add_argument("--plot", action="store_true",
                    help="draw <out>/plots/<scenario>.png: the run, and one cycle's candidates coloured by cost "
                         "or rejection reason with the chosen plan (records candidates: not a timing run)")
    ap.add_argument("--plot-cycle", type=int, default=-1, metavar="K",
                    help="the cycle shown in detail by --plot (default -1: the last one, e.g. the failing cycle)")
    ap.add_argument("--animate", nargs="?", const="gif", default=None, choices=("gif", "mp4"),
                    help="write <out>/plots/<scenario>.gif (or .mp4, needs ffmpeg), one frame per cycle")
    ap.add_argument("--export-solution", default=None, metavar="DIR",
                    help="write each executed trajectory as a CommonRoad solution XML into DIR")
    from warp_sp.app.validate import add_validate_argument
    add_validate_argument(ap)
    add_common_args(ap)
    return ap


def main(argv=None) -> int:
    from warp_sp.app.cli import run_main
    return run_main(_main, argv, prog="eval.closed_loop")


def _one_planner(text: str) -> str:
    """--planner: one kind (``warp_sp.app.cli.planner_list``'s rules)."""
    import argparse

    from warp_sp.app.cli import planner_list
    kinds = planner_list(text)
    if len(kinds) != 1:
        raise argparse.ArgumentTypeError(f"{text!r} names {len(kinds)} planners; --planner takes one")
    return kinds[0]


def _main(argv=None) -> int:
    from tqdm import tqdm

    from warp_sp.app.cli import (EXIT_NOTHING_RAN, CliError, planner_labels, check_checkpoint,
                             check_device, check_n, thread_plan, fresh_run_dir, init_warp_quietly,
                             merge_scenarios, now, scenario_files, apply_threads, skip_reason, warm_up,
                             write_json, repo_relative, file_sha256)
    from warp_sp.sim.closed_loop import run_scenario
    from warp_sp.core.config import config_to_dict, load_config
    from warp_sp.app.meta import run_metadata
    from warp_sp.app.results import read_records
    from warp_sp.scenes.scenario import build_scene, scenario_id_of

    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        check_n(args.planner, args.n)
    except ValueError as e:
        ap.error(f"argument --n: {e}")
    cfg = load_config(args.config, cost=args.cost)
    from warp_sp.planners.registry import get_spec
    needs_checkpoint = get_spec(args.planner).needs_checkpoint
    device = check_device(args.device, args.verbose, need_torch=needs_checkpoint)
    ckpt = None
    if needs_checkpoint:
        from warp_sp.planners.sparse import DEFAULT_CHECKPOINT
        ckpt = check_checkpoint(args.checkpoint or DEFAULT_CHECKPOINT)
    if args.animate == "mp4":
        from matplotlib import animation
        if not animation.writers.is_available("ffmpeg"):
            raise CliError("--animate mp4: ffmpeg is not on the PATH; use --animate (gif)")
    if args.validate == "commonroad":
        from warp_sp.app.validate import check_available
        check_available()  # the extra is installed, or one line
    files = scenario_files(args.scenarios, args.limit)
    label = f"{planner_labels()[args.planner]}-{args.n}"
    default = RUNS / "closed_loop" / f"{_dt.date.today().isoformat()}_{args.planner}-{args.n}"
    run_dir = fresh_run_dir(args.out, default, args.resume, lambda d: (d / "records.jsonl").exists())
    run_dir.mkdir(parents=True, exist_ok=True)
    rec_path = run_dir / "records.jsonl"
    man_path = run_dir / "manifest.json"
    threads = thread_plan(args.threads, 1)
    init_warp_quietly(args.verbose)
    counts = apply_threads(threads)
    recording = bool(args.plot or args.animate)
    manifest = {"status": "started", "started": now(),
                "command": ["eval.closed_loop"] + list(argv if argv is not None else sys.argv[1:]),
                "planner": label, "planner_kind": args.planner, "N": args.n,
                "checkpoint": repo_relative(ckpt) if ckpt else None,
                "checkpoint_sha256": file_sha256(ckpt) if ckpt else None,
                "scenarios": [Path(f).name for f in files], "scenario_source": args.scenarios or "bundled",
                "config": config_to_dict(cfg), "max_cycles": args.max_cycles, "validate": args.validate,
                "recording_candidates": recording, **run_metadata(device, counts)}
    if args.resume and man_path.exists():
        old = json.loads(man_path.read_text(encoding="utf-8"))
        if old.get("planner") not in (None, label):
            raise CliError(f"--resume: {run_dir} holds a {old.get('planner')} run, not {label}")
        manifest["scenarios"] = merge_scenarios(old.get("scenarios", []), manifest["scenarios"])
        manifest["earlier_runs"] = old.get("earlier_runs", []) + [{k: old.get(k) for k in (
            "started", "finished", "status", "commit", "warmup", "threads", "device", "command")}]
    write_json(man_path, manifest)

    done = set()
    if args.resume:  # keep the complete records (a line cut by a kill is dropped and redone)
        kept = read_records(rec_path)
        rec_path.write_text("".join(json.dumps(r) + "\n" for r in kept), encoding="utf-8")
        done = {r["scenario_id"] for r in kept if "scenario_id" in r}
    todo = [f for f in files if scenario_id_of(f) not in done]

    from warp_sp.app.cli import init_warp_quietly
    from warp_sp.core.evaluator import prepare_kernels  # compiled once, here, before any worker or timed cycle
    init_warp_quietly(args.verbose)
    prepare_kernels(device, announce=lambda s: print(s, file=sys.stderr, flush=True))
    from warp_sp.core.evaluator import BatchEvaluator
    evaluator = BatchEvaluator(cfg.evaluator, device=device, cpu_threads=threads["warp_cpu"])
    tap = None
    if recording:
        from warp_sp.app.viz import CycleRecorder, EvaluatorTap
        tap = EvaluatorTap(evaluator)
    try:
        from warp_sp.planners.registry import PlannerOptions, make_planner
        inner = make_planner(args.planner, args.n, tap or evaluator, PlannerOptions(box=cfg.box, checkpoint=ckpt))
    except Exception as e:  # noqa: BLE001  e.g. a checkpoint whose BEV does not match the renderer
        raise CliError(f"{label} cannot be built: {type(e).__name__}: {str(e).splitlines()[0][:300]}") from None
    planner = CycleRecorder(inner, tap) if recording else inner
    veh = cfg.vehicle
    warm = None
    skipped = []
    t0 = time.perf_counter()
    try:
        with open(rec_path, "a") as fh:
            bar = tqdm(todo, desc=label, unit="scn")
            for path in bar:
                sid = scenario_id_of(path)
                try:
                    scene = build_scene(path)
                except Exception as e:  # noqa: BLE001  an unreadable file is reported, recorded and skipped
                    reason = skip_reason(path, e)
                    tqdm.write(f"skipped {path}: {reason}", file=sys.stderr)
                    skipped.append({"file": str(path), "reason": reason})
                    fh.write(json.dumps({"scenario_id": sid, "skipped": True, "file": str(path), "reason": reason})
                             + "\n")
                    fh.flush()
                    continue
                if warm is None:
                    warm = {"planner": label, "scenario_id": sid, "warmup_s": round(warm_up(inner, scene), 4)}
                rec = run_scenario(scene, planner, max_cycles=args.max_cycles, weights=cfg.weights,
                                   ego_length=veh.length, ego_width=veh.width)
                rec["planner_kind"], rec["N"] = args.planner, args.n
                if args.validate == "commonroad":  # after the run: no timed cycle contains it
                    from warp_sp.app.validate import validation_fields
                    rec.update(validation_fields(rec, scene, path))
                fh.write(json.dumps(rec) + "\n")
                fh.flush()
                bar.set_postfix_str(f"{sid[:24]} {rec['reason']}")
                _outputs(args, run_dir, planner, evaluator, scene, rec, cfg)
    except BaseException as e:
        manifest.update(status="failed", failed=now(), error=f"{type(e).__name__}: {e}"[:500], warmup=warm,
                        skipped=skipped, wall_s=time.perf_counter() - t0)
        write_json(man_path, manifest)
        raise
    recs = read_records(rec_path)
    ran = [r for r in recs if not r.get("skipped")]
    ok = [r for r in ran if r.get("success")]
    manifest.update(status="finished", finished=now(), wall_s=time.perf_counter() - t0, warmup=warm,
                    skipped=skipped, counts={"runs": len(recs), "succeeded": len(ok), "failed": len(ran) - len(ok),
                                             "skipped": len(recs) - len(ran)})
    write_json(man_path, manifest)
    t = np.concatenate([np.asarray(r["cycle_times_ms"], float) for r in ran if r.get("cycle_times_ms")] or [np.zeros(0)])
    reasons = ", ".join(f"{k} {sum(1 for r in ran if r.get('reason') == k)}" for k in sorted({r.get("reason") for r in ran}))
    j = f"{np.mean([r['J_total'] for r in ok]):.2f}" if ok else "–"
    cyc = f"{t.mean():.2f} ms mean, {np.percentile(t, 95):.2f} ms p95" if t.size else "no cycle"
    print(f"{label}: {len(ok)}/{len(ran)} succeeded ({reasons or 'none ran'}); {len(recs) - len(ran)} skipped; "
          f"mean J_total (successes) {j}; cycle {cyc}{' (recording candidates)' if recording else ''}")
    if args.validate == "commonroad":
        from warp_sp.app.validate import valid_share
        share, n_val = valid_share(ran)
        print(f"CommonRoad-valid: {sum(1 for r in ran if r.get('cr_valid'))}/{n_val} validated runs"
              + (f" ({100 * share:.1f} %)" if share is not None else "")
              + (f"; not validated: {len(ran) - n_val}" if len(ran) > n_val else ""))
    print(f"results: {run_dir}")
    if not ok:
        print("eval.closed_loop: error: no scenario succeeded (every one was skipped or failed)", file=sys.stderr)
        return EXIT_NOTHING_RAN
    return 0


def _outputs(args, run_dir: Path, planner, evaluator, scene, rec: dict, cfg) -> None:
    """--plot / --animate / --export-solution of one scenario (outside every timed region)."""
    sid = rec["scenario_id"]
    if args.plot or args.animate:
        from warp_sp.app.viz import animate_run, plot_run
        if args.plot:
            p = plot_run(planner.trace, scene, rec, run_dir / "plots" / f"{sid}.png", evaluator=evaluator,
                         vehicle=cfg.vehicle, cycle=args.plot_cycle)
            print(f"plot: {p}", file=sys.stderr)
        if args.animate:
            p = animate_run(planner.trace, scene, run_dir / "plots" / sid, evaluator=evaluator, vehicle=cfg.vehicle,
                            fmt=args.animate)
            print(f"animation: {p}", file=sys.stderr)
    if args.export_solution:
        from warp_sp.app.export import write_solution
        p = write_solution(rec, scene, args.export_solution,
                           computation_time=float(np.sum(rec.get("cycle_times_ms") or [0.0])) / 1e3)
        print(f"solution: {p}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
