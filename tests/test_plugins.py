"""Planner plug-ins: the example package tests/example_plugin (GAUSS-N) in the sweep by
module:object and by its installed entry point, lockstep equal to the per-scenario loop for GAUSS
and the built-in RND (per-slot seed streams), and the Gaussian sampler's own properties."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from warp_sp.planners.base import PlanContext
from warp_sp.planners.registry import (ENTRY_POINT_GROUP, PlannerOptions, get_spec, make_planner, planner_specs,
                                       register, unregister)
from warp_sp.sim.closed_loop import run_scenario
from warp_sp.sim.lockstep import TIMING_KEYS, Lockstep, SceneItem

REPO = Path(__file__).resolve().parents[1]
PLUGIN = REPO / "tests" / "example_plugin"
SHORT = [REPO / "data" / "scenarios" / f"USA_US101-{k}_2_T-1.xml.gz" for k in (20, 21)]  # 80 steps each
SKIP = set(TIMING_KEYS) | {"timing", "lockstep", "error"}
NOT_INSTALLED = "install tests/example_plugin (pip install -e tests/example_plugin)"

if str(PLUGIN) not in sys.path:  # the module:object form: the package on the path, not installed
    sys.path.insert(0, str(PLUGIN))
import warp_sp_example  # noqa: E402
from warp_sp_example import SIGMA, GaussianSampler  # noqa: E402


def _env(*paths) -> dict:
    """The environment of a program run: PYTHONPATH = ``paths`` only (the checkout is the cwd)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", WARP_CACHE_PATH=str(REPO / ".warp_cache"))
    env.pop("PYTHONPATH", None)
    if paths:
        env["PYTHONPATH"] = os.pathsep.join(str(p) for p in paths)
    return env


# --- the sweep -----------------------------------------------------------------------------------
def test_sweep_runs_a_module_object_plugin_in_its_workers(tmp_path):
    """``--planners fop,warp_sp_example:spec,my_planners:spec`` on two bundled scenarios with two
    worker processes: the N-table has a row per plug-in planner, with p_B (has_fallback).
    my_planners is a module only on the path (never installed), so its rows prove that the workers
    register module:object planners themselves; it is GAUSS with another seed, whose runs differ."""
    (tmp_path / "sc").mkdir()
    for f in SHORT:
        (tmp_path / "sc" / f.name).symlink_to(f)
    (tmp_path / "my_planners.py").write_text(
        "from dataclasses import replace\nfrom functools import partial\nimport warp_sp_example as g\n"
        "spec = replace(g.spec, kind='gauss7', label='GAUSS7', factory=partial(g.make_gauss_planner, seed=7, label='GAUSS7'))\n")
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "eval.sweep", "--scenarios", str(tmp_path / "sc"),
                        "--planners", "fop,warp_sp_example:spec,my_planners:spec", "--n", "fop=8;gauss=8;gauss7=8",
                        "--workers", "2", "--out", str(out), "--no-figures"],
                       cwd=REPO, env=_env(PLUGIN, tmp_path), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    rows = {(x["planner"], x["N"]): x for x in json.loads((out / "table.json").read_text())["rows"]}
    assert set(rows) == {("FOP", 8), ("GAUSS", 8), ("GAUSS7", 8)}
    assert rows[("FOP", 8)]["p_B"] is None
    for label in ("GAUSS", "GAUSS7"):
        assert 0.0 <= rows[(label, 8)]["p_B"] <= 1.0 and rows[(label, 8)]["t_mean_ms"] > 0
    assert "| GAUSS |" in (out / "table.md").read_text(encoding="utf-8")
    assert json.loads((out / "manifest.json").read_text())["planners"] == {"fop": [8], "gauss": [8], "gauss7": [8]}
    from eval.sweep import load_run
    run = load_run(out)
    for kind in ("gauss", "gauss7"):
        recs = run[(kind, 8)]
        assert sorted(x["scenario_id"] for x in recs) == sorted(f.name[:-7] for f in SHORT)
        assert all(x["planner"] == f"{kind.upper()}-8" for x in recs)
        assert all(x["mean_n_evaluated"] >= 9 for x in recs)  # N samples + the warm start (+ the fallback's)
    by_seed = [{x["scenario_id"]: x["executed"] for x in run[(k, 8)]} for k in ("gauss", "gauss7")]
    assert by_seed[0] != by_seed[1]


