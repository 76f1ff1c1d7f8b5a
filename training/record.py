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
    problems/<id>.npz      reference path and v_target per scenario (offline validation, not training)
    parts/<id>.npz         per-scenario samples (resumable; merged at the end)
    record.jsonl           one closed-loop record per scenario (resume key)
    stats.json, stats.png  dataset statistics

Parallel: ``--workers`` processes, one scenario each at a time; ``--resume`` continues a
recording (finished scenarios are skipped; without it an --out that holds one is refused).
The expert is warmed up (one throw-away cycle) before its first timed cycle; warm-up, thread
counts, settings (``--config``), device, versions and commit go into the manifest.  Cycles where the expert finds nothing feasible are recorded with
``feasible = 0`` and are not training samples (the episode ends there, as in the paper).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

from warp_sp.app.provenance import git_commit
from warp_sp.planners.options import LABEL_BAND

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
        res = self.inner.plan(ctx)
        self.rows.append(sample_row(ctx, res, float(res.timings.get("evaluate", np.nan))))
        return res


def sample_row(ctx, res, eval_s: float) -> tuple:
    """One cycle's sample (the row layout of ``part_arrays``): step, ego Frenet state, pose stack,
    label, feasible, evaluation time [s], the cycle's target speed.  A label only where the expert
    itself found the plan (not the safety layer's stop)."""
    from warp_sp.scenes.bev import ego_pose_stack

    poses = ego_pose_stack(ctx.ego_poses) if ctx.ego_poses is not None else np.zeros((3, 3))
    ok = bool(res.success) and not bool(getattr(res, "planner_failed", False))
    label = res.end_state if ok else np.full(3, np.nan)
    top = (res.info or {}).get("top") if ok else None  # the expert's labels (good_feasible)
    return (ctx.step, ctx.problem.ego.as_array(), poses, label, ok, eval_s, float(ctx.problem.v_target),
            float(min(ctx.problem.s_max, 1e30)), int(res.n_feasible), top)


_WORKER = {}


def part_arrays(rows: list) -> dict:
    """One scenario's samples (the rows a recording planner kept per cycle: step, ego Frenet
    state, pose stack, label, feasible, evaluation time, the cycle's target speed: the goal timing
    of ``warp_sp.sim.closed_loop`` can lower it below the scene's) as the arrays of ``parts/<id>.npz``."""
    n = len(rows)
    return {
        "step": np.array([r[0] for r in rows], np.int32).reshape(n),
        "frenet": np.array([r[1] for r in rows], np.float32).reshape(n, 6),
        "ego_pose": np.array([r[2] for r in rows], np.float32).reshape(n, 3, 3),
        "label": np.array([r[3] for r in rows], np.float32).reshape(n, 3),
        "feasible": np.array([r[4] for r in rows], np.uint8).reshape(n),
        "eval_s": np.array([r[5] for r in rows], np.float32).reshape(n),
        "v_target": np.array([r[6] for r in rows], np.float32).reshape(n),
        "s_max": np.array([r[7] for r in rows], np.float32).reshape(n),
        "n_feasible": np.array([r[8] for r in rows], np.int32).reshape(n),
        **_top_arrays(rows),
    }


def _top_arrays(rows: list) -> dict:
    """top_ends (n, K, 3) float16 and top_costs (n, K) float32 (NaN / inf where a cycle had fewer
    than K labels, or none) of rows that carry the expert's labels; {} if none do."""
    k = max((len(r[9][1]) for r in rows if r[9] is not None), default=0)
    if k == 0:
        return {}
    ends = np.full((len(rows), k, 3), np.nan, np.float16)
    costs = np.full((len(rows), k), np.inf, np.float32)
    for i, r in enumerate(rows):
        if r[9] is not None:
            ends[i], costs[i] = r[9][0].astype(np.float16), r[9][1]
    return {"top_ends": ends, "top_costs": costs}


