"""``python -m eval.sweep``: the paper's N-table for FOP, FISS+ and SP, closed loop.

With no arguments it runs on the scenarios bundled in ``data/scenarios`` with the bundled
checkpoint, on the CPU, with a reduced N list (FOP/FISS+ at 125 and 1000, SP at 16 and 64),
writes ``results/<date>_<name>/`` and draws the figures into ``figures/``.

Output folder:
    manifest.json      planners, grids, checkpoint, scenarios, device, versions, commit
    records/<planner>-<N>.jsonl   one closed-loop record per scenario (resumable)
    table.md / table.csv / table.json   the N-table
    records.json       every per-scenario record (without the executed states)
"""
from __future__ import annotations

import argparse
import csv
import datetime as _dt
import json
import multiprocessing as mp
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from warp_sp.provenance import git_commit  # noqa: F401  (also used by eval.sp_timing)

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "data" / "scenarios"
PAPER_N_FOP = (125, 216, 512, 1000)
PAPER_N_SP = (1, 8, 16, 64, 125, 216, 512, 1000)
DEFAULT_N = {"fop": (125, 1000), "fiss": (125, 1000), "sp": (16, 64)}
LABEL = {"fop": "FOP", "fiss": "FISS+", "sp": "SP"}


def device_name(device: str) -> str:
    if device.startswith("cuda"):
        try:
            import torch
            return torch.cuda.get_device_name(0)
        except Exception:  # pragma: no cover
            return device
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip() + f" ({os.cpu_count()} cores)"
    except OSError:  # pragma: no cover
        pass
    return platform.processor() or "cpu"


def versions() -> dict:
    out = {"python": platform.python_version()}
    for mod in ("warp", "torch", "numpy", "commonroad"):
        try:
            m = __import__(mod)
            out[mod] = getattr(m, "__version__", "?")
        except Exception:  # pragma: no cover
            out[mod] = None
    try:
        from importlib.metadata import version
        out["commonroad-io"] = version("commonroad-io")
    except Exception:  # pragma: no cover
        pass
    return out


# --- workers ------------------------------------------------------------------------------------
_W: dict = {}


def _init(device: str, checkpoint: str, threads: int) -> None:
    os.environ.setdefault("WARP_CACHE_PATH", str(REPO / ".warp_cache"))
    import torch
    torch.set_num_threads(max(threads, 1))
    _W.update(device=device, checkpoint=checkpoint, threads=threads, planners={}, scenes={})


def _planner(kind: str, n: int):
    key = (kind, n)
    if key not in _W["planners"]:
        from warp_sp.evaluator import BatchEvaluator
        from warp_sp.params import EvalConfig
        ev = BatchEvaluator(EvalConfig(), device=_W["device"], cpu_threads=_W["threads"])
        if kind == "fop":
            from warp_sp.planners import make_fop
            p = make_fop(n, ev)
        elif kind == "fiss":
            from warp_sp.fiss import make_fiss
            p = make_fiss(n, ev)
        elif kind == "sp":
            from warp_sp.sparse import make_sparse_planner
            p = make_sparse_planner(n, ev, checkpoint=_W["checkpoint"])
        else:
            raise ValueError(kind)
        _W["planners"][key] = p
    return _W["planners"][key]


def _scene(path: str):
    from warp_sp.scenario import build_scene
    sc = _W["scenes"]
    if path not in sc:
        if len(sc) > 4:
            sc.pop(next(iter(sc)))
        sc[path] = build_scene(path)
    return sc[path]


def _job(args):
    kind, n, path = args
    from warp_sp.closed_loop import run_scenario
    from warp_sp.scenario import scenario_id_of
    sid = scenario_id_of(path)
    try:
        scene = _scene(path)
    except Exception as e:  # noqa: BLE001  a scenario that fails to load is skipped, never fatal
        return kind, n, {"scenario_id": sid, "skipped": True, "reason": f"{type(e).__name__}: {e}"}
    rec = run_scenario(scene, _planner(kind, n))
    rec["planner_kind"], rec["N"] = kind, n
    return kind, n, rec


