"""eval.bench smoke test: the quick subset runs on the CPU and writes a well-formed JSON.

Not a timing test: only structure and positivity of the timings are checked."""
import json

import pytest

from eval import bench


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "tmp"
    res = bench.main(["--quick", "--repeats", "2", "--no-peer", "--no-fiss", "--devices", "cpu", "--targets",
                       "--out", str(out)])
    return res, json.loads(open(res["out"]).read())


def test_json_written_and_matches_return(result):
    res, js = result
    assert js["schema"] == bench.SCHEMA
    assert len(js["rows"]) == len(res["rows"])


def test_metadata_recorded(result):
    _, js = result
    assert js["devices"]["cpu"]["name"]
    for k in ("python", "numpy", "warp", "torch"):
        assert js["versions"][k]
    assert "commit" in js["git"] and "dirty" in js["git"]
    assert js["git"]["commit"] is None or len(js["git"]["commit"]) == 40
    assert js["date"] and "loadavg_start" in js["host"]
    assert {t["name"] for t in js["targets"]} == {t[0] for t in bench.TARGETS}  # with --targets


def test_report_is_quiet_and_explains_its_columns(tmp_path, capsys):
    """Without --targets no MET / NOT met lines, without --verbose no Warp banner; the legend is
    printed, and --help documents every flag and the columns."""
    bench.main(["--quick", "--repeats", "2", "--no-peer", "--no-fiss", "--no-batch", "--no-plan", "--no-cycle",
                "--devices", "cpu", "--modes", "grid", "--inputs", "numpy", "--out", str(tmp_path / "b.json")])
    out = capsys.readouterr().out
    assert "targets:" not in out and "NOT met" not in out and "Warp " not in out and "columns:" in out
    ap = bench.build_parser()
    text = ap.format_help()
    assert "columns:" in text and "Rows (``kind``)" in text
    for a in ap._actions:  # every flag documented
        assert a.help and (a.help == "==SUPPRESS==" or len(a.help) > 8), a.option_strings


def test_peer_summary_counts_both_ways():
    rows = [{"kind": "plan", "device": "cpu", "planner": "FOP-125", "n": 125, "obstacles": 0, "median_ms": 0.5},
            {"kind": "peer", "planner": "fop", "n": 125, "obstacles": 0, "median_ms": 0.25, "threads": 1},
            {"kind": "fiss", "device": "cpu", "planner": "FISS+-125", "variant": "cold", "n": 125, "obstacles": 20,
             "median_ms": 0.4},
            {"kind": "peer", "planner": "fiss_plus", "variant": "cold", "n": 125, "obstacles": 20, "median_ms": 0.6,
             "threads": 1}]
    lines = bench.peer_summary(rows)
    assert "C++ faster" in lines[0] and "ours faster" in lines[1]
    assert lines[-1].strip().startswith("the C++ peer was faster in 1 of 2")


def test_eval_rows_for_each_case(result):
    _, js = result
    rows = [r for r in js["rows"] if r["kind"] == "eval"]
    got = {(r["mode"], r["input"], r["n"], r["obstacles"]) for r in rows}
    want = {(m, i, n, o) for m in ("grid", "random") for i in ("numpy", "torch") for n in bench.QUICK_N
            for o in bench.QUICK_OBS}
    assert got == want
    for r in rows:
        assert r["device"] == "cpu" and r["repeats"] == 2
        assert r["median_ms"] > 0 and r["p95_ms"] > 0 and r["mean_ms"] > 0
        assert r["p95_ms"] >= r["median_ms"] - 1e-9
        assert r["cand_steps"] >= r["n"] * 30  # T >= 3 s at dt = 0.1 s
        assert r["mcand_steps_per_s"] > 0


def test_batch_and_plan_rows(result):
    _, js = result
    batch = [r for r in js["rows"] if r["kind"] == "batch"]
    assert {r["problems"] for r in batch} == {1, 2}
    for r in batch:
        assert r["median_ms"] > 0 and r["p95_ms"] > 0 and r["n"] == 125
        assert r["cand_steps"] >= r["problems"] * r["n"] * 30
    plan = [r for r in js["rows"] if r["kind"] == "plan"]
    assert {r["obstacles"] for r in plan} == set(bench.QUICK_OBS)
    assert all(r["median_ms"] > 0 and r["generated"] == 125 for r in plan)
    assert not [r for r in js["rows"] if r["kind"] == "peer"]


def test_scene_obstacles_nested_and_deterministic():
    a = bench.make_scene(20).obstacles
    b = bench.make_scene(5).obstacles
    assert a.n_obstacles == 20 and b.n_obstacles == 5 and a.n_steps >= 100
    assert (a.center[:, :5] == b.center).all()
    lanes = set(a.center[0, :, 1].round(3))
    assert lanes == {0.0, 3.5, -3.5}
    assert (a.center[0, :, 0] > 10).any() and (a.center[0, :, 0] < 10).any()  # ahead and behind the ego


def test_lean_and_cycle_rows(result):
    _, js = result
    lean = [r for r in js["rows"] if r["kind"] == "lean"]
    assert sorted(r["n"] for r in lean) == sorted(bench.LEAN_N)
    cycle = [r for r in js["rows"] if r["kind"] == "cycle"]
    assert {r["obstacles"] for r in cycle} == set(bench.QUICK_OBS)
    for r in lean + cycle:
        assert r["exec"] == "eager" and r["median_ms"] > 0 and r["p95_ms"] >= r["median_ms"] - 1e-9
    assert all(r["plan_steps"] >= 30 and r["best"] >= 0 for r in cycle)  # the chosen plan came back
    assert js["timing"]["cpu_threads"] >= 1
    assert {r.get("exec") for r in js["rows"] if r["kind"] in ("eval", "batch")} == {"eager"}  # no graph on CPU


def test_fiss_pair_rows(tmp_path):
    """--fiss-pair: our FISS+ and the C++ fiss_plus interleaved, one row per grid and variant, with
    both medians and the per-pair ratio (where the peer is installed, as in CI)."""
    from eval import peer
    if not peer.peer_available():
        pytest.skip("needs the C++ FISS+ peer fiss-planner: install .[dev]")
    res = bench.main(["--devices", "cpu", "--n", "1", "--obstacles", "5", "--modes", "grid", "--inputs", "numpy",
                      "--repeats", "4", "--no-batch", "--no-plan", "--no-cycle", "--lean-n", "1", "--peer-n", "125",
                      "--peer-kinds", "fiss_plus", "--cpu-threads", "1", "--fiss-pair", "--out", str(tmp_path / "b")])
    pairs = [r for r in res["rows"] if r["kind"] == "pair"]
    assert [(r["n"], r["variant"]) for r in pairs] == [(125, "warm"), (125, "cold")]
    for r in pairs:
        assert r["repeats"] == 4 and r["median_ms"] > 0 and r["peer_median_ms"] > 0 and r["success"]
        assert r["ratio_median"] > 0 and 0.0 <= r["ours_faster_share"] <= 1.0
    # cold: every call starts without history, so it generates at least as many cells as warm
    assert pairs[1]["generated"] >= pairs[0]["generated"]
