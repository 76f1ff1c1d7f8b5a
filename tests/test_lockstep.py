"""Lockstep closed loop against the per-scenario loop: records, executed states and layers identical
for FOP (with the safety layer and per-box grids) and SP (per-slot seeds), isolation of a failing
problem, streaming / resume, and the expert recorder's outputs."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from warp_sp.sim.closed_loop import run_scenario
from warp_sp.sim.records import load_records
from warp_sp.sim.lockstep import TIMING_KEYS, Lockstep, SceneItem, run_lockstep, scene_items
from warp_sp.core.params import SamplingGrid
from warp_sp.planners.sampling import GridSampler, SamplingPlanner
from warp_sp.planners.registry import PlannerOptions, make_planner

REPO = Path(__file__).resolve().parents[1]
BUNDLED = sorted((REPO / "data" / "scenarios").glob("*.xml.gz"))
SKIP = set(TIMING_KEYS) | {"timing", "lockstep", "error"}


def _items(bundled_scenes):
    return [SceneItem(s.scenario_id, (lambda s=s: s)) for s in bundled_scenes]


def _lockstep(planner, bundled_scenes, batch, **kw):
    got = {}
    stats = Lockstep(planner, batch, progress=False, **kw).run(_items(bundled_scenes), lambda r, s: got.__setitem__(
        r["scenario_id"], r))
    return got, stats


def _assert_same(ref: dict, got: dict) -> None:
    assert ref.keys() == got.keys()
    for sid, r in ref.items():
        g = got[sid]
        assert g["timing"] == "lockstep" and g["cycle_times_ms"] == [] and g["mean_cycle_ms"] is None
        for k in r:
            if k in SKIP:
                continue
            if k == "J_total":
                assert abs(r[k] - g[k]) <= 1e-6 * abs(r[k]), (sid, k)
            else:
                assert r[k] == g[k], (sid, k, r[k], g[k])


def _plan_calls(rec: dict) -> int:
    return rec["n_cycles"] + int(rec["reason"] in ("no_feasible_trajectory", "planner_error"))


def test_fop_lockstep_equals_per_scenario(bundled_scenes, cpu_ev):
    """All bundled scenarios, adaptive boxes (several candidate sets per cycle), safety layer on
    (FOP-8, the 2 x 2 x 2 corner grid: often nothing feasible, so the safety layer works too)."""
    pl = make_planner("fop", 8, cpu_ev, PlannerOptions())
    ref = {s.scenario_id: run_scenario(s, pl) for s in bundled_scenes}
    assert any(set(r["layers"]) - {"P"} for r in ref.values())  # the safety layer is exercised
    for batch, refill in ((4, 0.0), (13, 0.125), (5, 0.5)):
        got, st = _lockstep(pl, bundled_scenes, batch, refill_fraction=refill)
        _assert_same(ref, got)
        assert st["problem_cycles"] == sum(_plan_calls(r) for r in ref.values())
        assert st["n_scenarios"] == len(bundled_scenes) and st["max_groups"] >= 2
        assert st["isolated_batches"] == 0  # every group planned in one batch
        assert st["problem_cycles_per_s"] > 0 and st["batch_ms"]["median"] > 0
        if refill > 0:
            assert st["ghost_cycles"] > 0  # finished episodes were kept until the refill


def test_start_until_stops_taking_scenarios_and_the_started_ones_finish(bundled_scenes, cpu_ev):
    """start_until_s = 0: only the first batch starts; those runs finish unchanged, the rest are
    left (n_not_started) for a resumed run."""
    pl = make_planner("fop", 8, cpu_ev, PlannerOptions())
    sub = bundled_scenes[:5]
    ref = {s.scenario_id: run_scenario(s, pl, max_cycles=20) for s in sub[:2]}
    got, st = _lockstep(pl, sub, 2, max_cycles=20)  # without a limit: all five
    assert len(got) == 5 and st["n_not_started"] == 0
    got = {}
    st = Lockstep(pl, 2, max_cycles=20, progress=False).run(
        _items(sub), lambda r, s: got.__setitem__(r["scenario_id"], r), start_until_s=0.0)
    _assert_same(ref, got)  # the first two, complete
    assert st["n_not_started"] == 3 and st["n_scenarios"] == 2
    with pytest.raises(ValueError, match="start_until_s"):
        Lockstep(pl, 2, progress=False).run(_items(sub), lambda r, s: None, start_until_s=-1.0)


def test_paper_box_and_no_safety(bundled_scenes, cpu_ev):
    """One candidate set for all scenarios; without the safety layer a cycle without a plan ends the run."""
    grid = SamplingGrid.for_n(125)
    pl = SamplingPlanner(GridSampler(SamplingGrid.uniform(5, d_range=(-0.2, 0.2), v_range=(0.0, 2.0),
                                                          t_range=grid.t_range)), cpu_ev, name="slow")
    sub = bundled_scenes[:6]
    ref = {s.scenario_id: run_scenario(s, pl, max_cycles=60) for s in sub}
    assert sum(r["reason"] == "no_feasible_trajectory" for r in ref.values()) >= 2
    got, st = _lockstep(pl, sub, 6, max_cycles=60)
    _assert_same(ref, got)
    assert st["max_groups"] == 1 and st["isolated_batches"] == 0
    assert st["mean_active"] > 2  # several problems per evaluator call


def test_sp_lockstep_equals_per_scenario(bundled_scenes, cpu_ev):
    """SP: each slot draws from its own seed stream and renders its own BEV; the stacks encoded one
    by one (exact_encode) the results are bit-identical, the SP fallback included."""
    pl = make_planner("sp", 8, cpu_ev, PlannerOptions())
    sub = bundled_scenes[:3]
    ref = {s.scenario_id: run_scenario(s, pl, max_cycles=25) for s in sub}
    got, st = _lockstep(pl, sub, 2, max_cycles=25, exact_encode=True)
    _assert_same(ref, got)
    assert st["isolated_batches"] == 0


def test_sp_uniform_mixture_lockstep_equals_per_scenario(bundled_scenes, cpu_ev):
    """PlannerOptions.sp_uniform_share: every slot draws its uniform part from its own stream
    (MixtureSampler.slot_copy), so lockstep equals the per-scenario loop, in exact and in batched
    encoding alike for the uniform part; the mixture's runs differ from the CVAE alone."""
    mix = make_planner("sp", 8, cpu_ev, PlannerOptions(sp_uniform_share=0.25, warm_start=False))
    sub = bundled_scenes[:3]
    ref = {s.scenario_id: run_scenario(s, mix, max_cycles=20) for s in sub}
    got, _ = _lockstep(mix, sub, 2, max_cycles=20, exact_encode=True)
    _assert_same(ref, got)
    alone = make_planner("sp", 8, cpu_ev, PlannerOptions(warm_start=False))
    base = {s.scenario_id: run_scenario(s, alone, max_cycles=20) for s in sub}
    assert any(base[k]["executed"] != ref[k]["executed"] for k in ref)
    assert all(r["mean_n_evaluated"] >= 8 for r in ref.values())


