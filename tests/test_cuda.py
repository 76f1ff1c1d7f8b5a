"""CUDA checks of the evaluator: the float64 oracle on the GPU (both launch shapes), and the
captured graph (``BatchEvaluator(graph=True)``) against eager evaluation, bit for bit.

Skipped where there is no CUDA device (CI).  Runs under pytest, or without it on the GPU
machine: ``python -m tests.test_cuda`` (prints PASS / FAIL per check, exit code 1 on failure).
"""
import sys
import traceback
from dataclasses import replace

import numpy as np
import warp as wp

from warp_sp.core.containers import PlanningProblem
from warp_sp.core.evaluator import BatchEvaluator, factorize, init_warp
from warp_sp.core.params import EvalConfig, SamplingGrid
from warp_sp.core.reference import evaluate_reference

from .helpers import (argmin_pair, assert_matches, order_pair, random_candidates, random_problem, shortlist_passes,
                      with_random_corridor)

init_warp()
HAS_CUDA = wp.get_cuda_device_count() > 0
DEV = "cuda:0"

try:
    import pytest

    pytestmark = pytest.mark.skipif(not HAS_CUDA, reason="no CUDA device")
except ImportError:  # the GPU machine may have no pytest
    pytest = None


def _host(x):
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def test_oracle_on_cuda_every_shape():
    for shape in ("steps", "rows", "walk"):
        for seed in (0, 1, 2):
            rng = np.random.default_rng(seed)
            prob = random_problem(rng, t0=int(rng.integers(0, 20)))
            cand = random_candidates(rng, 64)
            ev = BatchEvaluator(EvalConfig(), device=DEV, shape=shape)
            ev.set_problem(prob)
            res = ev.evaluate(cand, traj=True, output="numpy")
            ref = evaluate_reference(prob, cand)
            assert_matches(res, ref)
            for i in range(0, 64, 9):
                k = ref["n_steps"][i]
                np.testing.assert_allclose(res.traj[i, :k], ref["traj"][i], rtol=1e-3, atol=2e-3)
            cprob = with_random_corridor(rng, prob)  # the road check (REJECT_OFF_ROAD)
            ev.set_problem(cprob)
            assert_matches(ev.evaluate(cand, output="numpy"), evaluate_reference(cprob, cand))
        grid = SamplingGrid.uniform(5).candidates()
        ev = BatchEvaluator(EvalConfig(), device=DEV, shape=shape)
        prob = random_problem(np.random.default_rng(5))
        ev.set_problem(prob)
        assert_matches(ev.evaluate(grid, factors=factorize(grid), output="numpy"), evaluate_reference(prob, grid))


def _cycles(rng, n=5):
    base = random_problem(rng, n_obs=8, steps=120)
    out = []
    for c in range(n):
        e = base.ego
        ego = type(e)(e.s + 1.3 * c, e.s_d + 0.2 * c, e.s_dd, e.d + 0.05 * c, e.d_d, e.d_dd)
        out.append(PlanningProblem(base.path, base.obstacles, ego, base.v_target, t0=3 * c))
    return out


def _same(a, b):
    for name in ("cost", "reasons", "terms", "n_steps"):
        np.testing.assert_array_equal(_host(getattr(a, name)), _host(getattr(b, name)), err_msg=name)
    assert np.array_equal(np.asarray(a.best), np.asarray(b.best))


def _same_plan(p, q):
    for name in ("index", "cost", "terms", "end_state", "n_steps", "n_feasible", "traj"):
        np.testing.assert_array_equal(getattr(p, name), getattr(q, name), err_msg=name)