# --- table --------------------------------------------------------------------------------------
def load_run(run_dir: Path) -> dict:
    """{(kind, N): [records]} of a run folder (skipped scenarios excluded)."""
    out = {}
    for f in sorted((run_dir / "records").glob("*.jsonl")):
        kind, n = f.stem.rsplit("-", 1)
        recs = []
        for line in open(f):
            line = line.strip()
            if line:
                try:
                    recs.append(json.loads(line))
                except json.JSONDecodeError:
                    pass
        out[(kind, int(n))] = recs
    return out


def summarize(run: dict) -> dict:
    """The N-table's numbers.  J_bar is the mean executed cost over the scenarios that every
    planner and N completes successfully (the paper's common-success subset)."""
    valid = {k: [r for r in v if not r.get("skipped")] for k, v in run.items()}
    ids = None
    for recs in valid.values():
        s = {r["scenario_id"] for r in recs if r.get("success")}
        ids = s if ids is None else ids & s
    ids = ids or set()
    rows = []
    for (kind, n), recs in sorted(valid.items(), key=lambda kv: (list(LABEL).index(kv[0][0]), kv[0][1])):
        times = np.concatenate([np.asarray(r.get("cycle_times_ms", []), float) for r in recs]) if recs else np.zeros(0)
        cycles = sum(len(r.get("cycle_times_ms", [])) for r in recs)
        fallbacks = sum(int(r.get("n_fallback", 0) or 0) for r in recs)
        common = [r["J_total"] for r in recs if r["scenario_id"] in ids and r.get("J_total") is not None]
        n_succ = sum(1 for r in recs if r.get("success"))
        stage = {}
        for r in recs:
            for k, v in (r.get("stage_ms") or {}).items():
                stage.setdefault(k, []).append(v)
        rows.append({
            "planner": LABEL[kind], "kind": kind, "N": n, "n_scenarios": len(recs),
            "J_bar": float(np.mean(common)) if common else None, "n_common": len(common),
            "t_mean_ms": float(times.mean()) if times.size else None,
            "t_p95_ms": float(np.percentile(times, 95)) if times.size else None,
            "t_std_ms": float(times.std()) if times.size else None,
            "p_B": (fallbacks / cycles if cycles else None) if kind == "sp" else None,
            "N_fail": 1.0 - n_succ / len(recs) if recs else None,
            "success_rate": n_succ / len(recs) if recs else None,
            "failures": {k: sum(1 for r in recs if not r.get("success") and r.get("reason") == k)
                         for k in sorted({r.get("reason") for r in recs if not r.get("success")})},
            "mean_n_evaluated": float(np.mean([r["mean_n_evaluated"] for r in recs if r.get("mean_n_evaluated")]))
            if any(r.get("mean_n_evaluated") for r in recs) else None,
            "stage_ms": {k: float(np.mean(v)) for k, v in stage.items()},
        })
    return {"rows": rows, "common_ids": sorted(ids)}


def markdown_table(summary: dict) -> str:
    rows = summary["rows"]
    ns = sorted({r["N"] for r in rows})
    cell = {(r["planner"], r["N"]): r for r in rows}
    planners = [p for p in ("FOP", "FISS+", "SP") if any(r["planner"] == p for r in rows)]
    head = "| Metric | Method | " + " | ".join(str(n) for n in ns) + " |\n|---|---|" + "---|" * len(ns) + "\n"
    out = head

    def line(metric, p, fn):
        vals = []
        for n in ns:
            r = cell.get((p, n))
            v = fn(r) if r else None
            vals.append("–" if v is None else v)
        return f"| {metric} | {p} | " + " | ".join(vals) + " |\n"

    for p in planners:
        out += line("J̄", p, lambda r: None if r["J_bar"] is None else f"{r['J_bar']:.2f}")
    for p in planners:
        out += line("t̄ [ms]", p, lambda r: None if r["t_mean_ms"] is None else
                    f"{r['t_mean_ms']:.1f} (p95 {r['t_p95_ms']:.1f}, σ {r['t_std_ms']:.1f})")
    if "SP" in planners:
        out += line("p_B (%)", "SP", lambda r: None if r["p_B"] is None else f"{100 * r['p_B']:.1f}")
    for p in planners:
        out += line("N_fail (%)", p, lambda r: None if r["N_fail"] is None else f"{100 * r['N_fail']:.1f}")
    for p in planners:
        out += line("success (%)", p, lambda r: None if r["success_rate"] is None else f"{100 * r['success_rate']:.1f}")
    out += (f"\nJ̄ over the {len(summary['common_ids'])} scenarios that every planner and N completes. "
            "t̄: mean per-cycle planning time (p95, standard deviation).\n")
    return out