def expert_kind(spec: str) -> str:
    """The planner kind of ``--expert``: a registered kind as it is, or ``module:object`` registered
    here (``warp_sp.planners.registry.register_from``; its first kind).  Raises ValueError."""
    from warp_sp.planners.registry import get_spec, load_plugins, register_from
    load_plugins()
    if ":" in spec:
        return register_from(spec)[0]
    get_spec(spec)  # one line for an unknown kind
    return spec


def _init_worker(n_grid: int, threads: dict, device: str = "cpu", config=None, verbose: bool = False,
                 labels: int = 0, expert: str = "fop") -> None:
    from warp_sp.app.cli import apply_threads, init_warp_quietly
    from warp_sp.planners.registry import PlannerOptions, make_planner
    from warp_sp.core.config import RunConfig
    from warp_sp.core.evaluator import BatchEvaluator

    init_warp_quietly(verbose)
    cfg = config or RunConfig()
    _WORKER["threads"] = apply_threads(threads)
    _WORKER["config"] = cfg
    ev = BatchEvaluator(cfg.evaluator, device=device, cpu_threads=threads["warp_cpu"])
    kind = expert_kind(expert)  # in every worker process: a module:object expert registers here too
    _WORKER["planner"] = RecordingPlanner(make_planner(kind, n_grid, ev, PlannerOptions(box=cfg.box, keep_top=labels)))
    _WORKER["warm"] = False


def _store(out: Path, sid: str, bev, problem: dict, part: dict) -> None:
    """scenes/<id>.npz, problems/<id>.npz and parts/<id>.npz (the part last and atomically: it
    marks the scenario done)."""
    bev.save(out / "scenes" / f"{sid}.npz")
    np.savez_compressed(out / "problems" / f"{sid}.npz", **problem)
    tmp = out / "parts" / f"{sid}.tmp.npz"
    np.savez_compressed(tmp, **part)
    os.replace(tmp, out / "parts" / f"{sid}.npz")


def _record_one(args, data: bytes | None = None):
    """One scenario: (path, out_dir, max_cycles).  Writes its files into out_dir and returns its
    record; with out_dir None (Ray backend: only the driver writes) returns (record, files) for
    the driver to pass to ``_store``.  ``data``: the file's bytes when the Ray backend ships them."""
    path, out_dir, max_cycles = args
    from warp_sp.scenes.bev import BevScene
    from warp_sp.sim.closed_loop import run_scenario
    from warp_sp.sim.runner import task_scene
    from warp_sp.scenes.scenario import ScenarioError, scenario_id_of

    sid = scenario_id_of(path)
    t = time.perf_counter()
    try:
        scene = task_scene(path, data)
    except (ScenarioError, Exception) as e:  # noqa: BLE001  a bad file is skipped, never fatal
        from warp_sp.app.cli import skip_reason
        return {"scenario_id": sid, "skipped": True, "file": str(path), "reason": skip_reason(path, e)}
    planner = _WORKER["planner"]
    warm = None
    if not _WORKER["warm"]:  # one throw-away cycle before the first timed one (kernels, buffers)
        from warp_sp.app.cli import warm_up
        warm = {"scenario_id": sid, "warmup_s": round(warm_up(planner.inner, scene), 4), "pid": os.getpid(),
                "threads": _WORKER["threads"]}
        _WORKER["warm"] = True
    veh = _WORKER["config"].vehicle
    rec = run_scenario(scene, planner, max_cycles=max_cycles, weights=_WORKER["config"].weights,
                       ego_length=veh.length, ego_width=veh.width)
    rows = planner.rows
    bs = BevScene.from_commonroad(scene.scenario, scene.route_lanelet_ids, scene.path.xy,
                                  n_steps=scene.obstacles.n_steps, prediction=scene.obstacles)
    from training.dataset import problem_arrays
    problem = problem_arrays(scene.path, scene.v_target, bs.origin, sid, scene.t_start, scene.n_steps)
    n = len(rows)
    part = part_arrays(rows)
    if out_dir is not None:
        _store(Path(out_dir), sid, bs, problem, part)
    keep = {k: rec[k] for k in ("scenario_id", "success", "reason", "n_cycles", "mean_cycle_ms", "J_total")
            if k in rec}
    keep.update(n_samples=int(part["feasible"].sum()), n_infeasible=int(n - part["feasible"].sum()),
                wall_s=time.perf_counter() - t)
    if warm is not None:
        keep["warmup"] = warm  # moved into the manifest by main()
    return keep if out_dir is not None else (keep, (bs, problem, part))