def test_graph_equals_eager_grid_numpy_and_torch():
    import torch

    rng = np.random.default_rng(11)
    probs = _cycles(rng)
    eager = BatchEvaluator(EvalConfig(), device=DEV)
    graph = BatchEvaluator(EvalConfig(), device=DEV, graph=True)
    grid = SamplingGrid.for_n(1000).candidates()
    factors = factorize(grid)
    for prob in probs:  # the same grid object every cycle: the replay path without any upload
        for ev in (eager, graph):
            ev.set_problem(prob)
        re, rg = eager.evaluate(grid, factors=factors), graph.evaluate(grid, factors=factors)
        _same(re, rg)
        pe, pg = eager.best_plan(), graph.best_plan()
        _same_plan(pe, pg)
        ref = evaluate_reference(prob, grid[:: 97])
        np.testing.assert_array_equal(_host(re.reasons)[:: 97], ref["reasons"])
    assert len(graph._graphs) == 1 and len(graph._graph_fast) == 1
    for kind in ("numpy", "torch"):  # new random candidates every cycle
        for c, prob in enumerate(probs):
            cand = random_candidates(rng, 300)
            x = torch.from_numpy(cand).to(DEV) if kind == "torch" else cand
            for ev in (eager, graph):
                ev.set_problem(prob)
            re, rg = eager.evaluate(x), graph.evaluate(x)
            _same(re, rg)
            _same_plan(eager.best_plan(), graph.best_plan())
            if c == 0:
                ref = evaluate_reference(prob, cand)
                np.testing.assert_array_equal(_host(rg.reasons), ref["reasons"])


def test_graph_batch_of_problems():
    rng = np.random.default_rng(3)
    probs = [random_problem(rng, n_obs=4) for _ in range(6)]
    grid = SamplingGrid.uniform(6).candidates()
    cand = np.stack([grid] * len(probs))
    factors = factorize(grid)
    eager = BatchEvaluator(EvalConfig(), device=DEV)
    graph = BatchEvaluator(EvalConfig(), device=DEV, graph=True)
    for _ in range(3):
        for ev in (eager, graph):
            ev.set_problems(probs)
        _same(eager.evaluate(cand, factors=factors), graph.evaluate(cand, factors=factors))
        _same_plan(eager.best_plan(), graph.best_plan())


def test_graph_of_a_reused_torch_buffer_equals_eager():
    """A sampler's static CUDA output buffer, refilled in place every cycle and evaluated without
    validation (SP's cycle): the graph that copies it in and replays equals eager evaluation."""
    import torch

    rng = np.random.default_rng(13)
    probs = _cycles(rng)
    eager = BatchEvaluator(EvalConfig(), device=DEV)
    graph = BatchEvaluator(EvalConfig(), device=DEV, graph=True)
    buf = torch.empty((65, 3), dtype=torch.float32, device=DEV)
    for prob in probs:
        buf.copy_(torch.from_numpy(random_candidates(rng, 65)).to(DEV))
        for ev in (eager, graph):
            ev.set_problem(prob)
        re, rg = eager.evaluate(buf, validate=False), graph.evaluate(buf, validate=False)
        _same(re, rg)
        _same_plan(eager.best_plan(), graph.best_plan())
    assert any(k[0] == "torch" for k in graph._graph_fast)


def test_rows_and_steps_agree_on_cuda():
    rng = np.random.default_rng(8)
    prob = random_problem(rng, n_obs=10)
    grid = SamplingGrid.dense_expert().candidates()
    f = factorize(grid)
    out = {}
    for shape in ("rows", "steps"):
        ev = BatchEvaluator(EvalConfig(), device=DEV, shape=shape)
        ev.set_problem(prob)
        r = ev.evaluate(grid, factors=f, output="numpy")
        out[shape] = (np.array(r.reasons), np.array(r.cost), r.best)
    np.testing.assert_array_equal(out["rows"][0], out["steps"][0])
    fin = np.isfinite(out["rows"][1])
    np.testing.assert_allclose(out["rows"][1][fin], out["steps"][1][fin], rtol=1e-5)
    # the dense grid's captured cycle (steps shape with shortlists) = its eager pass, bit for bit
    g = BatchEvaluator(EvalConfig(), device=DEV, graph=True)
    g.set_problem(prob)
    assert g.shape_for(len(grid)) == "steps" and len(grid) >= g.steps_shortlist_min
    for _ in range(2):  # capture, then replay
        r = g.evaluate(grid, factors=f, output="numpy")
        np.testing.assert_array_equal(np.array(r.reasons), out["steps"][0])
        np.testing.assert_array_equal(np.array(r.cost), out["steps"][1])
        assert g.best_plan().index[0] == out["steps"][2]


