"""Per-stage cycle time of the Sparse Planner (BEV rendering, CVAE inference, evaluation,
selection) on CPU or CUDA, from an exported planning scene (no commonroad needed to run).

    python -m eval.sp_timing --export data/scenarios/X.xml.gz build/sp_timing/X.npz   # CPU, once
    python -m eval.sp_timing --problem build/sp_timing/X.npz --device cuda --n 1,8,16,64,125

The cycles re-plan from the scenario's initial state at successive start steps (t0 = 0, 1, …),
so every cycle sees a different obstacle configuration; it is a timing harness, not a closed loop.
``--exec eager,graph`` (default on CUDA: both, in the same run) times the planner on an eager
evaluator and on ``BatchEvaluator(graph=True)`` (the evaluation cycle captured as a CUDA graph).
Warm-up cycles (``--warmup``) are not timed; torch and evaluator threads are set explicitly.
Writes JSON (device, versions, commit, threads) with median / p95 per stage.

``cvae_sample`` rows time the CVAE sampler alone (``CVAESampler.sample_bev``: the BEV already on
the host, upload, noise, encode + prior + decode, and the wait for the samples), per N and exec
path, called back to back: the quantity of issue 13's "CVAE sample, n = 64" target.  The ``cvae``
stage of a cycle times the same call between the BEV rendering and the evaluation; it has come
out 0.13 ms longer on an H100 (host caches and the launch queue after the other stages, we
think; not measured), so both are reported.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def export(scenario_file: str, out: str) -> None:
    from warp_sp.scenes.scenario import build_scene
    from warp_sp.planners.sparse import bev_scene_of
    scene = build_scene(scenario_file)
    bs = bev_scene_of(scene)
    p, o = scene.path, scene.obstacles
    arrays = {f"path_{k}": getattr(p, k) for k in ("s", "x", "y", "theta", "kappa", "dkappa")}
    arrays.update(path_ds=np.array(p.ds), obs_center=o.center, obs_heading=o.heading, obs_valid=o.valid,
                  obs_length=o.length, obs_width=o.width, ego=scene.initial_state.as_array(),
                  pose=np.array(scene.initial_pose[:3]), v_target=np.array(scene.v_target),
                  t_start=np.array(scene.t_start), n_steps=np.array(scene.n_steps),
                  scenario_id=np.array(scene.scenario_id))
    arrays.update(bs.to_arrays(prefix="bev_"))
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **arrays)
    print(f"wrote {out}")


def load_problem(path: str):
    from warp_sp.scenes.bev import BevScene
    from warp_sp.core.containers import EgoState, ObstaclePrediction, PlanningProblem, ReferencePath
    d = dict(np.load(path, allow_pickle=False))
    rp = ReferencePath(*(d[f"path_{k}"] for k in ("s", "x", "y", "theta", "kappa", "dkappa")), ds=float(d["path_ds"]))
    obs = ObstaclePrediction(d["obs_center"], d["obs_heading"], d["obs_valid"], d["obs_length"], d["obs_width"])
    ego = EgoState.from_array(d["ego"])
    bs = BevScene.from_arrays(d, prefix="bev_")
    return rp, obs, ego, float(d["v_target"]), int(d["t_start"]), int(d["n_steps"]), d["pose"], bs, str(d["scenario_id"])


def cvae_sample_rows(model, args, execs, temperature, rp, obs, ego, vt, t_start, pose, bs) -> list:
    """The sampler alone: one BEV rendered once, then ``--warmup`` untimed and ``--cycles`` timed
    ``sample_bev`` calls per (N, exec); median / p95 in ms."""
    import torch

    from warp_sp.core.containers import PlanningProblem
    from warp_sp.planners.base import PlanContext
    from warp_sp.planners.sparse import CVAESampler

    rows = []
    for n, ex in [(int(v), ex) for v in args.n.split(",") for ex in execs]:
        smp = CVAESampler(model, n, graph=(ex == "graph"), temperature=temperature)
        ctx = PlanContext(PlanningProblem(rp, obs, ego, vt, t_start), t_start, ego_poses=np.asarray([pose]), scene=bs)
        smp.render(ctx)
        ego_row = ctx.problem.ego.as_array()
        t = []
        for c in range(args.cycles + args.warmup):
            t0 = time.perf_counter()
            smp.sample_bev(ego_row, vt)
            t.append((time.perf_counter() - t0) * 1e3)
        a = np.asarray(t[args.warmup:])
        row = {"N": n, "exec": ex, "amp": str(smp.amp), "median_ms": float(np.median(a)),
               "p95_ms": float(np.percentile(a, 95))}
        rows.append(row)
        print(f"CVAE sample N={n:5d} {ex:<5} (amp {row['amp']}): {row['median_ms']:.3f} ms (p95 {row['p95_ms']:.3f})")
        del smp
        if torch.cuda.is_available():
            torch.cuda.synchronize()
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--export", nargs=2, metavar=("SCENARIO", "OUT_NPZ"))
    ap.add_argument("--problem")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--n", default="1,8,16,64,125")
    ap.add_argument("--cycles", type=int, default=60)
    ap.add_argument("--warmup", type=int, default=5, help="untimed cycles per row (>= 1)")
    ap.add_argument("--exec", default=None, help="eager,graph (default: eager on the CPU, both on CUDA)")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads and evaluator CPU threads")
    ap.add_argument("--no-warm-start", action="store_true",
                    help="the paper's SP: no previous-plan candidate (default: the registry's planner, with it)")
    ap.add_argument("--width-mult", type=float, default=None,
                    help="time an untrained model of the checkpoint's config at this ResNet18 width instead "
                         "(latency only: the samples, and so the fallback rate, are not the trained model's)")
    ap.add_argument("--temperature", type=float, default=None,
                    help="prior sampling temperature (default: the registry's, warp_sp.planners.registry.SP_TEMPERATURE)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.export:
        export(*args.export)
        return 0
    if not args.problem:
        ap.error("--problem (or --export) is required")
    import platform

    import torch
    import warp as wp

    from warp_sp.core.containers import PlanningProblem
    from warp_sp.app.provenance import git_commit
    from warp_sp.planners.cvae import load_checkpoint
    from warp_sp.core.evaluator import BatchEvaluator
    from warp_sp.core.params import EvalConfig
    from warp_sp.planners.base import PlanContext
    from warp_sp.planners.registry import PlannerOptions
    from warp_sp.planners.sparse import DEFAULT_CHECKPOINT, make_sparse_planner

    if args.warmup < 1 or args.threads < 1:
        ap.error("--warmup and --threads must be >= 1")
    torch.set_num_threads(args.threads)
    try:
        rp, obs, ego, vt, t_start, n_steps, pose, bs, sid = load_problem(args.problem)
    except (OSError, KeyError, ValueError) as e:
        ap.error(f"--problem {args.problem}: not an exported planning scene ({type(e).__name__}: {e}); write one "
                 f"with --export SCENARIO.xml.gz OUT.npz")
    dev = args.device
    execs = (args.exec or ("eager,graph" if dev.startswith("cuda") else "eager")).split(",")
    if not set(execs) <= {"eager", "graph"}:
        ap.error(f"--exec: unknown {sorted(set(execs) - {'eager', 'graph'})}")
    opts = PlannerOptions()
    warm = opts.warm_start and not args.no_warm_start
    temperature = opts.sp_temperature if args.temperature is None else args.temperature
    model, cfg, _ = load_checkpoint(args.checkpoint or DEFAULT_CHECKPOINT, device=dev)
    trained = args.width_mult is None
    if not trained:
        from dataclasses import replace as _replace

        from warp_sp.planners.cvae import CVAE
        torch.manual_seed(0)
        cfg = _replace(cfg, width_mult=float(args.width_mult))
        model = CVAE(cfg).to(dev).eval()
    evs = {ex: BatchEvaluator(EvalConfig(), device=dev, cpu_threads=args.threads, graph=(ex == "graph"))
           for ex in execs}
    rows = []
    for n, ex in [(int(v), ex) for v in args.n.split(",") for ex in execs]:
        planner = make_sparse_planner(n, evs[ex], PlannerOptions(warm_start=warm, sp_temperature=temperature), model=model)
        stages: dict = {}
        totals = []
        prev = None
        for c in range(args.cycles + args.warmup):
            t0 = min(t_start + c, max(obs.n_steps - 1, 0))
            prob = PlanningProblem(rp, obs, ego, vt, t0)
            ctx = PlanContext(prob, t0, ego_poses=np.asarray([pose]), scene=bs, previous_end=prev)
            if dev.startswith("cuda"):
                torch.cuda.synchronize()
            t = time.perf_counter()
            res = planner.plan(ctx)
            if dev.startswith("cuda"):
                wp.synchronize_device(dev)
            el = time.perf_counter() - t
            prev = res.end_state if res.success else None
            if c < args.warmup:
                continue  # warm-up
            totals.append(el * 1e3)
            for k, v in res.timings.items():
                stages.setdefault(k, []).append(v * 1e3)
        row = {"N": n, "exec": ex, "cycle_ms_median": float(np.median(totals)), "cycle_ms_p95": float(np.percentile(totals, 95)),
               "stages_ms_median": {k: float(np.median(v)) for k, v in stages.items()},
               "stages_ms_p95": {k: float(np.percentile(v, 95)) for k, v in stages.items()}}
        rows.append(row)
        st = row["stages_ms_median"]
        print(f"SP N={n:5d} {ex:<5} cycle {row['cycle_ms_median']:.2f} ms (p95 {row['cycle_ms_p95']:.2f}): "
              + ", ".join(f"{k} {v:.3f}" for k, v in st.items()))
    samples = cvae_sample_rows(model, args, execs, temperature, rp, obs, ego, vt, t_start, pose, bs)
    name = torch.cuda.get_device_name(0) if dev.startswith("cuda") else platform.processor() or platform.machine()
    vers = {"python": platform.python_version(), "torch": torch.__version__, "warp": wp.config.version,
            "numpy": np.__version__}
    out = {"device": dev, "device_name": name, "versions": vers, "commit": git_commit(),
           "threads": args.threads, "warmup": args.warmup, "cycles": args.cycles, "warm_start": warm,
           "temperature": temperature,
           "scenario": sid, "cvae_width_mult": cfg.width_mult, "trained_model": trained, "rows": rows,
           "cvae_sample": samples,
           "date": time.strftime("%Y-%m-%dT%H:%M:%S")}
    from warp_sp.core.paths import RUNS
    path = Path(args.out) if args.out else RUNS / "sp_timing" / f"sp_timing_{dev.replace(':', '')}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2), encoding="utf-8")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