def write_outputs(run_dir: Path) -> dict:
    run = load_run(run_dir)
    summary = summarize(run)
    md = markdown_table(summary)
    (run_dir / "table.md").write_text(md)
    (run_dir / "table.json").write_text(json.dumps(summary, indent=2))
    with open(run_dir / "table.csv", "w", newline="") as f:
        keys = ["planner", "N", "n_scenarios", "J_bar", "n_common", "t_mean_ms", "t_p95_ms", "t_std_ms", "p_B",
                "N_fail", "success_rate", "mean_n_evaluated"]
        w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        for r in summary["rows"]:
            w.writerow(r)
    slim = [{k: v for k, v in r.items() if k not in ("executed", "cycle_times_ms")} | {"planner_kind": k_[0], "N": k_[1]}
            for k_, recs in run.items() for r in recs]
    (run_dir / "records.json").write_text(json.dumps(slim))
    return summary


def parse_n(text: str, kinds) -> dict:
    """"125,1000" for all, or "fop=125,1000;sp=16,64"."""
    if "=" not in text:
        vals = tuple(int(v) for v in text.split(",") if v)
        return {k: vals for k in kinds}
    out = {}
    for part in text.split(";"):
        k, v = part.split("=")
        out[k.strip()] = tuple(int(x) for x in v.split(",") if x)
    return out


def scenario_files(arg: str | None, limit: int | None) -> list:
    if arg is None:
        files = sorted(str(p) for p in BUNDLED.glob("*.xml*"))
    elif Path(arg).is_dir():
        files = sorted(str(p) for p in Path(arg).glob("*.xml*"))
    elif Path(arg).is_file():
        files = [arg]
    else:
        from warp_sp.splits import scenario_paths
        files = scenario_paths(arg)
    return files[:limit] if limit else files