def test_parallel_argmin_equals_the_serial_one_on_cuda():
    """The rows shape's parallel argmin (atomics) against best_rows' serial scan on the GPU."""
    for ties in (False, True):
        argmin_pair(DEV, ties)


def test_thread_order_does_not_change_results_on_cuda():
    """Longitudinal-row-major thread slots (the rows and walk shapes' default on CUDA) against the
    natural order, bit for bit, trajectories included; the walk shape against the steps shape."""
    order_pair(DEV)
    ev = BatchEvaluator(EvalConfig(), device=DEV)
    assert ev.order_for("rows") == "lon" and ev.order_for("walk") == "lon"
    assert ev.order_for("steps") == "natural"
    assert ev.shape_for(256 * 19040) == "walk" and ev.shape_for(19040) == "steps"


def test_mapped_and_copied_readback_give_the_same_plan_on_cuda():
    """best_readback "mapped" (best_trajectory writes into pinned host memory) and "copy" (device
    buffer, then a copy), switched back and forth on one evaluator, eager and captured: the same
    chosen plans, summaries and feasible counts, bit for bit."""
    rng = np.random.default_rng(31)
    probs = [random_problem(rng, n_obs=6, t0=t0) for t0 in (0, 9)]
    grid = SamplingGrid.uniform(10).candidates()
    f = factorize(grid)
    for graph in (False, True):
        ev = BatchEvaluator(EvalConfig(), device=DEV, graph=graph)
        ev.set_problems(probs)
        cand = np.broadcast_to(grid, (2, len(grid), 3)).copy()
        got = []
        for mode in ("mapped", "copy", "mapped", "copy"):
            ev.best_readback = mode
            for _ in range(2):  # (captures, then replays)
                ev.evaluate(cand, factors=f, output="numpy")
                bp = ev.best_plan()
                got.append((mode, bp))
        ref = got[0][1]
        assert (ref.index >= 0).all()
        for mode, bp in got[1:]:
            for k in ("index", "cost", "terms", "end_state", "n_steps", "n_feasible", "traj"):
                np.testing.assert_array_equal(getattr(bp, k), getattr(ref, k), err_msg=f"{mode} graph={graph}: {k}")


def test_graph_inputs_survive_passes_of_other_shapes_on_cuda():
    """graph=True against eager evaluation, bit for bit, for an interleaving of the graph fast
    paths (a grid with its factors, replayed without copying its candidates in; a reused CUDA
    tensor, copied in inside its graph) with each other and with numpy passes of other shapes,
    while the start states change.  (Until 2026-12-22 the graphs shared one input buffer, so a
    pass of another shape overwrote the grid's first rows before its next replay: in
    eval.sp_timing's graph cycle SP's samples overwrote its FOP-125 fallback's candidates.)"""
    import torch

    rng = np.random.default_rng(37)
    base = [random_problem(rng, n_obs=6, t0=t0) for t0 in (0, 9)]
    grid = SamplingGrid.uniform(5).candidates()
    f = factorize(grid)
    cand = np.broadcast_to(grid, (2, len(grid), 3)).copy()
    samples = torch.from_numpy(random_candidates(rng, 2 * 64).reshape(2, 64, 3)).to(DEV)

    def moved(k):  # the same roads and predictions, other start states
        return [replace(p, ego=replace(p.ego, s=p.ego.s + 0.7 * k, s_d=p.ego.s_d + 0.3 * k, d=p.ego.d - 0.05 * k),
                        t0=p.t0 + k) for p in base]

    steps = [("grid", 0), ("rows", 0), ("grid", 1), ("torch", 1), ("grid", 1), ("torch", 2), ("grid", 2),
             ("grid", 3), ("rows", 3), ("torch", 3), ("grid", 3)]
    runs = {}
    for graph in (False, True):
        ev = BatchEvaluator(EvalConfig(), device=DEV, graph=graph)
        got, k_set = [], None
        for what, k in steps:
            if k != k_set:
                ev.set_problems(moved(k))
                k_set = k
            if what == "grid":
                res = ev.evaluate(cand, factors=f, output="numpy")
            elif what == "rows":
                res = ev.evaluate(np.ascontiguousarray(cand[:, :4]), output="numpy")
            else:
                res = ev.evaluate(samples, validate=False, output="numpy")
            bp = ev.best_plan()
            got.append((res.cost.copy(), res.reasons.copy(), bp.index.copy(), bp.traj.copy()))
        runs[graph] = got
    assert any((g[2] >= 0).all() for g in runs[False])
    for i, (a, b) in enumerate(zip(runs[True], runs[False])):
        for x, y, what in zip(a, b, ("cost", "reasons", "index", "traj")):
            np.testing.assert_array_equal(x, y, err_msg=f"step {i} {steps[i]}: {what}")