def test_installed_entry_point_registers_gauss(tmp_path):
    """The installed package's entry point: ``load_plugins`` registers "gauss" (the object the
    entry point names), and a program takes ``--planner gauss`` with nothing on PYTHONPATH.
    (Asked in a fresh process outside the checkout: this one has tests/example_plugin, and with it
    the metadata that ``pip install -e`` leaves there, on its path.)"""
    probe = ("import sys\n"
             "from importlib import metadata\n"
             "try:\n"
             "    dist = metadata.distribution('warp-sp-example-plugin')\n"
             "except metadata.PackageNotFoundError:\n"
             "    print('NOT INSTALLED'); sys.exit()\n"
             "eps = [[ep.name, ep.value] for ep in dist.entry_points if ep.group == %r]\n"
             "from warp_sp.planners import registry as r\n"
             "assert 'gauss' not in r._REGISTRY\n"
             "r.load_plugins()\n"
             "import warp_sp_example\n"
             "assert r._REGISTRY['gauss'] is warp_sp_example.spec, r._REGISTRY\n"
             "import json; print(json.dumps([eps, warp_sp_example.__file__]))\n") % ENTRY_POINT_GROUP
    r = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, env=_env(), capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = r.stdout.strip().splitlines()
    if lines[-1] == "NOT INSTALLED":
        pytest.skip(NOT_INSTALLED)
    eps, where = json.loads(lines[-1])
    assert eps == [["gauss", "warp_sp_example:spec"]]
    assert Path(where).resolve() == PLUGIN / "warp_sp_example" / "__init__.py"
    out = tmp_path / "cl"
    r = subprocess.run([sys.executable, "-m", "eval.closed_loop", "--planner", "gauss", "--n", "8",
                        "--scenarios", str(SHORT[0]), "--out", str(out)],
                       cwd=REPO, env=_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    rec = [json.loads(line) for line in (out / "records.jsonl").read_text().splitlines() if line.strip()]
    assert [x["planner"] for x in rec] == ["GAUSS-8"] and rec[0]["n_cycles"] > 0


# --- lockstep equals the per-scenario loop ----------------------------------------------------------
@pytest.fixture(scope="module")
def gauss():
    """The "gauss" kind in this process: already there when the package is installed (its entry
    point), else registered here for this module's tests."""
    added = "gauss" not in {s.kind for s in planner_specs()}
    if added:
        register(warp_sp_example.spec)
    assert get_spec("gauss") is warp_sp_example.spec
    yield "gauss"
    if added:
        unregister("gauss")


def _lockstep(planner, bundled_scenes, batch, max_cycles):
    got = {}
    Lockstep(planner, batch, max_cycles=max_cycles, progress=False).run(
        [SceneItem(s.scenario_id, (lambda s=s: s)) for s in bundled_scenes], lambda r, s: got.__setitem__(r["scenario_id"], r))
    return got


def _assert_same(ref: dict, got: dict) -> None:
    assert ref.keys() == got.keys()
    for sid, r in ref.items():
        g = got[sid]
        assert g["timing"] == "lockstep"
        for k in r:
            if k in SKIP:
                continue
            if k == "J_total":
                assert abs(r[k] - g[k]) <= 1e-6 * abs(r[k]), (sid, k)
            else:
                assert r[k] == g[k], (sid, k, r[k], g[k])


CYCLES = None  # whole runs: about 2 s per planner for all bundled scenarios
_REF: dict = {}


def _reference(kind, bundled_scenes, cpu_ev):
    """The per-scenario records of ``kind``-8 on every bundled scenario."""
    if kind not in _REF:
        pl = make_planner(kind, 8, cpu_ev, PlannerOptions())
        _REF[kind] = (pl, {s.scenario_id: run_scenario(s, pl, max_cycles=CYCLES) for s in bundled_scenes})
    return _REF[kind]


@pytest.mark.parametrize("kind", ["gauss", "rnd"])
def test_seeded_sampler_lockstep_equals_per_scenario(kind, bundled_scenes, cpu_ev, gauss):
    """Every bundled scenario, 5 slots (slots are refilled, so a slot's sampler copy is reset for
    its next scenario), adaptive boxes and the safety layer: the records are identical, the
    fallback (n_fallback) included."""
    pl, ref = _reference(kind, bundled_scenes, cpu_ev)
    assert sum(r["n_fallback"] for r in ref.values()) > 0  # the fallback grid planned some cycles
    _assert_same(ref, _lockstep(pl, bundled_scenes, 5, CYCLES))


def test_without_slot_copy_lockstep_differs(bundled_scenes, cpu_ev, gauss, monkeypatch):
    """The control of the test above: with one stream shared by the slots (no ``slot_copy``) the
    lockstep runs are not the per-scenario ones."""
    pl, ref = _reference("gauss", bundled_scenes, cpu_ev)
    monkeypatch.delattr(GaussianSampler, "slot_copy")
    got = _lockstep(pl, bundled_scenes, 5, CYCLES)
    assert ref.keys() == got.keys()
    differ = sum(got[k]["executed"] != ref[k]["executed"] for k in ref)
    assert differ >= len(ref) // 2, differ


# --- the sampler ----------------------------------------------------------------------------------
def _ctx(sid: str, v_target: float = 8.0) -> PlanContext:
    return PlanContext(problem=SimpleNamespace(v_target=v_target), step=0, scene=SimpleNamespace(scenario_id=sid))


def _phi(x: float) -> float:
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


@pytest.mark.parametrize("v_target,v0", [(8.0, 5.0), (20.0, 5.0), (20.0, 20.0)])
def test_gaussian_samples_in_the_box_around_the_heuristic(v_target, v0):
    """Samples lie in the scene's box (float32 bounds); each coordinate is Normal(centre, SIGMA)
    clipped: the share at each bound is the normal tail beyond it, and the unclipped ones have the
    centre as median.  v_target 20 with the paper's box (top 14 m/s) puts most speeds at 14;
    a fast start (v0 = 20: box top 25 m/s) keeps them around 20."""
    box = PlannerOptions().box_for(v0)
    n = 20000
    x = GaussianSampler(n, box).propose(_ctx("A", v_target))
    assert x.shape == (n, 3) and x.dtype == np.float32
    lo, hi = box.lower.astype(np.float32), box.upper.astype(np.float32)
    assert (x >= lo).all() and (x <= hi).all()
    centre = (0.0, v_target, 0.5 * (box.t_range[0] + box.t_range[1]))
    for axis in range(3):
        c, s, col = centre[axis], SIGMA[axis], x[:, axis]
        for share, p in (((col == lo[axis]).mean(), _phi((lo[axis] - c) / s)),
                         ((col == hi[axis]).mean(), 1.0 - _phi((hi[axis] - c) / s))):
            assert abs(share - p) <= 5 * math.sqrt(p * (1 - p) / n) + 1e-4, (axis, share, p)
        inner = col[(col > lo[axis]) & (col < hi[axis])]
        if lo[axis] < c < hi[axis]:
            assert abs(np.median(inner) - c) < 0.05 * s, (axis, np.median(inner), c)


def test_gaussian_stream_per_scenario_and_slot():
    """The same seed and scenario give the same draws (a fresh sampler, after ``reset``, and a
    ``slot_copy``); another scenario or seed gives others; a slot copy's draws leave the
    original's stream alone."""
    box = PlannerOptions().box
    a, b = GaussianSampler(16, box), GaussianSampler(16, box)
    first = [a.propose(_ctx("A")) for _ in range(3)]
    assert not np.array_equal(first[0], first[1])  # the stream moves on within a scenario
    for i in range(3):
        assert np.array_equal(b.propose(_ctx("A")), first[i])
    a.reset()
    assert np.array_equal(a.propose(_ctx("A")), first[0])
    a.reset()
    assert not np.array_equal(a.propose(_ctx("B")), first[0])
    assert not np.array_equal(GaussianSampler(16, box, seed=1).propose(_ctx("A")), first[0])
    orig = GaussianSampler(16, box)
    orig.propose(_ctx("A"))
    copy = orig.slot_copy()
    assert (copy.n, copy.box, copy.seed, copy.sigma) == (orig.n, orig.box, orig.seed, orig.sigma)
    assert np.array_equal(copy.propose(_ctx("A")), first[0]) and np.array_equal(copy.propose(_ctx("A")), first[1])
    assert np.array_equal(orig.propose(_ctx("A")), first[1])
    with pytest.raises(ValueError, match="n must be"):
        GaussianSampler(0, box)


def test_training_record_takes_a_plugin_expert(tmp_path):
    """training.record --expert module:object: a user's planner as the expert, in the worker
    processes and in the lockstep recorder alike (the same labels); an unknown kind is one line."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(PLUGIN), os.environ.get("PYTHONPATH", "")]),
           "WARP_CACHE_PATH": os.environ.get("WARP_CACHE_PATH", str(REPO / ".warp_cache"))}
    f = str(REPO / "data" / "scenarios" / "DEU_Flensburg-15_1_T-1.xml.gz")
    common = [sys.executable, "-m", "training.record", "--expert", "warp_sp_example:spec", "--grid", "16",
              "--files", f, "--max-cycles", "8"]
    for out, extra in (("a", ["--workers", "1"]), ("b", ["--lockstep", "1"])):
        p = subprocess.run(common + ["--out", str(tmp_path / out)] + extra, cwd=REPO, env=env, capture_output=True,
                           text=True, timeout=600)
        assert p.returncode == 0, p.stderr[-1500:]
    a, b = (np.load(tmp_path / o / "samples.npz") for o in ("a", "b"))
    assert len(a["label"]) == 8 and np.array_equal(a["label"], b["label"])
    man = json.loads((tmp_path / "a" / "manifest.json").read_text())
    assert man["expert"] == "warp_sp_example:spec" and man["expert_n"] == 16
    bad = subprocess.run([sys.executable, "-m", "training.record", "--expert", "nope", "--files", f, "--out",
                          str(tmp_path / "c")], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "argument --expert: unknown planner 'nope'" in bad.stderr.strip().splitlines()[-1]