def test_sp_temperature_reaches_every_lockstep_slot(bundled_scenes, cpu_ev):
    """PlannerOptions.sp_temperature: each slot's sampler copy keeps it, so lockstep equals the
    per-scenario loop at that temperature too, and the executed runs differ from temperature 1."""
    hot = make_planner("sp", 8, cpu_ev, PlannerOptions(sp_temperature=3.0, warm_start=False))
    cold = make_planner("sp", 8, cpu_ev, PlannerOptions(warm_start=False))
    sub = bundled_scenes[:2]
    ref = {s.scenario_id: run_scenario(s, hot, max_cycles=15) for s in sub}
    got, _ = _lockstep(hot, sub, 2, max_cycles=15, exact_encode=True)
    _assert_same(ref, got)
    base = {s.scenario_id: run_scenario(s, cold, max_cycles=15) for s in sub}
    assert any(base[k]["executed"] != ref[k]["executed"] for k in ref)


def test_sp_warm_start_lockstep_equals_per_scenario_and_uses_the_previous_end(bundled_scenes, cpu_ev):
    """With warm_start every SP cycle evaluates N + 1 candidates (the last chosen end state added),
    lockstep and per-scenario alike; the outcome records stay identical."""
    pl = make_planner("sp", 8, cpu_ev, PlannerOptions(warm_start=True))
    sub = bundled_scenes[:3]
    ref = {s.scenario_id: run_scenario(s, pl, max_cycles=25) for s in sub}
    got, st = _lockstep(pl, sub, 2, max_cycles=25, exact_encode=True)
    _assert_same(ref, got)
    for r in ref.values():  # 9 candidates per cycle, 9 + 125 where the fallback ran
        assert r["mean_n_evaluated"] >= 9 and r["mean_n_evaluated"] < 9 + 125
    plain = {s.scenario_id: run_scenario(s, make_planner("sp", 8, cpu_ev, PlannerOptions(warm_start=False)), max_cycles=25)
             for s in sub}
    assert any(plain[k]["executed"] != ref[k]["executed"] or plain[k]["n_fallback"] != ref[k]["n_fallback"]
               for k in ref)  # the extra candidate changes something


