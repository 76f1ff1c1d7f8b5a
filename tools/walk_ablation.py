"""Where the time of the walk shape's candidate kernel goes: candidate_walk's loop with parts left
out, each variant replayed alone on the buffers of a real 256 x 19040 pass (the benchmark road of
``eval.bench``), next to the kernel itself.  Timing only: the variants' results are not used.

    python tools/walk_ablation.py --p 256 --block-dims 64,256 --out $OUT/walk_ablation.json

Variants (``mode`` bits of ``walk_parts``, a copy of ``kernels.frenet.candidate_walk``'s loop):
  1  the obstacle scan (distances, disc tests)     2  the disc tests alone
  4  point_flags and road_flags                    8  the lateral-row loads (lat = row 0)
 16  skip the valid check of shortlisted obstacles (the shortlist only lists valid ones)
Each run sets the bits it keeps; "all" (15) is the committed kernel's work.  CUDA only.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path.cwd()))

import warp as wp  # noqa: E402

from kernels.frenet import (COLLISION, INVALID, NO_OBSTACLE, EgoDiscs, Layout, Limits, Obstacles, Outputs,  # noqa: E402
                            Starts, Tables, Weights, add_step_terms, candidate_of, candidate_points,
                            cartesian_motion, cartesian_pose, ego_hits_obstacle, frenet_slope, lat_row_of,
                            lon_row_of, note_cost, point_flags, road_flags, write_terms)

wp.set_module_options({"enable_backward": False})


@wp.kernel
def walk_parts(lay: Layout, st: Starts, obs: Obstacles, ego: EgoDiscs, lim: Limits, w: Weights, tab: Tables,
               out: Outputs, mode: int):
    tid = candidate_of(lay, wp.tid())
    p = tid // lay.n
    lr = lat_row_of(lay, tid)
    if (mode & 8) == 0:
        lr = p * lay.n_lat
    orow = lon_row_of(lay, tid)
    n = candidate_points(lay, tid, lim)
    flag = int(0)
    if n == 0:
        flag = INVALID
    vt = st.state[p, 6]
    tstart = int(st.state[p, 7])
    m_obs = obs.count[p]
    cap = tab.near_cap
    acc = wp.vec4(0.0, 0.0, 0.0, 0.0)
    prox = float(0.0)
    for k in range(n):
        la = tab.lat[k, lr]
        a = tab.lon_a[k, orow]
        b = tab.lon_b[k, orow]
        c = tab.lon_c[k, orow]
        sl = frenet_slope(la, a, c[1], lim.min_sd)
        mo = cartesian_motion(la, a, c, sl)
        pose = cartesian_pose(la, b, mo)
        flag = flag | tab.lon_kflag[k, orow]
        if (mode & 4) != 0:
            flag = flag | point_flags(sl, mo, lim) | road_flags(la[0], mo, c[1], tab.lon_d[k, orow], ego, lim)
        step = tstart + k
        cnt = int(-1)
        if tab.shortlist != 0:
            cnt = tab.near_n[k, orow]
        x = float(0.0)
        if (mode & 1) != 0 and step < obs.steps and cnt != 0:
            row = p * obs.steps + step
            best = float(NO_OBSTACLE)
            n_loop = cnt
            if cnt < 0:
                n_loop = m_obs
            for jj in range(n_loop):
                j = jj
                if cnt > 0:
                    j = tab.near[k, orow * cap + jj]
                ok = True
                if cnt < 0 or (mode & 16) == 0:
                    ok = obs.valid[row, j] != 0
                if ok:
                    op = obs.pose[row, j]
                    ex = op[0] - pose[0]
                    ey = op[1] - pose[1]
                    d2 = ex * ex + ey * ey
                    best = wp.min(best, d2)
                    if (mode & 2) != 0 and (flag & COLLISION) == 0:
                        flag = flag | ego_hits_obstacle(pose, op, obs.geom[p, j], d2, ego)
            if best < NO_OBSTACLE:
                x = wp.exp(-w.w_dist * wp.sqrt(best))
        acc = add_step_terms(acc, la, a, vt)
        prox = prox + x
    cost = write_terms(out, tid, n, lay.cand[tid, 2], flag, w, lim.dt, acc[0], acc[1], acc[2], prox, acc[3],
                       vt - lay.cand[tid, 1])
    note_cost(out, p, tid, cost)


MODES = {"all": 15, "all, no valid check": 31, "no disc tests": 13, "no obstacle scan": 12,
         "no point/road flags": 11, "no lateral loads": 7, "tables only": 0}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--p", type=int, default=256)
    ap.add_argument("--block-dims", default="64,256")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--out", default="")
    ap.add_argument("--device", default="cuda:0", help="cpu: a dry run with tiny sizes")
    a = ap.parse_args(argv)
    import torch

    from eval.bench import batch_problems, make_scene
    from tools.gpu_profile import _graph_of, _median_ms
    from warp_sp.core.evaluator import BatchEvaluator, init_warp
    from warp_sp.core.params import EvalConfig, SamplingGrid
    from warp_sp.planners.sampling import GridSampler

    init_warp()
    import kernels.frenet as KF
    if hasattr(KF, "set_launch_bounds") and "candidate_walk" in getattr(KF, "LAUNCH_BOUNDS", {}):
        KF.set_launch_bounds(walk_parts, *KF.LAUNCH_BOUNDS["candidate_walk"])  # compiled as the kernel it copies
    dev = wp.get_device(a.device)
    sync = lambda: wp.synchronize_device(dev)  # noqa: E731
    gs = GridSampler(SamplingGrid.for_n(19040 if dev.is_cuda else 125))
    ev = BatchEvaluator(EvalConfig(), device=a.device, shape="walk")
    ev.set_problems(batch_problems(make_scene(20), a.p))
    cand = torch.from_numpy(np.tile(gs.candidates[None], (a.p, 1, 1))).to("cuda:0" if dev.is_cuda else "cpu")
    ev.evaluate(cand, factors=gs.factors)
    ev.best_plan()
    B = ev._main
    n_total = a.p * gs.factors.n
    args = [B.lay, ev._starts, ev._obs, ev._ego, ev._lim, ev._w, B.tab, B.out]
    rows = []
    for bd in [int(x) for x in a.block_dims.split(",") if x]:
        for name, mode in MODES.items():
            launch = lambda m=mode, b=bd: wp.launch(walk_parts, dim=n_total, inputs=args + [m], device=dev,  # noqa: E731
                                                     block_dim=b)
            if mode == 15 and bd == 256:  # the copy against the committed kernel, results included
                launch()
                got = np.array(B.out.cost.numpy()[:n_total])
                ev.evaluate(cand, factors=gs.factors)
                assert np.array_equal(got, B.out.cost.numpy()[:n_total]), "walk_parts(15) != candidate_walk"
            launch()
            sync()
            g = _graph_of(dev, launch, 2)
            r = _median_ms(g, sync, a.repeats, warmup=2)
            rows.append({"variant": name, "mode": mode, "block_dim": bd, "ms": r["median_ms"] / 2})
            print(f"block {bd:4d}  {name:22s} {r['median_ms'] / 2:8.3f} ms", flush=True)
    res = {"device": dev.name, "warp": wp.config.version, "python": platform.python_version(), "p": a.p,
           "n": gs.factors.n, "rows": rows}
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=1), encoding="utf-8")


if __name__ == "__main__":
    main()