def merge(out_dir: Path, split_of: dict) -> dict:
    """Merge parts/*.npz into samples.npz (train = 0, val = 1); returns counts."""
    parts = sorted((out_dir / "parts").glob("*.npz"))
    parts = [p for p in parts if not p.name.endswith(".tmp.npz")]
    ids, cols = [], {k: [] for k in ("scenario_index", "step", "label", "frenet", "ego_pose", "split", "v_target",
                                     "s_max", "n_feasible", "top_ends", "top_costs")}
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
        cols["v_target"].append(d["v_target"][ok] if "v_target" in d.files else np.full(m, np.nan, np.float32))
        for k in ("s_max", "n_feasible", "top_ends", "top_costs"):  # recordings with the expert's top K
            if k in d.files:
                cols[k].append(d[k][ok])
        sp = {"train": 0, "val": 1, "test": 2}.get(split_of.get(sid, "train"), 0)
        cols["split"].append(np.full(m, sp, np.uint8))
    if not ids:
        arrays = {"scenario_index": np.zeros(0, np.int32), "step": np.zeros(0, np.int32),
                  "label": np.zeros((0, 3), np.float32), "frenet": np.zeros((0, 6), np.float32),
                  "ego_pose": np.zeros((0, 3, 3), np.float32), "split": np.zeros(0, np.uint8),
                  "v_target": np.zeros(0, np.float32)}
    else:
        arrays = {k: np.concatenate(v) for k, v in cols.items() if v and len(v) == len(ids)}
    np.savez_compressed(out_dir / "samples.npz", scenario_ids=np.array(ids), **arrays)
    counts = {"n_samples": int(len(arrays["step"])), "n_scenarios_with_samples": len(ids),
              "n_infeasible_cycles": n_infeasible,
              "per_split": {name: int((arrays["split"] == code).sum()) for name, code in
                            (("train", 0), ("val", 1), ("test", 2))}}
    return counts


def _stats_n(n: int) -> int:
    """The grid whose axes the statistics measure the labels against: the expert's own where it is a
    grid size, else the dense grid over the same box (another --expert: its box edges)."""
    from warp_sp.core.params import EXPERT_N, is_grid_size
    return n if is_grid_size(n) else EXPERT_N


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
    (out_dir / "stats.json").write_text(json.dumps(stats, indent=2), encoding="utf-8")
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