def test_sp_refine_lockstep_equals_per_scenario_and_lowers_plan_costs(bundled_scenes, cpu_ev):
    """PlannerOptions.sp_refine: lockstep equals the per-scenario loop (stencil evaluations,
    counts and executed plans), and each cycle's plan costs no more than the unrefined one would
    from the same state (checked on one planning context)."""
    pl = make_planner("sp", 8, cpu_ev, PlannerOptions(sp_refine=2))
    sub = bundled_scenes[:3]
    ref = {s.scenario_id: run_scenario(s, pl, max_cycles=25) for s in sub}
    got, _ = _lockstep(pl, sub, 2, max_cycles=25, exact_encode=True)
    _assert_same(ref, got)
    for r in ref.values():  # 9 samples + at least one stencil of 6 per planned cycle
        assert r["mean_n_evaluated"] >= 9 + 6
    plain = {s.scenario_id: run_scenario(s, make_planner("sp", 8, cpu_ev, PlannerOptions()), max_cycles=25) for s in sub}
    assert any(plain[k]["executed"] != ref[k]["executed"] for k in ref)


def test_sp_refine_in_fallback_cycles_only(bundled_scenes, cpu_ev):
    """PlannerOptions(sp_refine_when="fallback"): lockstep equals the per-scenario loop; a cycle
    that the CVAE samples planned evaluates no stencil (1 sample + the warm start), a fallback cycle
    2 + 125 and at least one stencil of 6; an invalid choice is refused with one line.  SP-1, so that
    some cycles fall back."""
    from warp_sp.planners.sampling import SamplingPlanner
    pl = make_planner("sp", 1, cpu_ev, PlannerOptions(sp_refine=2, sp_refine_when="fallback"))
    sub = bundled_scenes[:3]
    seen: list = []
    ref = {s.scenario_id: run_scenario(s, pl, max_cycles=25, on_cycle=lambda c, r: seen.append(r)) for s in sub}
    got, _ = _lockstep(pl, sub, 2, max_cycles=25, exact_encode=True)
    _assert_same(ref, got)
    planned = [r for r in seen if r.success and getattr(r, "layer", "planner") in (None, "planner")]
    assert any(not r.fallback for r in planned) and all(r.n_evaluated <= 2 for r in planned if not r.fallback)
    assert any(r.fallback for r in planned) and all(r.n_evaluated >= 1 + 125 + 6 for r in planned if r.fallback)
    with pytest.raises(ValueError, match="refine_when"):
        SamplingPlanner(pl.inner._planner(PlannerOptions().box).sampler, cpu_ev, refine=1,
                        refine_box=PlannerOptions().box, refine_when="sometimes")
    with pytest.raises(ValueError, match="sp_refine_when"):
        PlannerOptions(sp_refine_when="sometimes")