def test_steps_shortlists_equal_the_full_loop_on_cuda():
    """The steps shape's obstacle shortlists (large grid passes) against its loop over every
    obstacle, bit for bit, for a batch of crowded problems (also with overflowing shortlists),
    and against the float64 oracle."""
    for cap in (8, 1):
        probs, grid, out = shortlist_passes(DEV, cap, (("short", "steps", 0), ("full", "steps", 10 ** 9),
                                                       ("walk", "walk", 0)))
        for k in out["full"]:
            np.testing.assert_array_equal(out["short"][k], out["full"][k], err_msg=k)
            np.testing.assert_array_equal(out["walk"][k], out["full"][k], err_msg=k)
    factors = factorize(grid)
    ev = BatchEvaluator(EvalConfig(), device=DEV, shape="steps")
    ev.steps_shortlist_min = 0
    ev.set_problem(probs[1])
    assert_matches(ev.evaluate(grid, factors=factors, output="numpy"), evaluate_reference(probs[1], grid))


def test_bounded_steps_kernel_equals_the_unbounded_one_on_cuda():
    """candidate_steps_bounded (launch bounds, for large passes) and candidate_steps (the same
    ``candidate_step``, as many registers as nvcc likes) give the same pass bit for bit, with and
    without shortlists and with trajectories, for the dense grid and a 19 040-candidate grid."""
    import kernels.frenet as KF

    rng = np.random.default_rng(11)
    prob = random_problem(rng, n_obs=20)
    for n in (SamplingGrid.dense_expert().size, 19040):
        grid = SamplingGrid.for_n(n).candidates()
        f = factorize(grid)
        for smin in (0, 10 ** 9):
            out = {}
            for label, bounded_min in (("bounded", 0), ("plain", 10 ** 9)):
                saved = KF.STEPS_BOUNDED_MIN
                KF.STEPS_BOUNDED_MIN = bounded_min
                try:
                    ev = BatchEvaluator(EvalConfig(), device=DEV, shape="steps")
                    ev.steps_shortlist_min = smin
                    ev.set_problem(prob)
                    r = ev.evaluate(grid, factors=f, traj=(n < 5000), output="numpy")
                    out[label] = {k: np.array(getattr(r, k)) for k in ("cost", "reasons", "terms", "n_steps")}
                    if n < 5000:
                        out[label]["traj"] = np.array(r.traj)
                    kern = {key[0] for key in ev._main.launches._cmds}
                    assert (KF.candidate_steps_bounded.key in kern) == (label == "bounded"), kern
                finally:
                    KF.STEPS_BOUNDED_MIN = saved
            for k, v in out["plain"].items():
                np.testing.assert_array_equal(out["bounded"][k], v, err_msg=f"N={n} shortlist_min={smin}: {k}")


def _bundled_scenes():
    """The bundled scenarios: from the scene cache ``WARP_SP_BUNDLED_CACHE`` (default
    build/scene_cache/bundled, built with ``python tools/scene_cache.py build --files
    data/scenarios/*.xml.gz --out build/scene_cache/bundled``) where it exists, else built from the
    files (needs CommonRoad, which the GPU machine lacks).  Both loops below run on the same scene
    objects, so the cache's precision does not enter the comparison."""
    import os
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    folder = Path(os.environ.get("WARP_SP_BUNDLED_CACHE", repo / "build" / "scene_cache" / "bundled"))
    files = sorted((repo / "data" / "scenarios").glob("*.xml.gz"))
    if (folder / "index.json").is_file():
        from warp_sp.scenes.scene_cache import SceneCache

        cache = SceneCache(folder)
        return [cache.load(sid) for sid in cache.ids if cache.entries[sid].get("status") == "ok"]
    from warp_sp.scenes.scenario import build_scene

    return [build_scene(f) for f in files]