def build_parser() -> argparse.ArgumentParser:
    from warp_sp.app.cli import add_common_args, positive_int

    ap = argparse.ArgumentParser(
        prog="training.record", description="Record the dense-FOP expert dataset (labels for the CVAE).",
        epilog="Split files are looked up in --scenarios, by default $WARP_SP_SCENARIOS, else ../shared/scenarios "
               "beside the checkout.")
    ap.add_argument("--splits", default="train,val", metavar="LIST",
                    help="comma-separated splits among train, val, test (default: train,val)")
    ap.add_argument("--scenarios", default=None, metavar="DIR",
                    help="folder of the scenario collection (default: $WARP_SP_SCENARIOS, else ../shared/scenarios)")
    ap.add_argument("--files", nargs="*", metavar="FILE", help="explicit scenario files instead of --splits")
    ap.add_argument("--out", default=str(REPO / "datasets" / "expert"), metavar="DIR",
                    help="dataset folder (default: datasets/expert)")
    ap.add_argument("--workers", type=positive_int, default=2, metavar="K", help="worker processes (default: 2)")
    ap.add_argument("--labels", type=int, default=16, metavar="K",
                    help="keep K labels per cycle besides the expert's choice: the feasible end states within "
                         "5 %% of its cost, stratified by rank (top_ends / top_costs in samples.npz; the "
                         "near-optimal set a sampler can learn; warp_sp.planners.sampling.good_feasible); "
                         "0: the choice only; default 16")
    ap.add_argument("--grid", type=positive_int, default=19040, metavar="N",
                    help="expert grid size: 19040 = 34 x 28 x 20 (default), or a cube k**3; the N of another --expert")
    ap.add_argument("--expert", default="fop", metavar="KIND",
                    help="the planner whose choices become the labels: a registered kind (default fop, the dense "
                         "grid; those of installed plug-ins too) or module:object for a planner of your own on the "
                         "Python path (a PlannerSpec, see docs/extending.md); label sets (--labels) come from "
                         "grid and sampling planners")
    ap.add_argument("--limit", type=positive_int, default=None, metavar="K", help="at most K scenarios per split")
    ap.add_argument("--max-cycles", type=positive_int, default=None, metavar="K",
                    help="stop each scenario after K cycles")
    ap.add_argument("--start-minutes", type=float, default=None, metavar="M",
                    help="with --lockstep: start no scenario after M minutes (the running ones finish, the rest "
                         "are left for --resume); for a device call of fixed length")
    ap.add_argument("--order", choices=("name", "hashed"), default="name",
                    help="with --lockstep: the order in which scenarios are started: by name (default), or "
                         "by a hash of the name, so that a recording cut short (--start-minutes, a snapshot "
                         "of a running recorder) is a spread sample of the selection, not its first countries")
    ap.add_argument("--merge-only", action="store_true", help="only merge parts/ and write the statistics")
    ap.add_argument("--problems-from", default=None, metavar="CACHE",
                    help="with --merge-only: (re)write problems/<id>.npz of the recorded scenarios from this scene "
                         "cache, as the recorder writes them (a GPU call returns only the parts)")
    from warp_sp.sim.lockstep import add_lockstep_args
    add_lockstep_args(ap, device=False)  # --device comes with add_common_args
    add_common_args(ap)
    from warp_sp.sim.runner import add_runner_arguments
    add_runner_arguments(ap)
    return ap


def problem_of(scene, sid: str) -> dict:
    """problems/<id>.npz arrays of a built or cached scene, exactly as the recorder writes them."""
    from training.dataset import problem_arrays
    pose = getattr(scene, "initial_pose", None)
    return problem_arrays(scene.path, scene.v_target, scene.bev_origin, sid, scene.t_start, scene.n_steps,
                          float(pose[3]) if pose is not None else float("nan"))


def export_problems(cache_dir, out, ids) -> int:
    """Write out/problems/<id>.npz for ``ids`` from a scene cache; returns the number written."""
    from warp_sp.scenes.scene_cache import SceneCache
    cache = SceneCache(cache_dir)
    (Path(out) / "problems").mkdir(parents=True, exist_ok=True)
    n = 0
    for sid in ids:
        if sid not in cache:
            raise KeyError(f"{cache_dir} does not hold {sid}")
        np.savez_compressed(Path(out) / "problems" / f"{sid}.npz", **problem_of(cache.load(sid), sid))
        n += 1
    return n


def main(argv=None) -> int:
    from warp_sp.app.cli import run_main
    return run_main(_main, argv, prog="training.record")


