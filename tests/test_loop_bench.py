"""eval.loop_bench: the closed-loop throughput benchmark runs every P on the same scenarios and
cycles, records where and with what it ran, and refuses a bad cache with one line."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BUNDLED = sorted((REPO / "data" / "scenarios").glob("*.xml.gz"))


def test_every_p_runs_the_same_cycles_and_the_json_says_where(tmp_path, capsys):
    pytest.importorskip("commonroad")
    from eval.loop_bench import main
    from warp_sp.scenes.scene_cache import CacheConfig, build_cache
    from warp_sp.sim.closed_loop import run_scenario
    from warp_sp.core.config import RunConfig
    from warp_sp.core.evaluator import BatchEvaluator
    from warp_sp.planners.registry import make_planner
    from warp_sp.scenes.scene_cache import SceneCache
    from eval.sweep import planner_options

    files = [str(p) for p in BUNDLED[:3]]
    build_cache(files, tmp_path / "c", CacheConfig(), progress=False)
    out = tmp_path / "lb.json"
    assert main(["--scene-cache", str(tmp_path / "c"), "--planner", "fop", "--n", "125", "--p", "1,2,8",
                 "--max-cycles", "6", "--threads", "1", "--checks", "kernels,scene", "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert [(r["P"], r["checks"]) for r in d["rows"]] == [(p, m) for p in (1, 2, 8) for m in ("kernels", "scene")]
    assert all("checks" in r["stage_s"] and "safety" in r["stage_s"] for r in d["rows"])
    # the per-scenario loop over the same cached scenes: the cycles every P must have run
    cache = SceneCache(tmp_path / "c")
    cfg = RunConfig()
    planner = make_planner("fop", 125, BatchEvaluator(cfg.evaluator, device="cpu", cpu_threads=1),
                           planner_options({}, None, cfg.box))
    cycles = sum(run_scenario(cache.load(sid), planner, max_cycles=6)["n_cycles"] for sid in cache.ids)
    assert cycles > 0 and {r["problem_cycles"] for r in d["rows"]} == {cycles}
    for r in d["rows"]:
        assert r["wall_s"] > 0 and r["problem_cycles_per_s"] == pytest.approx(r["problem_cycles"] / r["wall_s"])
        assert r["host_loop_s"] == pytest.approx(r["wall_s"] - sum(r["stage_s"].values()))
        assert "evaluate" in r["stage_s"]
    assert d["n_scenarios"] == 3 and d["planner"] == "fop-125" and d["device"] == "cpu"
    for k in ("versions", "commit", "threads", "cpu", "load_average_start"):
        assert k in d
    assert d["threads"]["warp_cpu"] == 1 and d["threads"]["torch_threads"] == 1


def test_a_missing_cache_is_one_line(tmp_path, capsys):
    from eval.loop_bench import main
    assert main(["--scene-cache", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("eval.loop_bench:")


def test_an_unknown_checks_mode_is_one_line(tmp_path, capsys):
    pytest.importorskip("commonroad")
    from eval.loop_bench import main
    from warp_sp.scenes.scene_cache import CacheConfig, build_cache
    build_cache([str(BUNDLED[0])], tmp_path / "c", CacheConfig(), progress=False)
    assert main(["--scene-cache", str(tmp_path / "c"), "--checks", "kernels,shapely"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--checks" in err[0] and "shapely" in err[0], err