def main(argv=None) -> int:
    from tqdm import tqdm

    ap = argparse.ArgumentParser(description="closed-loop N-table of FOP, FISS+ and SP")
    ap.add_argument("--scenarios", default=None, help="folder, file or split name (default: bundled data/scenarios)")
    ap.add_argument("--planners", default="fop,fiss,sp")
    ap.add_argument("--n", default=None, help='N list: "125,1000" or "fop=125,1000;fiss=125;sp=16,64"; '
                                              'default fop/fiss 125,1000 and sp 16,64; "paper" = the full table')
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--checkpoint", default=None, help="SP checkpoint (default: the bundled one)")
    ap.add_argument("--out", default=None, help="run folder (default results/<date>_<name>)")
    ap.add_argument("--name", default="default")
    ap.add_argument("--resume", action="store_true", help="continue the run in --out")
    ap.add_argument("--limit", type=int, default=None, help="at most this many scenarios")
    ap.add_argument("--no-figures", action="store_true")
    args = ap.parse_args(argv)

    kinds = [k.strip() for k in args.planners.split(",") if k.strip()]
    for k in kinds:
        if k not in LABEL:
            ap.error(f"--planners: unknown planner {k!r} (fop, fiss, sp)")
    if args.n == "paper":
        nmap = {"fop": PAPER_N_FOP, "fiss": PAPER_N_FOP, "sp": PAPER_N_SP}
    elif args.n:
        nmap = parse_n(args.n, kinds)
    else:
        nmap = DEFAULT_N
    from warp_sp.sparse import DEFAULT_CHECKPOINT
    ckpt = args.checkpoint or str(DEFAULT_CHECKPOINT)
    if "sp" in kinds and not Path(ckpt).is_file():
        ap.error(f"--checkpoint: {ckpt} not found")
    files = scenario_files(args.scenarios, args.limit)
    if not files:
        ap.error(f"--scenarios: no scenario files found in {args.scenarios or BUNDLED}")
    run_dir = Path(args.out) if args.out else REPO / "results" / f"{_dt.date.today().isoformat()}_{args.name}"
    if run_dir.exists() and not args.resume and any((run_dir / "records").glob("*.jsonl")):
        if args.out:
            ap.error(f"--out: {run_dir} already holds results; pass --resume to continue it")
        run_dir = run_dir.with_name(run_dir.name + time.strftime("_%H%M%S"))
    (run_dir / "records").mkdir(parents=True, exist_ok=True)
    manifest = {"planners": {k: list(nmap.get(k, ())) for k in kinds}, "fallback": "FOP-125 (5x5x5)",
                "checkpoint": ckpt if "sp" in kinds else None, "scenarios": [Path(f).name for f in files],
                "scenario_source": args.scenarios or "bundled", "device": args.device,
                "device_name": device_name(args.device), "workers": args.workers, "versions": versions(),
                "commit": git_commit(), "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
    man_path = run_dir / "manifest.json"
    if args.resume and man_path.exists():  # a resumed or extended run keeps what ran before
        old = json.loads(man_path.read_text())
        merged = dict(old.get("planners", {}))
        for k, ns in manifest["planners"].items():
            merged[k] = sorted(set(merged.get(k, [])) | set(ns))
        manifest["planners"] = merged
        manifest["checkpoint"] = manifest["checkpoint"] or old.get("checkpoint")
        manifest["earlier_runs"] = old.get("earlier_runs", []) + [{k: old.get(k) for k in
                                                                   ("started", "finished", "commit", "wall_s")}]
    man_path.write_text(json.dumps(manifest, indent=2))

    from warp_sp.closed_loop import done_ids
    from warp_sp.scenario import scenario_id_of
    jobs = []
    for k in kinds:
        for n in nmap.get(k, ()):
            done = done_ids(run_dir / "records" / f"{k}-{n}.jsonl")
            jobs += [(k, n, p) for p in files if scenario_id_of(p) not in done]
    # scenario-major order keeps each worker's scene cache warm
    jobs.sort(key=lambda j: (j[2], j[0], j[1]))
    threads = 1 if args.workers > 1 else min(2, os.cpu_count() or 1)
    handles = {}
    t0 = time.perf_counter()
    with tqdm(total=len(jobs), desc="sweep", unit="run") as bar:
        if args.workers <= 1 or args.device != "cpu":
            _init(args.device, ckpt, threads)
            it = map(_job, jobs)
            pool = None
        else:
            pool = mp.get_context("spawn").Pool(args.workers, initializer=_init, initargs=(args.device, ckpt, threads))
            it = pool.imap_unordered(_job, jobs, chunksize=1)
        try:
            for kind, n, rec in it:
                key = (kind, n)
                if key not in handles:
                    handles[key] = open(run_dir / "records" / f"{kind}-{n}.jsonl", "a")
                handles[key].write(json.dumps(rec) + "\n")
                handles[key].flush()
                bar.set_postfix_str(f"{LABEL[kind]}-{n} {rec['scenario_id'][:24]} "
                                    f"{'skip' if rec.get('skipped') else rec.get('reason')}")
                bar.update(1)
        finally:
            for h in handles.values():
                h.close()
            if pool is not None:
                pool.terminate()
    manifest["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    manifest["wall_s"] = time.perf_counter() - t0
    (run_dir / "manifest.json").write_text(json.dumps(manifest, indent=2))
    summary = write_outputs(run_dir)
    print(markdown_table(summary))
    print(f"results: {run_dir}")
    if not args.no_figures:
        from eval.figures import make_figures
        make_figures(run_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