def _main(argv=None) -> int:
    from tqdm import tqdm

    from warp_sp.scenes.bev import BevConfig
    from warp_sp.planners.registry import PlannerOptions
    from warp_sp.app.cli import (CliError, check_device, check_n, thread_plan, now, scenario_root, split_names,
                             write_json)
    from warp_sp.core.config import config_to_dict, grid_for, load_config
    from warp_sp.app.meta import run_metadata
    from warp_sp.scenes.scenario import scenario_id_of
    from warp_sp.scenes.splits import SPLITS, load_split, split_of_files

    ap = build_parser()
    args = ap.parse_args(argv)
    from warp_sp.sim.runner import TaskRunner, WorkerSpec, check_runner_args, config_from_args
    check_runner_args(ap, args)
    if args.backend == "ray" and (args.lockstep or args.scene_cache):
        ap.error("--backend ray: not with --lockstep / --scene-cache (the lockstep recorder runs in this process)")
    try:
        args.expert_kind = expert_kind(args.expert)
    except (ValueError, TypeError, KeyError) as e:
        ap.error(f"argument --expert: {e}")
    try:
        check_n(args.expert_kind, args.grid)
    except ValueError as e:
        ap.error(f"argument --grid: {e}")
    if args.labels < 0:
        ap.error(f"argument --labels: must be an int >= 0, got {args.labels}")
    splits = [s.strip() for s in args.splits.split(",") if s.strip()]
    for sp in splits:
        if sp not in SPLITS:
            ap.error(f"argument --splits: unknown split {sp!r}; choose from {', '.join(SPLITS)}")
    if args.start_minutes is not None:
        if not (args.start_minutes >= 0):
            ap.error(f"argument --start-minutes: must be >= 0, got {args.start_minutes}")
        if not (args.lockstep or args.scene_cache):
            ap.error("argument --start-minutes: only with --lockstep / --scene-cache")
    if args.order != "name" and not (args.lockstep or args.scene_cache):
        ap.error("argument --order: only with --lockstep / --scene-cache")
    cfg = load_config(args.config, cost=args.cost)
    device = check_device(args.device, args.verbose)
    if (args.lockstep or args.scene_cache) and not args.merge_only:
        return record_lockstep(args)
    out = Path(args.out)
    jsonl = out / "record.jsonl"
    if jsonl.exists() and not (args.resume or args.merge_only):
        raise CliError(f"--out: {out} already holds a recording; pass --resume to continue it or choose another --out")
    sf = split_of_files()
    split_of = {Path(f).name[: -len(".xml.gz")]: sp for f, sp in sf.items()}  # every known file
    if args.files:
        files = list(args.files)
        for f in files:
            if not Path(f).is_file():
                raise CliError(f"--files: no such file: {f}")
    elif args.merge_only:  # the splits come from data/splits.csv: no scenario files needed
        files = []
    else:
        root = Path(args.scenarios) if args.scenarios else scenario_root()
        if not root.is_dir():
            raise CliError(f"--scenarios: no such folder: {root}; set WARP_SP_SCENARIOS to the scenario collection "
                           f"or place it at ../shared/scenarios beside the checkout (split names: "
                           f"{', '.join(split_names())})")
        files = []
        for sp in splits:
            names = load_split(sp, usable_only=True)
            if args.limit:
                names = names[: args.limit]
            files += [str(root / n) for n in names]
    for f in files:
        split_of[scenario_id_of(f)] = sf.get(Path(f).name, "train")
    (out / "scenes").mkdir(parents=True, exist_ok=True)
    (out / "parts").mkdir(parents=True, exist_ok=True)
    (out / "problems").mkdir(parents=True, exist_ok=True)
    grid = grid_for(_stats_n(args.grid), cfg.box)
    if args.merge_only:
        if args.problems_from:
            from warp_sp.scenes.scene_cache import CacheError
            try:
                n = export_problems(args.problems_from, out, [p.stem for p in (out / "parts").glob("*.npz")])
            except (CacheError, KeyError) as e:
                raise CliError(f"--problems-from: {e}") from None
            print(f"problems: {n} written from {args.problems_from}")
        counts = merge(out, split_of)
        stats = statistics(out, grid)
        print(json.dumps({"counts": counts, "stats": stats}))
        return 0
    from warp_sp.sim.records import done_ids
    done = done_ids(jsonl)
    todo = [f for f in files if scenario_id_of(f) not in done]
    workers = args.workers if device == "cpu" or args.backend == "ray" else 1  # Ray: one actor per GPU share
    threads = thread_plan(args.threads, workers)
    man_path = out / "manifest.json"
    old = json.loads(man_path.read_text(encoding="utf-8")) if (args.resume and man_path.exists()) else {}
    manifest = {"what": "dense-FOP expert dataset", "status": "started", "started": now(), "labels": args.labels,
                "expert": args.expert, "expert_n": args.grid,
                "label_band": LABEL_BAND,
                "command": ["training.record"] + list(argv if argv is not None else sys.argv[1:]),
                "grid": asdict(grid), "grid_size": grid.size,
                "cost_weights": asdict(cfg.weights), "config": config_to_dict(cfg), "splits": args.splits,
                "n_files": len(files), "code_commit": git_commit(), "created": old.get("created", now()),
                "dt": 0.1, "bev": "rendered on the fly from scenes/<id>.npz (warp_sp.scenes.bev.BevScene)",
                "bev_config": BevConfig().to_dict(),
                # the CVAE's normalisation box: the union of the expert's boxes (the speed-adaptive box
                # widens the speed range up to PlannerOptions.speed_cap for fast scenes)
                "sampling_box": {"d_range": list(grid.d_range),
                                 "v_range": [grid.v_range[0], max(grid.v_range[1], PlannerOptions(box=cfg.box).speed_cap)],
                                 "t_range": list(grid.t_range)},
                "workers": workers, "threads": {**threads, "processes": workers},
                **run_metadata(device)}
    if old:
        manifest["earlier_runs"] = old.get("earlier_runs", []) + [{k: old.get(k) for k in (
            "started", "finished", "status", "commit", "code_commit", "warmup", "threads", "command")}]
    write_json(man_path, manifest)
    from warp_sp.app.cli import init_warp_quietly
    from warp_sp.core.evaluator import prepare_kernels  # compiled once, here, before any worker starts
    init_warp_quietly(args.verbose)
    prepare_kernels(device, announce=lambda s: print(s, file=sys.stderr, flush=True))
    t0 = time.perf_counter()
    n_cycles = 0
    warmups, skipped = [], []
    runner_cfg = config_from_args(args, device=device, workers=workers, maxtasksperchild=50)
    driver_writes = runner_cfg.backend == "ray"  # Ray workers hand their files to the driver
    jobs = [(f, None if driver_writes else str(out), args.max_cycles) for f in todo]
    spec = WorkerSpec(init=_init_worker, initargs=(args.grid, threads, device, cfg, args.verbose, args.labels,
                                                   args.expert),
                      job=_record_one,
                      scenario_index=0)
    runner = TaskRunner(spec, runner_cfg)
    try:
        with open(jsonl, "a") as fh, tqdm(total=len(jobs), desc="record", unit="scn") as bar, runner:
            for rec in runner.imap(jobs):
                if isinstance(rec, tuple):  # Ray: the driver writes the scenario's files
                    rec, files = rec
                    _store(out, rec["scenario_id"], *files)
                if "warmup" in rec:
                    warmups.append(rec.pop("warmup"))
                if rec.get("skipped"):
                    skipped.append({"file": rec.get("file"), "reason": rec["reason"]})
                    tqdm.write(f"skipped {rec.get('file')}: {rec['reason']}", file=sys.stderr)
                fh.write(json.dumps(rec) + "\n")
                fh.flush()
                n_cycles += rec.get("n_samples", 0) + rec.get("n_infeasible", 0)
                el = time.perf_counter() - t0
                bar.set_postfix(cycles_per_s=f"{n_cycles / max(el, 1e-9):.1f}")
                bar.update(1)
    except BaseException as e:
        manifest.update(status="failed", failed=now(), error=f"{type(e).__name__}: {e}"[:500], warmup=warmups,
                        skipped=skipped)
        write_json(man_path, manifest)
        raise
    for task, why in runner.lost:
        print(f"training.record: not done (its worker died {runner.config.max_task_retries + 1} times; --resume "
              f"retries it): {Path(task[0]).name}: {why}", file=sys.stderr)
    elapsed = time.perf_counter() - t0
    counts = merge(out, split_of)
    stats = statistics(out, grid)
    manifest.update(status="finished", finished=now(), counts=counts, wall_s_this_run=elapsed,
                    cycles_this_run=n_cycles, cycles_per_s_this_run=n_cycles / max(elapsed, 1e-9),
                    warmup=warmups, skipped=skipped, runner=runner.stats.as_dict(),
                    lost=[{"file": t[0], "reason": why} for t, why in runner.lost])
    write_json(man_path, manifest)
    size = sum(p.stat().st_size for p in out.rglob("*.npz") if "parts" not in p.parts)
    print(json.dumps({"counts": counts, "cycles_per_s": manifest["cycles_per_s_this_run"],
                      "dataset_MiB": size / 2 ** 20, "infeasible_cycle_rate": stats["infeasible_cycle_rate"]}))
    return 1 if runner.lost else 0


