"""Record the dense-FOP expert dataset: ``python -m training.record``.

At each 0.1 s of a closed-loop run with FOP over the paper's 34 x 28 x 20 = 19040 grid, the
expert's optimal end state (d*, s_d*, T*) is the label.  Stored per sample: label, ego Frenet
state, the ego poses at t-2, t-1, t (what the BEV stack needs), scenario index and step.
Per scenario a compact ``BevScene`` (polygons + obstacle boxes) is stored instead of images;
BEVs are rendered on the fly at training time.

Layout of the output folder (a build artefact, git-ignored)::

    manifest.json          grid, cost weights, splits, code commit, counts, per-scenario status
    samples.npz            merged samples (written by the final merge step)
    scenes/<id>.npz        BevScene arrays per scenario
    parts/<id>.npz         per-scenario samples (resumable; merged at the end)
    record.jsonl           one closed-loop record per scenario (resume key)
    stats.json, stats.png  dataset statistics

Parallel: ``--workers`` processes, one scenario each at a time; resumable (finished
scenarios are skipped).  Cycles where the expert finds nothing feasible are recorded with
``feasible = 0`` and are not training samples (the episode ends there, as in the paper).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

from warp_sp.provenance import git_commit

import numpy as np

REPO = Path(__file__).resolve().parents[1]


class RecordingPlanner:
    """Wraps a planner and keeps, per cycle, what a training sample needs."""

    def __init__(self, inner):
        self.inner = inner
        self.name = getattr(inner, "name", "expert")
        self.rows: list = []

    def reset(self) -> None:
        self.rows = []
        self.inner.reset()

    def plan(self, ctx):
        from warp_sp.bev import ego_pose_stack

        res = self.inner.plan(ctx)
        poses = ego_pose_stack(ctx.ego_poses) if ctx.ego_poses is not None else np.zeros((3, 3))
        label = res.end_state if res.success else np.full(3, np.nan)
        self.rows.append((ctx.step, ctx.problem.ego.as_array(), poses, label, bool(res.success),
                          float(res.timings.get("evaluate", np.nan))))
        return res


_WORKER = {}


def _init_worker(n_grid: int, threads: int) -> None:
    os.environ.setdefault("WARP_CACHE_PATH", str(REPO / ".warp_cache"))
    from warp_sp.evaluator import BatchEvaluator
    from warp_sp.params import EvalConfig
    from warp_sp.planners import make_fop

    ev = BatchEvaluator(EvalConfig(), device="cpu", cpu_threads=threads)
    _WORKER["planner"] = RecordingPlanner(make_fop(n_grid, ev))


def _record_one(args):
    path, out_dir, max_cycles = args
    from warp_sp.bev import BevScene
    from warp_sp.closed_loop import run_scenario
    from warp_sp.scenario import ScenarioError, build_scene, scenario_id_of

    sid = scenario_id_of(path)
    t = time.perf_counter()
    try:
        scene = build_scene(path)
    except (ScenarioError, Exception) as e:  # noqa: BLE001  a bad file is skipped, never fatal
        return {"scenario_id": sid, "skipped": True, "reason": f"{type(e).__name__}: {e}"}
    planner = _WORKER["planner"]
    rec = run_scenario(scene, planner, max_cycles=max_cycles)
    rows = planner.rows
    bs = BevScene.from_commonroad(scene.scenario, scene.route_lanelet_ids, scene.path.xy,
                                  n_steps=scene.obstacles.n_steps, prediction=scene.obstacles)
    out = Path(out_dir)
    bs.save(out / "scenes" / f"{sid}.npz")
    n = len(rows)
    part = {
        "step": np.array([r[0] for r in rows], np.int32).reshape(n),
        "frenet": np.array([r[1] for r in rows], np.float32).reshape(n, 6),
        "ego_pose": np.array([r[2] for r in rows], np.float32).reshape(n, 3, 3),
        "label": np.array([r[3] for r in rows], np.float32).reshape(n, 3),
        "feasible": np.array([r[4] for r in rows], np.uint8).reshape(n),
        "eval_s": np.array([r[5] for r in rows], np.float32).reshape(n),
    }
    tmp = out / "parts" / f"{sid}.tmp.npz"
    np.savez_compressed(tmp, **part)
    os.replace(tmp, out / "parts" / f"{sid}.npz")
    keep = {k: rec[k] for k in ("scenario_id", "success", "reason", "n_cycles", "mean_cycle_ms", "J_total")
            if k in rec}
    keep.update(n_samples=int(part["feasible"].sum()), n_infeasible=int(n - part["feasible"].sum()),
                wall_s=time.perf_counter() - t)
    return keep


def merge(out_dir: Path, split_of: dict) -> dict:
    """Merge parts/*.npz into samples.npz (train = 0, val = 1); returns counts."""
    parts = sorted((out_dir / "parts").glob("*.npz"))
    parts = [p for p in parts if not p.name.endswith(".tmp.npz")]
    ids, cols = [], {k: [] for k in ("scenario_index", "step", "label", "frenet", "ego_pose", "split")}
    n_infeasible = 0
    for p in parts:
        sid = p.name[: -len(".npz")]
        d = np.load(p)
        ok = d["feasible"].astype(bool)
        n_infeasible += int((~ok).sum())
        if not ok.any():
            continue
        idx = len(ids)
        ids.append(sid)
        m = int(ok.sum())
        cols["scenario_index"].append(np.full(m, idx, np.int32))
        cols["step"].append(d["step"][ok])
        cols["label"].append(d["label"][ok])
        cols["frenet"].append(d["frenet"][ok])
        cols["ego_pose"].append(d["ego_pose"][ok])
        sp = {"train": 0, "val": 1, "test": 2}.get(split_of.get(sid, "train"), 0)
        cols["split"].append(np.full(m, sp, np.uint8))
    if not ids:
        arrays = {"scenario_index": np.zeros(0, np.int32), "step": np.zeros(0, np.int32),
                  "label": np.zeros((0, 3), np.float32), "frenet": np.zeros((0, 6), np.float32),
                  "ego_pose": np.zeros((0, 3, 3), np.float32), "split": np.zeros(0, np.uint8)}
    else:
        arrays = {k: np.concatenate(v) for k, v in cols.items()}
    np.savez_compressed(out_dir / "samples.npz", scenario_ids=np.array(ids), **arrays)
    counts = {"n_samples": int(len(arrays["step"])), "n_scenarios_with_samples": len(ids),
              "n_infeasible_cycles": n_infeasible,
              "per_split": {name: int((arrays["split"] == code).sum()) for name, code in
                            (("train", 0), ("val", 1), ("test", 2))}}
    return counts


def statistics(out_dir: Path, grid) -> dict:
    """Dataset statistics: samples per split, label distributions, share at grid edges,
    infeasible-cycle rate.  Writes stats.json and stats.png."""
    d = np.load(out_dir / "samples.npz")
    lab = d["label"]
    rec = [json.loads(l) for l in open(out_dir / "record.jsonl") if l.strip()]
    n_cyc = sum(r.get("n_samples", 0) + r.get("n_infeasible", 0) for r in rec if not r.get("skipped"))
    n_inf = sum(r.get("n_infeasible", 0) for r in rec if not r.get("skipped"))
    axes = grid.axes()
    names = ("d", "s_d", "T")
    edges = {}
    for i, (nm, ax) in enumerate(zip(names, axes)):
        if len(lab):
            edges[nm] = {"lo": float(np.mean(np.isclose(lab[:, i], ax[0], atol=1e-4))),
                         "hi": float(np.mean(np.isclose(lab[:, i], ax[-1], atol=1e-4)))}
    stats = {"n_samples": int(len(lab)), "per_split": {s: int((d["split"] == c).sum()) for s, c in
                                                       (("train", 0), ("val", 1))},
             "n_scenarios": int(len(d["scenario_ids"])), "n_cycles": int(n_cyc), "n_infeasible_cycles": int(n_inf),
             "infeasible_cycle_rate": float(n_inf / max(n_cyc, 1)), "share_at_grid_edge": edges,
             "label_mean": lab.mean(0).tolist() if len(lab) else None,
             "label_std": lab.std(0).tolist() if len(lab) else None,
             "n_scenarios_skipped": sum(1 for r in rec if r.get("skipped")),
             "n_expert_failures": sum(1 for r in rec if not r.get("skipped") and not r.get("success"))}
    (out_dir / "stats.json").write_text(json.dumps(stats, indent=2))
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, axs = plt.subplots(1, 3, figsize=(12, 3.2))
        for i, (nm, ax, unit) in enumerate(zip(names, axes, ("m", "m/s", "s"))):
            step = (ax[1] - ax[0]) if len(ax) > 1 else 1.0
            bins = np.r_[ax - step / 2, ax[-1] + step / 2]
            axs[i].hist(lab[:, i], bins=bins, color="tab:blue")
            axs[i].set_xlabel(f"{nm}* [{unit}]")
            axs[i].set_ylabel("samples")
        fig.suptitle(f"Expert labels: {len(lab)} samples, {stats['n_scenarios']} scenarios, "
                     f"infeasible-cycle rate {100 * stats['infeasible_cycle_rate']:.1f} %")
        fig.tight_layout()
        fig.savefig(out_dir / "stats.png", dpi=110)
        plt.close(fig)
    except Exception as e:  # pragma: no cover
        stats["figure_error"] = str(e)
    return stats


def main(argv=None) -> int:
    from tqdm import tqdm

    from warp_sp.params import CostWeights, SamplingGrid
    from warp_sp.scenario import scenario_id_of
    from warp_sp.splits import load_split, split_of_files

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--splits", default="train,val", help="comma-separated splits (default train,val)")
    ap.add_argument("--scenarios", default=str(__import__("warp_sp.splits", fromlist=["x"]).SHARED_SCENARIOS), help="folder of the scenario files")
    ap.add_argument("--files", nargs="*", help="explicit scenario files instead of --splits")
    ap.add_argument("--out", default=str(REPO / "datasets" / "expert"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--grid", type=int, default=19040, help="expert grid size (19040 = 34 x 28 x 20)")
    ap.add_argument("--limit", type=int, default=None, help="at most this many scenarios per split")
    ap.add_argument("--max-cycles", type=int, default=None)
    ap.add_argument("--no-resume", action="store_true")
    ap.add_argument("--merge-only", action="store_true", help="only merge parts/ and write the statistics")
    from warp_sp.lockstep import add_lockstep_args
    add_lockstep_args(ap)
    args = ap.parse_args(argv)
    if (args.lockstep or args.scene_cache) and not args.merge_only:
        return record_lockstep(args)

    out = Path(args.out)
    (out / "scenes").mkdir(parents=True, exist_ok=True)
    (out / "parts").mkdir(parents=True, exist_ok=True)
    sf = split_of_files()
    split_of = {Path(f).name[: -len(".xml.gz")]: sp for f, sp in sf.items()}  # every known file
    if args.files:
        files = list(args.files)
        for f in files:
            split_of[scenario_id_of(f)] = sf.get(Path(f).name, "train")
    else:
        files = []
        for sp in args.splits.split(","):
            names = load_split(sp.strip(), usable_only=True)
            if args.limit:
                names = names[: args.limit]
            files += [str(Path(args.scenarios) / n) for n in names]
        for f in files:
            split_of[scenario_id_of(f)] = sf.get(Path(f).name, "train")
    jsonl = out / "record.jsonl"
    if args.merge_only:
        counts = merge(out, split_of)
        stats = statistics(out, SamplingGrid.for_n(args.grid))
        print(json.dumps({"counts": counts, "stats": stats}))
        return 0
    if args.no_resume and jsonl.exists():
        jsonl.unlink()
    from warp_sp.closed_loop import done_ids
    done = done_ids(jsonl)
    todo = [f for f in files if scenario_id_of(f) not in done]
    grid = SamplingGrid.for_n(args.grid)
    manifest = {"what": "dense-FOP expert dataset", "grid": asdict(grid), "grid_size": grid.size,
                "cost_weights": asdict(CostWeights()), "splits": args.splits, "n_files": len(files),
                "code_commit": git_commit(), "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "dt": 0.1, "bev": "rendered on the fly from scenes/<id>.npz (warp_sp.bev.BevScene)"}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    t0 = time.perf_counter()
    n_cycles = 0
    workers = max(1, args.workers)
    threads = 1 if workers > 1 else 2
    jobs = [(f, str(out), args.max_cycles) for f in todo]
    with open(jsonl, "a") as fh, tqdm(total=len(jobs), desc="record", unit="scn") as bar:
        if workers == 1:
            _init_worker(args.grid, threads)
            it = map(_record_one, jobs)
            pool = None
        else:
            pool = mp.get_context("spawn").Pool(workers, initializer=_init_worker, initargs=(args.grid, threads),
                                               maxtasksperchild=50)
            it = pool.imap_unordered(_record_one, jobs)
        for rec in it:
            fh.write(json.dumps(rec) + "\n")
            fh.flush()
            n_cycles += rec.get("n_samples", 0) + rec.get("n_infeasible", 0)
            el = time.perf_counter() - t0
            bar.set_postfix(cycles_per_s=f"{n_cycles / max(el, 1e-9):.1f}")
            bar.update(1)
        if pool is not None:
            pool.close()
            pool.join()
    elapsed = time.perf_counter() - t0
    counts = merge(out, split_of)
    stats = statistics(out, grid)
    manifest.update(counts=counts, wall_s_this_run=elapsed, cycles_this_run=n_cycles,
                    cycles_per_s_this_run=n_cycles / max(elapsed, 1e-9), workers=workers)
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    size = sum(p.stat().st_size for p in out.rglob("*.npz") if "parts" not in p.parts)
    print(json.dumps({"counts": counts, "cycles_per_s": manifest["cycles_per_s_this_run"],
                      "dataset_MiB": size / 2 ** 20, "infeasible_cycle_rate": stats["infeasible_cycle_rate"]}))
    return 0


def _selected_ids(args, cache) -> tuple:
    """(scenario ids, files, split_of) of the --splits / --files selection; with a scene cache only the
    ids it holds (a chunk of the collection), without touching the scenario files."""
    from warp_sp.scenario import scenario_id_of
    from warp_sp.splits import SHARED_SCENARIOS, load_split, split_of_files

    sf = split_of_files()
    split_of = {Path(f).name[: -len(".xml.gz")]: sp for f, sp in sf.items()}
    if args.files:
        files = list(args.files)
    else:
        root = Path(args.scenarios) if getattr(args, "scenarios", None) else SHARED_SCENARIOS
        files = []
        for sp in args.splits.split(","):
            names = load_split(sp.strip(), usable_only=True)
            if args.limit:
                names = names[: args.limit]
            files += [str(root / n) for n in names]
    for f in files:
        split_of[scenario_id_of(f)] = sf.get(Path(f).name, "train")
    if cache is not None:
        files = [f for f in files if scenario_id_of(f) in cache]
    elif missing := [f for f in files if not Path(f).is_file()]:
        raise SystemExit(f"error: --files/--scenarios: no such file: {missing[0]} ({len(missing)} missing)")
    return [scenario_id_of(f) for f in files], files, split_of


def record_lockstep(args) -> int:
    """``--lockstep P`` / ``--scene-cache DIR``: the expert recording with ``warp_sp.lockstep`` (P
    scenarios per evaluator call, on --device), from built or cached scenes.  Writes the same
    folder as the per-scenario recorder (parts/, scenes/, record.jsonl, samples.npz, manifest.json);
    per-sample ``eval_s`` is NaN (a batched cycle has no per-problem time), the manifest's
    ``lockstep`` entry holds the batch times per cycle and the throughput.  On the cached path
    neither CommonRoad nor shapely is imported."""
    from tqdm import tqdm  # noqa: F401  (the lockstep's progress bar)

    from warp_sp.bev import ego_pose_stack
    from warp_sp.closed_loop import _repair_tail, done_ids
    from warp_sp.evaluator import BatchEvaluator
    from warp_sp.lockstep import Lockstep, open_scene_cache, scene_items
    from warp_sp.params import CostWeights, EvalConfig, SamplingGrid
    from warp_sp.planners import make_fop
    from warp_sp.scene_cache import CacheError
    from warp_sp.sparse import bev_scene_of

    try:
        cache = open_scene_cache(args.scene_cache)
    except CacheError as e:
        print(f"error: --scene-cache: {e}", file=sys.stderr)
        return 2
    P = max(int(args.lockstep or 1), 1)
    device = getattr(args, "device", "cpu") or "cpu"
    out = Path(args.out)
    (out / "scenes").mkdir(parents=True, exist_ok=True)
    (out / "parts").mkdir(parents=True, exist_ok=True)
    ids, files, split_of = _selected_ids(args, cache)
    jsonl = out / "record.jsonl"
    if getattr(args, "no_resume", False) and jsonl.exists():
        jsonl.unlink()
    _repair_tail(jsonl)
    done = done_ids(jsonl)
    todo = [f for f, sid in zip(files, ids) if sid not in done]
    items = scene_items(todo, cache)
    grid = SamplingGrid.for_n(args.grid)
    threads = getattr(args, "threads", None) or min(2, os.cpu_count() or 1)
    ev = BatchEvaluator(EvalConfig(), device=device, cpu_threads=threads)
    planner = make_fop(args.grid, ev)
    manifest = {"what": "dense-FOP expert dataset", "grid": asdict(grid), "grid_size": grid.size,
                "cost_weights": asdict(CostWeights()), "splits": args.splits, "n_files": len(files),
                "code_commit": git_commit(), "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "dt": 0.1, "bev": "rendered on the fly from scenes/<id>.npz (warp_sp.bev.BevScene)",
                "mode": "lockstep", "device": device, "threads": threads,
                "scene_cache": None if cache is None else {"folder": str(cache.folder), "entries": len(cache),
                                                           "code_key": cache.index.get("code_key"),
                                                           "precision": cache.index.get("precision")}}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    if items:  # warm-up: kernels compiled and buffers allocated before the timed run
        Lockstep(planner, 1, max_cycles=2, progress=False).run(items[:1], lambda r, s: None)
    rows: dict = {}

    def on_cycle(sid, ctx, res):
        poses = ego_pose_stack(ctx.ego_poses) if ctx.ego_poses is not None else np.zeros((3, 3))
        label = res.end_state if res.success else np.full(3, np.nan)
        rows.setdefault(sid, []).append((ctx.step, ctx.problem.ego.as_array(), poses, label, bool(res.success),
                                         np.nan))  # eval_s: no per-problem time in lockstep mode

    n_cycles = [0]
    fh = open(jsonl, "a")

    def on_record(rec, scene):
        sid = rec["scenario_id"]
        if rec.get("skipped"):
            fh.write(json.dumps(rec) + "\n")
            fh.flush()
            return
        r = rows.pop(sid, [])
        if getattr(scene, "bev_arrays", True) is not None:  # chunks packed with --drop-bev: scenes/ from export-bev
            bev_scene_of(scene).save(out / "scenes" / f"{sid}.npz")
        n = len(r)
        part = {
            "step": np.array([x[0] for x in r], np.int32).reshape(n),
            "frenet": np.array([x[1] for x in r], np.float32).reshape(n, 6),
            "ego_pose": np.array([x[2] for x in r], np.float32).reshape(n, 3, 3),
            "label": np.array([x[3] for x in r], np.float32).reshape(n, 3),
            "feasible": np.array([x[4] for x in r], np.uint8).reshape(n),
            "eval_s": np.array([x[5] for x in r], np.float32).reshape(n),
        }
        tmp = out / "parts" / f"{sid}.tmp.npz"
        np.savez_compressed(tmp, **part)
        os.replace(tmp, out / "parts" / f"{sid}.npz")
        keep = {k: rec[k] for k in ("scenario_id", "success", "reason", "n_cycles", "mean_cycle_ms", "J_total")
                if k in rec}
        keep.update(n_samples=int(part["feasible"].sum()), n_infeasible=int(n - part["feasible"].sum()),
                    wall_s=None, timing=rec.get("timing"))
        n_cycles[0] += n
        fh.write(json.dumps(keep) + "\n")
        fh.flush()

    t0 = time.perf_counter()
    try:
        stats = Lockstep(planner, P, max_cycles=args.max_cycles, desc="record").run(items, on_record, on_cycle)
    finally:
        fh.close()
    elapsed = time.perf_counter() - t0
    counts = merge(out, split_of)
    st = statistics(out, grid)
    manifest.update(counts=counts, wall_s_this_run=elapsed, cycles_this_run=n_cycles[0],
                    cycles_per_s_this_run=n_cycles[0] / max(elapsed, 1e-9), workers=1, lockstep=stats)
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    size = sum(p.stat().st_size for p in out.rglob("*.npz") if "parts" not in p.parts)
    print(json.dumps({"counts": counts, "cycles_per_s": manifest["cycles_per_s_this_run"],
                      "batch_ms": stats["batch_ms"], "dataset_MiB": size / 2 ** 20,
                      "infeasible_cycle_rate": st["infeasible_cycle_rate"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