def test_refine_stencil_and_one_refined_plan(bundled_scenes, cpu_ev):
    from warp_sp.core.params import SamplingGrid
    from warp_sp.planners.sampling import REFINE_STEP, GridSampler, SamplingPlanner, refine_stencil
    from warp_sp.planners.base import PlanContext
    st = refine_stencil(np.array([[0.5, 10.0, 4.0]]))
    assert st.shape == (1, 6, 3)
    want = [[0.5 - REFINE_STEP[0], 10, 4], [0.5 + REFINE_STEP[0], 10, 4], [0.5, 10 - REFINE_STEP[1], 4],
            [0.5, 10 + REFINE_STEP[1], 4], [0.5, 10, 4 - REFINE_STEP[2]], [0.5, 10, 4 + REFINE_STEP[2]]]
    np.testing.assert_allclose(st[0], want, rtol=1e-6)
    # at the box's corner the stencil stays in the box (the clipped rows repeat the end state)
    box = SamplingGrid.uniform(5)
    corner = np.array([[box.d_range[1], box.v_range[0], box.t_range[0]]])
    st = refine_stencil(corner, box)[0]
    for axis, (lo, hi) in enumerate((box.d_range, box.v_range, box.t_range)):
        assert st[:, axis].min() >= np.float32(lo) and st[:, axis].max() <= np.float32(hi)
    np.testing.assert_allclose(st[1], corner[0]) and np.testing.assert_allclose(st[2], corner[0])
    np.testing.assert_allclose(st[4], corner[0])
    with pytest.raises(ValueError, match="refine_box"):
        SamplingPlanner(GridSampler(box), cpu_ev, refine=1)
    scene = bundled_scenes[0]
    ctx = PlanContext(scene.problem(scene.initial_state, scene.t_start), scene.t_start, scene=scene)
    fop = SamplingPlanner(GridSampler(SamplingGrid.uniform(5)), cpu_ev, refine=3, refine_box=SamplingGrid.uniform(5))
    r = fop.plan(ctx)
    plain = SamplingPlanner(GridSampler(SamplingGrid.uniform(5)), cpu_ev).plan(ctx)
    assert r.success and plain.success and r.cost <= plain.cost and r.n_evaluated >= 125 + 6
    if r.cost < plain.cost:  # moved: the chosen end state is off the grid by whole steps
        steps = (r.end_state - plain.end_state) / np.asarray(REFINE_STEP)
        np.testing.assert_allclose(steps, np.round(steps), atol=1e-3)


def test_with_previous_end_shapes_and_missing_rows():
    from warp_sp.planners.sampling import with_previous_end
    from warp_sp.planners.base import PlanContext
    c = np.arange(12, dtype=np.float32).reshape(4, 3)
    a = PlanContext(problem=None, step=0, previous_end=np.array([0.5, 7.0, 4.0]))
    b = PlanContext(problem=None, step=0)
    one = with_previous_end(c, [a])
    assert one.shape == (5, 3) and np.allclose(one[-1], [0.5, 7.0, 4.0]) and np.array_equal(one[:4], c)
    two = with_previous_end(np.stack([c, c + 1]), [a, b])
    assert two.shape == (2, 5, 3) and np.allclose(two[0, -1], [0.5, 7.0, 4.0]) and np.array_equal(two[1, -1], c[0] + 1)
    import torch
    t = with_previous_end(torch.as_tensor(np.stack([c, c])), [b, a])
    assert tuple(t.shape) == (2, 5, 3) and torch.equal(t[0, -1], torch.as_tensor(c[0]))
    # the planner's buffered torch path (one (N + 1, 3) buffer reused every cycle) gives the same rows
    from warp_sp.planners.sampling import SamplingPlanner
    pl = SamplingPlanner(sampler=None, evaluator=None, name="sp", warm_start=True)
    for ctx, shift in ((a, 0.0), (b, 1.0), (a, 2.0)):
        tc = torch.as_tensor(c + shift)
        got = pl._with_previous_end(tc, ctx)
        assert torch.equal(got, torch.as_tensor(with_previous_end(c + shift, [ctx])))
    assert got is pl._warm_buf[0]