def _selected_ids(args, cache) -> tuple:
    """(scenario ids, files, split_of) of the --splits / --files selection; with a scene cache only the
    ids it holds (a chunk of the collection), without touching the scenario files."""
    from warp_sp.scenes.scenario import scenario_id_of
    from warp_sp.scenes.splits import SHARED_SCENARIOS, load_split, split_of_files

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


def hashed_order(files: list) -> list:
    """The files ordered by the SHA-1 of their scenario id: fixed for a given selection, independent
    of which files are already done, and spread over the collection's countries and sources."""
    import hashlib

    from warp_sp.scenes.scenario import scenario_id_of
    return sorted(files, key=lambda f: hashlib.sha1(scenario_id_of(f).encode()).hexdigest())


def record_lockstep(args) -> int:
    """``--lockstep P`` / ``--scene-cache DIR``: the expert recording with ``warp_sp.sim.lockstep`` (P
    scenarios per evaluator call, on --device), from built or cached scenes.  Writes the same
    folder as the per-scenario recorder (parts/, scenes/, record.jsonl, samples.npz, manifest.json);
    per-sample ``eval_s`` is NaN (a batched cycle has no per-problem time), the manifest's
    ``lockstep`` entry holds the batch times per cycle and the throughput.  On the cached path
    neither CommonRoad nor shapely is imported."""
    from tqdm import tqdm  # noqa: F401  (the lockstep's progress bar)

    from warp_sp.sim.records import _repair_tail, done_ids
    from warp_sp.core.evaluator import BatchEvaluator
    from warp_sp.sim.lockstep import Lockstep, open_scene_cache, scene_items
    from warp_sp.scenes.bev import BevConfig
    from warp_sp.core.config import load_config
    from warp_sp.core.params import SamplingGrid
    from warp_sp.planners.registry import PlannerOptions, make_planner
    from warp_sp.scenes.scene_cache import CacheError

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
    (out / "problems").mkdir(parents=True, exist_ok=True)
    ids, files, split_of = _selected_ids(args, cache)
    jsonl = out / "record.jsonl"
    if getattr(args, "no_resume", False) and jsonl.exists():
        jsonl.unlink()
    _repair_tail(jsonl)
    done = done_ids(jsonl)
    todo = [f for f, sid in zip(files, ids) if sid not in done]
    if getattr(args, "order", "name") == "hashed":
        todo = hashed_order(todo)
    items = scene_items(todo, cache)
    cfg = load_config(getattr(args, "config", None), cost=getattr(args, "cost", "ours"))
    options = PlannerOptions(box=cfg.box, keep_top=args.labels)  # the expert: safety layer, adaptive box, as the sweeps
    grid = SamplingGrid.for_n(_stats_n(args.grid), box=cfg.box)
    threads = getattr(args, "threads", None) or min(2, os.cpu_count() or 1)
    ev = BatchEvaluator(cfg.evaluator, device=device, cpu_threads=threads)
    planner = make_planner(getattr(args, "expert_kind", "fop"), args.grid, ev, options)
    manifest = {"what": "dense-FOP expert dataset", "grid": asdict(grid), "grid_size": grid.size, "labels": args.labels,
                "expert": getattr(args, "expert", "fop"), "expert_n": args.grid,
                "label_band": LABEL_BAND,
                "bev_config": BevConfig().to_dict(),
                "sampling_box": {"d_range": list(grid.d_range), "v_range": [grid.v_range[0], max(grid.v_range[1],
                                                                                                 options.speed_cap)],
                                 "t_range": list(grid.t_range)},
                "cost_weights": asdict(cfg.weights), "splits": args.splits, "n_files": len(files),
                "code_commit": git_commit(), "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "dt": 0.1, "bev": "rendered on the fly from scenes/<id>.npz (warp_sp.scenes.bev.BevScene)",
                "mode": "lockstep", "device": device, "threads": threads, "order": getattr(args, "order", "name"),
                "scene_cache": None if cache is None else {"folder": str(cache.folder), "entries": len(cache),
                                                           "code_key": cache.index.get("code_key"),
                                                           "precision": cache.index.get("precision")}}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2), encoding="utf-8")
    if items:  # warm-up: kernels compiled and buffers allocated before the timed run
        Lockstep(planner, 1, max_cycles=2, progress=False).run(items[:1], lambda r, s: None)
    rows: dict = {}

    def on_cycle(sid, ctx, res):  # eval_s: no per-problem time in lockstep mode
        rows.setdefault(sid, []).append(sample_row(ctx, res, np.nan))

    n_cycles = [0]
    fh = open(jsonl, "a")

    def on_record(rec, scene):
        sid = rec["scenario_id"]
        if rec.get("skipped"):
            fh.write(json.dumps(rec) + "\n")
            fh.flush()
            return
        r = rows.pop(sid, [])
        if scene.has_bev:  # chunks packed with --drop-bev: scenes/ from export-bev
            scene.bev_scene.save(out / "scenes" / f"{sid}.npz")
        np.savez_compressed(out / "problems" / f"{sid}.npz", **problem_of(scene, sid))
        n = len(r)
        part = part_arrays(r)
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
        start_s = None if args.start_minutes is None else 60.0 * args.start_minutes
        stats = Lockstep(planner, P, max_cycles=args.max_cycles, desc="record").run(items, on_record, on_cycle,
                                                                                    start_until_s=start_s)
    finally:
        fh.close()
    elapsed = time.perf_counter() - t0
    counts = merge(out, split_of)
    st = statistics(out, grid)
    manifest.update(counts=counts, wall_s_this_run=elapsed, cycles_this_run=n_cycles[0],
                    cycles_per_s_this_run=n_cycles[0] / max(elapsed, 1e-9), workers=1, lockstep=stats)
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2), encoding="utf-8")
    size = sum(p.stat().st_size for p in out.rglob("*.npz") if "parts" not in p.parts)
    print(json.dumps({"counts": counts, "cycles_per_s": manifest["cycles_per_s_this_run"],
                      "batch_ms": stats["batch_ms"], "dataset_MiB": size / 2 ** 20,
                      "infeasible_cycle_rate": st["infeasible_cycle_rate"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