def _lockstep_vs_per_scenario(kind: str, n: int, sub: int, batch: int, max_cycles=None, **lock_kw):
    """Lockstep on CUDA against the per-scenario loop on CUDA (same planner, N, scenes): the records
    identical except timing fields, J within 1e-6 relative (issue 17's criterion)."""
    from warp_sp.sim.closed_loop import run_scenario
    from warp_sp.sim.lockstep import TIMING_KEYS, Lockstep, SceneItem
    from warp_sp.planners.registry import PlannerOptions, make_planner

    scenes = _bundled_scenes()[:sub]
    assert scenes, "no bundled scenes"
    ev = BatchEvaluator(EvalConfig(), device=DEV)
    pl = make_planner(kind, n, ev, PlannerOptions())
    kw = {} if max_cycles is None else {"max_cycles": max_cycles}
    ref = {s.scenario_id: run_scenario(s, pl, **kw) for s in scenes}
    got = {}
    items = [SceneItem(s.scenario_id, (lambda s=s: s)) for s in scenes]
    Lockstep(pl, batch, progress=False, **kw, **lock_kw).run(items, lambda r, s: got.__setitem__(r["scenario_id"], r))
    skip = set(TIMING_KEYS) | {"timing", "lockstep", "error"}
    assert ref.keys() == got.keys()
    bad = []
    for sid, r in ref.items():
        g = got[sid]
        for k in r:
            if k in skip:
                continue
            if k == "J_total":
                if not abs(r[k] - g[k]) <= 1e-6 * abs(r[k]):
                    bad.append((sid, k, r[k], g[k]))
            elif r[k] != g[k]:
                bad.append((sid, k, str(r[k])[:80], str(g[k])[:80]))
    print(f"  {kind}-{n} lockstep P={batch} vs per-scenario, {len(scenes)} scenes on {DEV}: "
          f"{len(scenes) - len({b[0] for b in bad})} identical", flush=True)
    assert not bad, bad[:5]


def test_fop_lockstep_equals_per_scenario_on_cuda():
    _lockstep_vs_per_scenario("fop", 1000, sub=99, batch=5)


def test_sp_lockstep_equals_per_scenario_on_cuda():
    _lockstep_vs_per_scenario("sp", 64, sub=4, batch=3, max_cycles=40, exact_encode=True)


def test_step_checks_equal_the_numpy_checks_on_cuda():
    """kernels.episode on CUDA against the cached scenes' NumPy checks: 300 probing states per
    bundled scene, flags identical, distances within 1e-9 m (``helpers.assert_checks_match``)."""
    from .helpers import assert_checks_match

    scenes = [s for s in _bundled_scenes() if hasattr(s, "lanelet_area")]
    assert scenes, "no cached bundled scenes (build/scene_cache/bundled)"
    held = assert_checks_match(scenes, DEV, seed=0, n=300)
    print(f"  step checks on {DEV} = NumPy: {held['states']} states of {len(scenes)} scenes "
          f"({held['hit']} contacts, {held['off_road']} off road, {held['goal']} at the goal)", flush=True)


def test_lockstep_records_with_the_kernel_checks_on_cuda():
    """Lockstep FOP-125 on CUDA with the step checks as kernels (one checker for all slots) against
    the per-scenario loop with the scenes' NumPy checks: identical records but for the timings, the
    obstacle distances (within 1e-9 m) and the executed cost terms (within 1e-9 relative: the
    proximity term reads the centre distances, whose sums of squares NVRTC contracts into fused
    multiply-adds, a last-bit difference that the CPU build does not have)."""
    from warp_sp.sim.closed_loop import run_scenario
    from warp_sp.sim.lockstep import Lockstep, SceneItem
    from warp_sp.planners.registry import PlannerOptions, make_planner

    from .helpers import record_differences

    scenes = [s for s in _bundled_scenes() if hasattr(s, "lanelet_area")]
    assert scenes, "no cached bundled scenes (build/scene_cache/bundled)"
    ev = BatchEvaluator(EvalConfig(), device=DEV)
    pl = make_planner("fop", 125, ev, PlannerOptions())
    ref = {s.scenario_id: run_scenario(s, pl, checks="scene") for s in scenes}
    got = {}
    ls = Lockstep(pl, 5, progress=False)
    ls.run([SceneItem(s.scenario_id, (lambda s=s: s)) for s in scenes], lambda r, s: got.__setitem__(r["scenario_id"], r))
    assert ls.checker is not None and str(ls.checker.device).startswith("cuda")
    bad = [(sid, k, str(r[k])[:80], str(got[sid][k])[:80]) for sid, r in ref.items()
           for k in record_differences(r, got[sid], j_rel=1e-6, terms_rel=1e-9)]
    print(f"  lockstep with kernel checks on {DEV} vs per-scenario with NumPy checks: "
          f"{len(ref) - len({b[0] for b in bad})}/{len(ref)} records identical", flush=True)
    assert not bad, bad[:5]