class _Raising:
    """A (non-grid) sampler that fails for one scenario."""

    name = "raising"

    def __init__(self, candidates, bad_id):
        self.candidates, self.bad_id = candidates, bad_id

    def propose(self, ctx):
        if ctx.scene.scenario_id == self.bad_id:
            raise RuntimeError("sampler broke")
        return self.candidates


def test_failing_problem_is_isolated(bundled_scenes, cpu_ev):
    sub = bundled_scenes[:4]
    bad = sub[1].scenario_id
    pl = SamplingPlanner(_Raising(SamplingGrid.for_n(125).candidates(), bad), cpu_ev, name="raising")
    ref = {s.scenario_id: run_scenario(s, pl, max_cycles=30) for s in sub}
    assert ref[bad]["reason"] == "planner_error"
    got, st = _lockstep(pl, sub, 4, max_cycles=30)
    _assert_same(ref, got)
    assert "sampler broke" in got[bad]["error"] and st["isolated_batches"] >= 1


def test_fiss_is_rejected(cpu_ev):
    with pytest.raises(TypeError, match="per scenario"):
        Lockstep(make_planner("fiss", 125, cpu_ev, PlannerOptions()), 4)


def test_stream_resume_and_skipped(bundled_scenes, cpu_ev, tmp_path):
    pl = make_planner("fop", 125, cpu_ev, PlannerOptions())
    items = _items(bundled_scenes[:3])

    def broken():
        raise ValueError("cannot load")

    items.insert(1, SceneItem("Broken-1", broken))
    out = tmp_path / "r.jsonl"
    st = run_lockstep(pl, items[:2], out, batch=2, progress=False, max_cycles=10, extra={"N": 125})
    assert st["n_skipped"] == 1
    run_lockstep(pl, items, out, batch=2, progress=False, max_cycles=10, extra={"N": 125})
    recs = load_records(out)
    assert sorted(r["scenario_id"] for r in recs) == sorted(it.scenario_id for it in items)  # each once
    assert [r for r in recs if r["scenario_id"] == "Broken-1"][0]["skipped"]
    assert all(r.get("N") == 125 for r in recs if not r.get("skipped"))


def test_scene_items_prefer_the_cache(tmp_path, bundled_scenes):
    from warp_sp.scenes.scene_cache import CacheConfig, SceneCache, build_cache

    files = [str(p) for p in BUNDLED[:2]]
    build_cache(files[:1], tmp_path / "c", CacheConfig(precision="exact"), progress=False)
    its = scene_items(files, SceneCache(tmp_path / "c"))
    assert type(its[0].load()).__name__ == "CachedScene" and type(its[1].load()).__name__ == "Scene"


def _read_dataset(d: Path) -> dict:
    recs = {r["scenario_id"]: r for r in load_records(d / "record.jsonl")}
    arrays = {}
    for sub in ("parts", "scenes"):
        for p in sorted((d / sub).glob("*.npz")):
            with np.load(p) as z:
                arrays[(sub, p.name)] = {k: z[k] for k in z.files if k != "eval_s"}
    with np.load(d / "samples.npz") as z:
        arrays[("samples", "")] = {k: z[k] for k in z.files}
    return {"records": recs, "arrays": arrays}


