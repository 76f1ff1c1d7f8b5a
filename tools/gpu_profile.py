"""Where the time of one GPU evaluation goes: the whole call, the captured graph alone, and each
kernel / copy of the pass replayed on its own.

    python tools/gpu_profile.py --n 1,1000,19040 --random-n 64 --obstacles 20 --out $OUT/profile.json

For the evaluation of one problem (the benchmark road of ``eval.bench``, grid candidates with
their factors, or random ones for N = 64) it reports, as medians over ``--repeats`` after a
warm-up (nothing timed includes a compile or a first allocation):

* ``call``: ``evaluate`` + ``best_plan`` of the captured evaluator (Python included), as
  ``eval.bench``'s cycle rows measure it;
* ``replay``: one ``wp.capture_launch`` of the captured pass + ``wp.synchronize_device``;
* ``replay_pipelined``: 50 replays back to back, one synchronisation, per replay (the GPU's own
  time per pass, with the host's launch overhead hidden);
* ``nodes``: each recorded kernel launch of the pass (and the host <-> device copies), captured
  50 times in a graph of its own, per launch;
* ``in_pass``: each node in its pass (``prefix_times``): the pass's first k nodes captured
  together, minus the first k - 1.  Differences of two medians, so a node of a few µs can come
  out negative by the spread of the replays; a memset other than the shortlists' (the rows
  shape's ``lat_dmax``) is not among the nodes.

``--launch-bounds "kernel=threads,blocks;..."`` recompiles kernels with other CUDA launch bounds
(``kernels.frenet.set_launch_bounds``; threads 0: none); the JSON's ``launch_bounds`` gives the
bounds in effect.

Only the evaluator's recorded launches (``_Buffers.launches``) are used, so the script runs
against any version of the evaluator that records them.  CUDA only.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path.cwd()))


def _median_ms(fn, sync, repeats, warmup=5):
    for _ in range(warmup):
        fn()
        sync()
    t = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        t.append(time.perf_counter() - t0)
    a = np.asarray(t) * 1e3
    return {"median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)), "repeats": repeats}


def _shapes(cls) -> tuple:
    """The launch shapes the evaluator of this tree knows (older trees: rows and steps)."""
    import warp_sp.core.evaluator as E

    return tuple(getattr(E, "SHAPES", ("auto", "rows", "steps")))


def _graph_of(dev, body, reps):
    """A replay of ``reps`` calls of body(): a captured graph on CUDA, the calls on the CPU."""
    import warp as wp

    if dev.is_cpu:
        return lambda: [body() for _ in range(reps)]
    with wp.ScopedCapture(device=dev, force_module_load=False) as cap:
        for _ in range(reps):
            body()
    graph = cap.graph
    return lambda: wp.capture_launch(graph)


def node_times(ev, reps: int, repeats: int, warmup: int) -> dict:
    """{name|slot|dim: ms} of each recorded launch of ev's last pass, captured ``reps`` times in a
    graph of its own (on the buffers the pass left: an atomic min finds its minimum already there
    and does not run, so a replay can be faster than the node in its pass)."""
    dev = ev.device
    import warp as wp

    sync = lambda: wp.synchronize_device(dev)  # noqa: E731
    out = {}
    for key, hit in list(ev._main.launches._cmds.items()):
        g = _graph_of(dev, hit[0].launch, reps)
        out[f"{key[0]}|{key[1]}|dim{hit[2]}"] = _median_ms(g, sync, repeats, warmup=warmup)["median_ms"] / reps
    return out


def prefix_times(ev, reps: int, repeats: int) -> dict:
    """{node: ms} of each step of ev's last pass in its context: the pass's first k steps (the
    start-state copy, the shortlist maximum's memset where the pass has one, then the recorded
    launches in issue order) captured ``reps`` times in one graph, per replay, minus the same for
    k - 1.  Unlike ``node_times`` a node here runs after the ones before it, on what they just
    wrote (the atomic min after the argmin's reset included), with the gaps between nodes."""
    import warp as wp

    dev = ev.device
    sync = lambda: wp.synchronize_device(dev)  # noqa: E731
    B = ev._main
    st = ev._starts.state
    host = ev._static.get("state_host", st.shape, float, pinned=True)
    steps = [("copy|state_h2d", lambda: wp.copy(st, host, count=8))]
    if getattr(B.tab, "shortlist", 0):
        steps.append(("memset|lat_dk", lambda: B.tab.lat_dk.zero_()))
    steps += [(f"{key[0]}|{key[1]}|dim{hit[2]}", hit[0].launch) for key, hit in B.launches._cmds.items()]
    out, before = {}, 0.0
    for k in range(1, len(steps) + 1):
        body = [fn for _, fn in steps[:k]]
        g = _graph_of(dev, lambda b=body: [fn() for fn in b], reps)
        t = _median_ms(g, sync, repeats, warmup=2)["median_ms"] / reps
        out[steps[k - 1][0]] = t - before
        before = t
    return out


def apply_launch_bounds(spec: str) -> dict:
    """--launch-bounds "kernel=threads,blocks;...": kernels.frenet.set_launch_bounds for each,
    before the module's first launch (this tree must have it)."""
    import kernels.frenet as KF

    done = {}
    for item in filter(None, (x.strip() for x in spec.split(";"))):
        name, _, b = item.partition("=")
        t, m = (int(x) for x in b.split(","))
        KF.set_launch_bounds(getattr(KF, name), t, m)
        done[name] = [t, m]
    return done


def profile_case(ev, cand, factors, repeats, reps=50):
    import warp as wp

    dev = ev.device
    sync = lambda: wp.synchronize_device(dev)  # noqa: E731

    def call():
        ev.evaluate(cand, factors=factors)
        return ev.best_plan()

    row = {"call": _median_ms(call, sync, repeats)}
    graphs = dict(ev._graphs)
    replay = next(iter(graphs.values())) if len(graphs) == 1 else None
    if replay is not None:
        row["replay"] = _median_ms(replay, sync, repeats)

        def piped():
            for _ in range(reps):
                replay()
        r = _median_ms(piped, sync, max(5, repeats // 10), warmup=2)
        row["replay_pipelined"] = {k: (v / reps if k.endswith("_ms") else v) for k, v in r.items()}
    B = ev._main
    nodes = node_times(ev, reps, max(5, repeats // 10), warmup=2)
    # the copies of a pass: start states up, the chosen plan down
    st = ev._starts.state
    host = ev._static.get("state_host", st.shape, float, pinned=True)
    g = _graph_of(dev, lambda: wp.copy(st, host, count=8), reps)
    nodes["copy|state_h2d"] = _median_ms(g, sync, 10, warmup=2)["median_ms"] / reps
    if dev.is_cpu:
        pre = prefix_times(ev, reps, max(5, repeats // 10))
        return row | {"nodes_ms": nodes, "nodes_sum_ms": float(sum(nodes.values())), "in_pass_ms": pre,
                      "in_pass_sum_ms": float(sum(pre.values()))}
    if getattr(ev, "_mapped_best", lambda: False)():  # written into host memory by best_trajectory
        pass
    elif hasattr(ev, "_read_best"):  # one copy of the summary and the plan
        g = _graph_of(dev, lambda: ev._read_best(B, 1), reps)
        nodes["copy|best_d2h"] = _median_ms(g, sync, 10, warmup=2)["median_ms"] / reps
    else:
        info_h, traj_h = ev._host_best(B, 1)[:2]
        g = _graph_of(dev, lambda: wp.copy(info_h, B.out.best_info, count=info_h.shape[1]), reps)
        nodes["copy|info_d2h"] = _median_ms(g, sync, 10, warmup=2)["median_ms"] / reps
        g = _graph_of(dev, lambda: wp.copy(traj_h, B.out.best_traj, count=traj_h.shape[1] * traj_h.shape[2]), reps)
        nodes["copy|traj_d2h"] = _median_ms(g, sync, 10, warmup=2)["median_ms"] / reps
    row["nodes_ms"] = nodes
    row["nodes_sum_ms"] = float(sum(nodes.values()))
    pre = prefix_times(ev, reps, max(5, repeats // 10))
    row["in_pass_ms"] = pre
    row["in_pass_sum_ms"] = float(sum(pre.values()))
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", default="1,1000,19040", help="grid sizes (with their factors)")
    ap.add_argument("--random-n", default="64", help="random (unfactorised) candidate counts, torch input")
    ap.add_argument("--obstacles", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--batch-p", type=int, default=0, help="also time P problems x the N = 19040 grid, both shapes")
    ap.add_argument("--label", default="")
    ap.add_argument("--out", default="")
    ap.add_argument("--device", default="cuda:0", help="cuda:0 (cpu: a dry run of the script, no graphs)")
    ap.add_argument("--walk-block-dims", default="",
                    help="also time the walk batch with these threads per block (<= 256: its launch bounds)")
    ap.add_argument("--order", default="", help="BatchEvaluator thread order (auto, natural, lon); default: its own")
    ap.add_argument("--launch-bounds", default="",
                    help='CUDA launch bounds, "kernel=threads,blocks;..." (kernels.frenet.set_launch_bounds)')
    a = ap.parse_args(argv)
    import warp as wp
    bounds = apply_launch_bounds(a.launch_bounds) if a.launch_bounds else {}
    from eval.bench import make_scene, random_candidates
    from warp_sp.core.params import is_grid_size
    from warp_sp.core.evaluator import BatchEvaluator, init_warp
    from warp_sp.core.params import EvalConfig, SamplingGrid
    from warp_sp.planners.sampling import GridSampler

    init_warp()
    dev = a.device
    okw = {"order": a.order} if a.order else {}  # older trees have no ``order``: leave it out there
    sc = make_scene(a.obstacles)
    rows = []
    cases = [(int(x), True) for x in a.n.split(",") if x] + [(int(x), False) for x in a.random_n.split(",") if x]
    shapes = _shapes(BatchEvaluator)
    variants = [("auto", None, "auto")]
    if hasattr(BatchEvaluator, "steps_shortlist_min"):  # the steps shape with and without shortlists
        variants += [("short", 0, "auto"), ("full", 10 ** 9, "auto")]
    if "walk" in shapes:
        variants += [("walk", None, "walk")]
    if hasattr(BatchEvaluator, "best_readback"):  # the chosen plan copied back instead of written to host memory
        variants += [("copy", None, "auto")]
    cases = [(n, grid, v) for n, grid in cases for v in (variants if grid else variants[:1])]
    for n, grid, (variant, smin, shape) in cases:
        skw = {"shape": shape} if shape != "auto" else {}
        ev = BatchEvaluator(EvalConfig(), device=dev, graph=wp.get_device(dev).is_cuda, **okw, **skw)
        if smin is not None:
            ev.steps_shortlist_min = smin
        if variant == "copy":
            ev.best_readback = "copy"
        ev.set_problem(sc.problem)
        if grid and is_grid_size(n):
            gs = GridSampler(SamplingGrid.for_n(n))
            cand, factors, mode = gs.candidates, gs.factors, "grid"
        else:
            import torch
            cand = torch.from_numpy(random_candidates(n, sc, 7)).to(dev.replace(":0", "") if "cpu" in dev else dev)
            factors, mode = None, "random"
        ev.evaluate(cand, factors=factors)
        ev.best_plan()
        r = profile_case(ev, cand, factors, a.repeats)
        r.update({"n": n, "mode": mode, "variant": variant, "obstacles": a.obstacles,
                  "best": int(ev.best_plan().index[0])})
        rows.append(r)
        print(f"N={n:6d} {mode:6s} {variant:5s} call {r['call']['median_ms']:.4f} ms  replay {r.get('replay', {}).get('median_ms', float('nan')):.4f}"
              f"  pipelined {r.get('replay_pipelined', {}).get('median_ms', float('nan')):.4f}  nodes sum {r['nodes_sum_ms']:.4f}",
              flush=True)
        for k, v in r["nodes_ms"].items():
            print(f"    {v * 1e3:8.2f} us  {k}", flush=True)
        if "in_pass_ms" in r:
            print(f"  in the pass (prefix graphs), sum {r['in_pass_sum_ms'] * 1e3:.2f} us: "
                  + ", ".join(f"{k.split('|')[0]} {v * 1e3:.2f}" for k, v in r["in_pass_ms"].items()), flush=True)
    if a.batch_p:
        import torch
        from eval.bench import batch_problems
        gs = GridSampler(SamplingGrid.for_n(19040 if wp.get_device(dev).is_cuda else 125))
        tdev = "cpu" if "cpu" in dev else dev
        cand = torch.from_numpy(np.tile(gs.candidates[None], (a.batch_p, 1, 1))).to(tdev)
        import kernels.frenet as KF

        bdims = [int(x) for x in a.walk_block_dims.split(",") if x]
        wb = getattr(KF, "candidate_walk").options.get("launch_bounds") if hasattr(KF, "candidate_walk") else None
        if wb and any(b > wb[0] for b in bdims):
            raise SystemExit(f"--walk-block-dims: at most {wb[0]} threads per block (candidate_walk's launch bounds)")
        walk_bd = getattr(KF, "WALK_BLOCK_DIM", 256)
        for shape, smin, bdim in ([("rows", None, 0), ("steps", 0, 0), ("steps", 10 ** 9, 0), ("walk", 0, 0)]
                                  + [("walk", 0, b) for b in bdims]):
            if shape not in shapes:
                continue
            if bdim:
                KF.WALK_BLOCK_DIM = bdim
            ev = BatchEvaluator(EvalConfig(), device=dev, shape=shape, **okw)
            if smin is not None:
                if not hasattr(ev, "steps_shortlist_min"):
                    if smin == 0:
                        continue
                else:
                    ev.steps_shortlist_min = smin
            ev.set_problems(batch_problems(sc, a.batch_p))
            sync = lambda e=ev: wp.synchronize_device(e.device)  # noqa: E731
            r = _median_ms(lambda e=ev: (e.evaluate(cand, factors=gs.factors), e.best_plan()), sync,
                           max(5, a.repeats // 20), warmup=3)
            label = shape if (smin is None or shape == "walk") else f"{shape}/{'short' if smin == 0 else 'full'}"
            if bdim:
                label = f"{label}/block{bdim}"
            nodes = node_times(ev, 2, 5, warmup=1)  # each kernel of the batch pass alone
            pre = prefix_times(ev, 2, 5)  # and in the pass
            rows.append({"batch_p": a.batch_p, "n": gs.factors.n, "shape": label, "call": r, "nodes_ms": nodes,
                         "in_pass_ms": pre})
            print(f"P={a.batch_p} N={gs.factors.n} shape {label}: {r['median_ms']:.3f} ms (p95 {r['p95_ms']:.3f})",
                  flush=True)
            for k, v in nodes.items():
                print(f"    {v:9.3f} ms  {k}  (in the pass {pre.get(k, float('nan')):.3f})", flush=True)
            del ev
            KF.WALK_BLOCK_DIM = walk_bd
    try:  # the bounds in effect: this tree's defaults (kernels.frenet.LAUNCH_BOUNDS) with the overrides
        import kernels.frenet as KF
        effective = {n: list(b) for n, b in getattr(KF, "LAUNCH_BOUNDS", {}).items()} | bounds
    except Exception:  # noqa: BLE001 - older trees
        effective = bounds
    res = {"label": a.label, "order": a.order or "default", "launch_bounds": effective, "launch_bounds_args": bounds, "device": wp.get_device(dev).name, "warp": wp.config.version,
           "python": platform.python_version(), "rows": rows}
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(res, indent=1), encoding="utf-8")
    return res


if __name__ == "__main__":
    main()