def test_fiss_search_kernel_equals_python_search_on_cuda():
    """FISS+'s two search forms on CUDA: the search kernel (kernels.fiss) against the steps form
    (one ``score`` call per step, the default on CUDA) on the same device, in the rows shape (both
    evaluate a cell with kernels.frenet.direct_row): the same cells, steps and result; the costs
    equal to float32 precision."""
    from warp_sp.planners.fiss import make_fiss
    from warp_sp.planners.base import PlanContext

    from .helpers import kernel_search, python_search
    same = 0
    for n in (125, 1000):
        ev = BatchEvaluator(EvalConfig(), device=DEV, shape="rows")
        p = make_fiss(n, ev, search="kernel")  # (on CUDA "auto" is "steps")
        rng = np.random.default_rng(n)
        for k in range(8):
            prob = random_problem(rng, n_obs=int(rng.integers(0, 13)), t0=int(rng.integers(0, 5)))
            ev.set_problem(prob)
            want, got = python_search(p, ev), kernel_search(p, ev)
            wc, gc = want.pop("cost"), got.pop("cost")
            assert got == want, (n, k, got, want)
            np.testing.assert_allclose([gc[i] for i in sorted(gc)], [wc[i] for i in sorted(wc)], rtol=1e-6)
            same += gc == wc
            if want["best"] >= 0:
                r = p.plan(PlanContext(prob, step=0))
                assert r.success and r.info["coarse_cell"] == want["best"]
    print(f"  FISS+ search kernel = Python search on {DEV}: 16 problems, costs bit-identical in {same}", flush=True)


def test_numpy_batches_are_checked_on_the_device():
    """A (P, N, 3) NumPy batch on CUDA is validated on the device after its upload (candidate_stats):
    the same one-line errors as on the CPU, and the same results as the CUDA tensor path."""
    import torch
    rng = np.random.default_rng(3)
    probs = [random_problem(rng, n_obs=4, t0=k) for k in range(3)]
    cand = np.stack([random_candidates(rng, 200) for _ in probs])
    ev = BatchEvaluator(EvalConfig(), device=DEV)
    ev.set_problems(probs)
    a = ev.evaluate(cand, output="numpy")
    ca, ra = np.array(a.cost), np.array(a.reasons)
    b = ev.evaluate(torch.from_numpy(cand).to("cuda:0"), output="numpy")
    assert np.array_equal(ca, np.array(b.cost)) and np.array_equal(ra, np.array(b.reasons))
    for bad, msg in ((np.nan, "NaN or inf"), (0.0, "must be > 0"), (9.0, "exceeds")):
        c = cand.copy()
        c[1, 17, 2] = bad
        try:
            ev.evaluate(c)
        except ValueError as e:
            assert msg in str(e), str(e)
        else:
            raise AssertionError(f"T = {bad} was not refused")


def main() -> int:
    if not HAS_CUDA:
        print("no CUDA device: skipped")
        return 0
    tests = [(k, v) for k, v in sorted(globals().items()) if k.startswith("test_") and callable(v)]
    failed = 0
    for name, fn in tests:
        try:
            fn()
            print(f"PASS {name}", flush=True)
        except Exception:  # noqa: BLE001
            failed += 1
            print(f"FAIL {name}\n{traceback.format_exc()}", flush=True)
    print(f"{len(tests) - failed} passed, {failed} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