def test_recorder_lockstep_and_cache_equal_per_scenario_recorder(tmp_path):
    from training.record import main as record
    from warp_sp.scenes.scene_cache import CacheConfig, build_cache

    files = [str(REPO / "data" / "scenarios" / n) for n in ("DEU_Flensburg-2_1_T-1.xml.gz",
                                                            "CHN_SIND-861_2406_T-2417.xml.gz")]
    common = ["--files", *files, "--grid", "125", "--max-cycles", "30"]
    assert record(common + ["--out", str(tmp_path / "a"), "--workers", "1"]) == 0
    assert record(common + ["--out", str(tmp_path / "b"), "--lockstep", "2"]) == 0
    build_cache(files, tmp_path / "cache", CacheConfig(precision="exact"), progress=False)
    assert record(common + ["--out", str(tmp_path / "c"), "--lockstep", "2", "--scene-cache",
                            str(tmp_path / "cache")]) == 0
    a = _read_dataset(tmp_path / "a")
    for other in ("b", "c"):
        o = _read_dataset(tmp_path / other)
        assert a["records"].keys() == o["records"].keys()
        for sid, r in a["records"].items():
            for k in r:
                if k not in ("wall_s", "mean_cycle_ms"):
                    assert r[k] == o["records"][sid][k], (other, sid, k)
        assert a["arrays"].keys() == o["arrays"].keys()
        for key, arrs in a["arrays"].items():
            assert arrs.keys() == o["arrays"][key].keys()
            for k in arrs:
                x, y = arrs[k], o["arrays"][key][k]
                assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), (other, key, k)
        with np.load(tmp_path / other / "parts" / f"{Path(files[0]).name[:-7]}.npz") as z:
            assert np.isnan(z["eval_s"]).all()  # no per-problem time in lockstep mode
        man = json.loads((tmp_path / other / "manifest.json").read_text())
        assert man["mode"] == "lockstep" and man["lockstep"]["problem_cycles"] == man["cycles_this_run"]


def test_problems_rebuilt_from_the_cache_equal_the_recorders(tmp_path):
    """A GPU call returns only the parts: problems/ (offline validation) is rebuilt at the merge from
    the scene cache (``--merge-only --problems-from``), array for array what the recorder wrote."""
    from training.record import export_problems, main as record
    from warp_sp.scenes.scene_cache import build_cache

    files = [str(REPO / "data" / "scenarios" / "DEU_Flensburg-2_1_T-1.xml.gz")]
    build_cache(files, tmp_path / "cache", progress=False)
    assert record(["--files", *files, "--grid", "125", "--max-cycles", "8", "--out", str(tmp_path / "r"),
                   "--lockstep", "1", "--scene-cache", str(tmp_path / "cache")]) == 0
    sid = Path(files[0]).name[:-7]
    assert export_problems(tmp_path / "cache", tmp_path / "x", [sid]) == 1
    with np.load(tmp_path / "r" / "problems" / f"{sid}.npz") as a, np.load(tmp_path / "x" / "problems" / f"{sid}.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            assert np.array_equal(a[k], b[k]), k
    with pytest.raises(KeyError, match="does not hold"):
        export_problems(tmp_path / "cache", tmp_path / "x", ["nope"])


def test_hashed_order_is_a_fixed_permutation_independent_of_what_is_done():
    """--order hashed: the same files in the same relative order whatever subset is left to do,
    and not the order by name."""
    from training.record import hashed_order
    files = [f"x/{c}_Scene-{i}_1_T-1.xml.gz" for c in ("ARG", "BEL", "CHN", "DEU", "USA") for i in range(8)]
    full = hashed_order(files)
    assert sorted(full) == sorted(files) and full != sorted(files)
    done = set(full[::3])
    assert hashed_order([f for f in files if f not in done]) == [f for f in full if f not in done]
    first = {f.split("/")[1][:3] for f in full[:10]}
    assert len(first) >= 3  # the first ten are spread over the countries
