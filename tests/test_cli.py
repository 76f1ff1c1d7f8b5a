"""The command lines: one-line errors with their exit status, fresh outputs, warm-up and thread
counts in the manifest, --config, --plot / --animate, CommonRoad solution export, help texts,
console scripts."""
from __future__ import annotations

import importlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from eval.closed_loop import build_parser as closed_loop_parser
from eval.closed_loop import main as closed_loop_main
from eval.sweep import build_parser as sweep_parser
from eval.sweep import main as sweep_main
from training.record import build_parser as record_parser
from warp_sp.app.cli import (CliError, check_n, fresh_run_dir, merge_scenarios, parse_n_spec, scenario_files,
                         scenario_root, split_names, thread_plan)
from warp_sp.core.config import ConfigError, RunConfig, config_from_dict, config_to_dict, config_to_toml, grid_for, load_config

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "data" / "scenarios"
QUICK = DATA / "CHN_SIND-861_2406_T-2417.xml.gz"  # FOP-125 reaches the goal in ~27 cycles
DT01 = DATA / "DEU_Flensburg-2_1_T-1.xml.gz"  # recorded at dt 0.1 s

pytestmark = pytest.mark.skipif(not QUICK.exists() or not DT01.exists(), reason="bundled scenarios missing")


def _err_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert err, "no error message"
    return err[-1]


def _cli(args, timeout=600, env=None):
    e = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
    return subprocess.run([sys.executable, "-m", *args], cwd=REPO, env=e, capture_output=True, text=True,
                          timeout=timeout)


# ------------------------------------------------------------------------------------------------
# argument types
# ------------------------------------------------------------------------------------------------
def test_grid_sizes_and_n_specs():
    from warp_sp.core.params import is_grid_size
    assert [n for n in range(1, 1100) if is_grid_size(n)] == [k ** 3 for k in range(1, 11)]
    assert is_grid_size(19040) and not is_grid_size(19041) and not is_grid_size(0)
    check_n("sp", 130)  # any N for the CVAE sampler
    with pytest.raises(ValueError, match="130 is not a grid size of fop"):
        check_n("fop", 130)
    assert parse_n_spec("125,1000", ["fop", "sp"]) == {"fop": (125, 1000), "sp": (125, 1000)}
    assert parse_n_spec("fop=125;sp=1,8", ["fop", "sp"]) == {"fop": (125,), "sp": (1, 8)}
    for bad, msg in (("fop=130", "130 is not a grid size of fop"), ("garbage", "'garbage' is not an integer"),
                     ("sp=-5", "must be an integer in 1..1000000, got -5"), ("xx=8", "unknown planner 'xx'"),
                     ("fop=", "no N given for fop")):
        with pytest.raises(ValueError, match=msg):
            parse_n_spec(bad, ["fop", "sp"])


@pytest.mark.parametrize("value, message", [
    ("garbage", "argument --n: 'garbage' is not an integer"),
    ("-5", "argument --n: must be an integer in 1..1000000, got -5"),
    ("130", "argument --n: 130 is not a grid size of fop; allowed: a cube k**3 (125, 216, 343, 512, 729, 1000, ...) "
            "or 19040"),
])
def test_closed_loop_bad_n(value, message, capsys):
    with pytest.raises(SystemExit) as e:
        closed_loop_main(["--planner", "fop", "--n", value])
    assert e.value.code == 2
    assert _err_line(capsys) == f"eval.closed_loop: error: {message}"


@pytest.mark.parametrize("value, message", [
    ("garbage", "argument --n: 'garbage' is not an integer"),
    ("fop=-5", "argument --n: must be an integer in 1..1000000, got -5"),
    ("fop=130", "argument --n: 130 is not a grid size of fop"),
])
def test_sweep_bad_n(value, message, capsys):
    with pytest.raises(SystemExit) as e:
        sweep_main(["--planners", "fop", "--n", value])
    assert e.value.code == 2
    assert _err_line(capsys).startswith(f"eval.sweep: error: {message}")


@pytest.mark.parametrize("args, message", [
    (["--sp-refine", "-1"], "argument --sp-refine: expected an int >= 0, got -1"),
    (["--sp-refine", "x"], "argument --sp-refine: invalid int value: 'x'"),
    (["--sp-temperature", "0"], "argument --sp-temperature: expected a number > 0, got 0.0"),
    (["--sp-fallback-n", "130"], "argument --sp-fallback-n: 130 is not a grid size of fop; allowed: a cube k**3 "
                                 "(125, 216, 343, 512, 729, 1000, ...) or 19040 (0: no fallback)"),
    (["--sp-fallback-n", "-8"], "argument --sp-fallback-n: -8 is out of range 1..1000000 (0: no fallback)"),
])
def test_sweep_bad_sp_options(args, message, capsys):
    with pytest.raises(SystemExit) as e:
        sweep_main(["--planners", "sp", *args])
    assert e.value.code == 2
    assert _err_line(capsys).startswith(f"eval.sweep: error: {message}")


def test_bad_planner_and_limit(capsys):
    with pytest.raises(SystemExit) as e:
        sweep_main(["--planners", "fop,rrt"])
    assert e.value.code == 2 and "argument --planners: unknown planner 'rrt'; choose from fop, fiss, sp" in _err_line(capsys)
    with pytest.raises(SystemExit) as e:
        closed_loop_main(["--limit", "0"])
    assert e.value.code == 2 and "argument --limit: must be an integer >= 1, got 0" in _err_line(capsys)


# ------------------------------------------------------------------------------------------------
# scenarios
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("main, prog", [(closed_loop_main, "eval.closed_loop"), (sweep_main, "eval.sweep")])
def test_bad_scenarios_path(main, prog, capsys):
    rc = main(["--scenarios", "/no/such/path", "--planners" if prog == "eval.sweep" else "--planner", "fop"])
    assert rc == 2
    line = _err_line(capsys)
    assert line == (f"{prog}: error: --scenarios: no such file or folder: /no/such/path; a split name is one of "
                    "train, val, test, train-usable, val-usable, test-usable, train-reachable, val-reachable, "
                    "test-reachable, train-inbox, val-inbox, test-inbox")


def test_split_names_and_call_time_root(tmp_path, monkeypatch):
    assert split_names() == ["train", "val", "test", "train-usable", "val-usable", "test-usable", "train-reachable",
                             "val-reachable", "test-reachable", "train-inbox", "val-inbox", "test-inbox"]
    monkeypatch.setenv("WARP_SP_SCENARIOS", str(tmp_path / "elsewhere"))
    assert scenario_root() == tmp_path / "elsewhere"  # decided when called, not at import
    with pytest.raises(CliError, match=r"--scenarios test: the scenario collection is not at .*elsewhere; set "
                                       r"WARP_SP_SCENARIOS"):
        scenario_files("test")
    (tmp_path / "elsewhere").mkdir()
    files = scenario_files("test", limit=3)
    assert len(files) == 3 and all(Path(f).parent == tmp_path / "elsewhere" for f in files)
    monkeypatch.delenv("WARP_SP_SCENARIOS")
    assert scenario_root() == REPO.parent / "shared" / "scenarios"
    with pytest.raises(CliError, match="no scenario files"):
        scenario_files(str(tmp_path / "elsewhere"))


@pytest.fixture
def bad_folder(tmp_path):
    """An empty file, a truncated gzip, a valid XML that is not CommonRoad, and one good scenario."""
    d = tmp_path / "scen"
    d.mkdir()
    (d / "a_empty.xml.gz").write_bytes(b"")
    raw = DT01.read_bytes()
    (d / "b_truncated.xml.gz").write_bytes(raw[: len(raw) // 2])
    (d / "c_other.xml").write_text('<?xml version="1.0"?><html><body>not a scenario</body></html>')
    return d


def test_closed_loop_unreadable_files(bad_folder, tmp_path, capsys):
    out = tmp_path / "run"
    rc = closed_loop_main(["--scenarios", str(bad_folder), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 3  # every scenario skipped
    for name, why in (("a_empty.xml.gz", "cannot parse CommonRoad XML"), ("b_truncated.xml.gz", "corrupt gzip data"),
                      ("c_other.xml", "cannot parse CommonRoad XML")):
        lines = [ln for ln in err.splitlines() if ln.startswith(f"skipped {bad_folder / name}: ")]
        assert len(lines) == 1 and why in lines[0], err
    assert "no scenario succeeded" in err and "Traceback" not in err
    recs = [json.loads(ln) for ln in (out / "records.jsonl").read_text().splitlines()]
    assert len(recs) == 3 and all(r["skipped"] for r in recs)
    man = json.loads((out / "manifest.json").read_text())
    assert man["status"] == "finished" and man["counts"]["skipped"] == 3 and len(man["skipped"]) == 3


def test_sweep_goes_on_after_bad_files(bad_folder, tmp_path, capsys):
    shutil.copy(QUICK, bad_folder / QUICK.name)
    out = tmp_path / "run"
    rc = sweep_main(["--scenarios", str(bad_folder), "--planners", "fop", "--n", "125", "--workers", "1",
                     "--out", str(out), "--no-figures"])
    cap = capsys.readouterr()
    assert rc == 0
    assert sum(1 for ln in cap.err.splitlines() if ln.startswith("skipped ")) == 3
    assert "4 scenario runs: 1 succeeded, 0 failed, 3 skipped (3 unreadable files)" in cap.out
    man = json.loads((out / "manifest.json").read_text())
    assert man["counts"] == {"runs": 4, "succeeded": 1, "failed": 0, "skipped": 3, "files_skipped": 3}


# ------------------------------------------------------------------------------------------------
# device, checkpoint
# ------------------------------------------------------------------------------------------------
def test_device_errors(capsys):
    import warp as wp

    from warp_sp.app.cli import init_warp_quietly
    init_warp_quietly()
    assert closed_loop_main(["--device", "gpu0"]) == 2
    assert _err_line(capsys) == "eval.closed_loop: error: --device: expected cpu, cuda or cuda:<index>, got 'gpu0'"
    if wp.is_cuda_available():
        pytest.skip("this machine has CUDA")
    assert closed_loop_main(["--device", "cuda:0"]) == 2
    assert _err_line(capsys) == "eval.closed_loop: error: --device cuda:0: CUDA is not available here (warp sees: cpu)"
    assert sweep_main(["--device", "cuda", "--planners", "fop"]) == 2
    assert _err_line(capsys) == "eval.sweep: error: --device cuda: CUDA is not available here (warp sees: cpu)"


def test_random_file_as_checkpoint(tmp_path, capsys):
    bad = tmp_path / "random.pt"
    bad.write_bytes(np.random.default_rng(0).bytes(4096))
    assert closed_loop_main(["--planner", "sp", "--n", "8", "--checkpoint", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"eval.closed_loop: error: --checkpoint: not a warp_sp checkpoint: {bad} (")
    assert len(err[0]) < 300  # not torch's advice about weights_only
    assert sweep_main(["--planners", "sp", "--n", "8", "--checkpoint", str(tmp_path / "none.pt")]) == 2
    assert _err_line(capsys) == f"eval.sweep: error: --checkpoint: no such file: {tmp_path / 'none.pt'}"


def test_one_line_without_traceback_in_a_fresh_process():
    r = _cli(["eval.closed_loop", "--scenarios", "/no/such/path"])
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == ["eval.closed_loop: error: --scenarios: no such file or folder: /no/such/"
                                             "path; a split name is one of train, val, test, train-usable, val-usable, "
                                             "test-usable, train-reachable, val-reachable, test-reachable, "
                                             "train-inbox, val-inbox, test-inbox"]


# ------------------------------------------------------------------------------------------------
# fresh outputs, resume, manifest
# ------------------------------------------------------------------------------------------------
def test_closed_loop_twice_needs_resume(tmp_path, capsys):
    out = tmp_path / "run"
    args = ["--scenarios", str(QUICK), "--out", str(out)]
    assert closed_loop_main(args) == 0
    assert "FOP-125: 1/1 succeeded" in capsys.readouterr().out
    assert closed_loop_main(args) == 2
    assert _err_line(capsys) == (f"eval.closed_loop: error: --out: {out} already holds results; pass --resume to "
                                 f"continue it or choose another --out")
    assert closed_loop_main(args + ["--resume"]) == 0
    assert "FOP-125: 1/1 succeeded" in capsys.readouterr().out  # one scenario, counted once
    assert len((out / "records.jsonl").read_text().splitlines()) == 1
    man = json.loads((out / "manifest.json").read_text())
    assert man["status"] == "finished" and len(man["earlier_runs"]) == 1


def test_fresh_run_dir_default_is_new_per_run(tmp_path):
    default = tmp_path / "results" / "2026-01-01_fop-125"
    holds = lambda d: (d / "records.jsonl").exists()  # noqa: E731
    first = fresh_run_dir(None, default, False, holds)
    assert first == default
    first.mkdir(parents=True)
    (first / "records.jsonl").write_text("{}\n")
    second = fresh_run_dir(None, default, False, holds)
    assert second != first and second.name.startswith(default.name + "_")
    assert fresh_run_dir(None, default, True, holds) == default  # --resume continues the default one
    assert merge_scenarios(["a", "b"], ["b", "c"]) == ["a", "b", "c"]


def test_sweep_resume_merges_scenarios_and_writes_figures_into_the_run(tmp_path):
    out = tmp_path / "run"
    repo_figs = sorted((REPO / "figures").glob("*")) if (REPO / "figures").exists() else []
    base = ["--planners", "fop", "--n", "125", "--workers", "1", "--out", str(out)]
    assert sweep_main(["--scenarios", str(QUICK), "--no-figures"] + base) == 0
    man1 = json.loads((out / "manifest.json").read_text())
    assert man1["scenarios"] == [QUICK.name] and man1["status"] == "finished"
    other = DATA / "CHN_SIND-863_1579_T-1654.xml.gz"
    assert sweep_main(["--scenarios", str(other), "--resume"] + base) == 0
    man = json.loads((out / "manifest.json").read_text())
    assert man["scenarios"] == [QUICK.name, other.name]
    assert man["status"] == "finished" and man["earlier_runs"][0]["status"] == "finished"
    assert len(man["warmup"]) == 1 and man["warmup"][0]["planner"] == "FOP-125"
    assert man["threads"]["torch"] == 1 and man["threads"]["warp_cpu"] >= 1
    assert (out / "figures" / "cost_vs_runtime.png").exists() and (out / "figures" / "qualitative.png").exists()
    assert (sorted((REPO / "figures").glob("*")) if (REPO / "figures").exists() else []) == repo_figs


def test_sweep_failure_is_marked_in_the_manifest(tmp_path, monkeypatch):
    import eval.sweep as sweep

    def boom(job):
        raise RuntimeError("planner exploded")

    monkeypatch.setattr(sweep, "_job", boom)
    out = tmp_path / "run"
    with pytest.raises(RuntimeError):
        sweep_main(["--scenarios", str(QUICK), "--planners", "fop", "--n", "125", "--workers", "1", "--out", str(out),
                    "--no-figures"])
    man = json.loads((out / "manifest.json").read_text())
    assert man["status"] == "failed" and "planner exploded" in man["error"]


def test_resume_with_other_settings_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    base = ["--scenarios", str(QUICK), "--planners", "fop", "--n", "125", "--workers", "1", "--out", str(out),
            "--no-figures"]
    assert sweep_main(base) == 0
    f = tmp_path / "c.toml"
    f.write_text("[weights]\nw_j = 1.0\n")
    assert sweep_main(base + ["--resume", "--config", str(f)]) == 2
    assert _err_line(capsys) == (f"eval.sweep: error: --config: the run in {out} used other settings; resume it with "
                                 f"the same --config or start another --out")


def test_figures_cli_errors(tmp_path, capsys):
    from eval.figures import main as figures_main
    assert figures_main([str(tmp_path / "none")]) == 2
    assert _err_line(capsys) == f"eval.figures: error: run_dir: no such folder: {tmp_path / 'none'}"
    assert figures_main([str(tmp_path)]) == 2
    assert "has no table.json" in _err_line(capsys)


def test_manifest_versions_are_real():
    from importlib import metadata

    from warp_sp.app.meta import RESULT_DEPENDENCIES, versions
    v = versions()
    for dist, module in RESULT_DEPENDENCIES:
        if dist == "opencv-python-headless" and v[dist] is not None:
            continue
        assert v[dist] == metadata.version(dist), dist
    import warp
    assert v["warp-lang"] == warp.config.version
    assert "?" not in v.values()


# ------------------------------------------------------------------------------------------------
# honest timings: warm-up before the first timed cycle
# ------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_first_timed_cycle_is_no_outlier(tmp_path):
    """A fresh process on a cold kernel cache (the Warp compile has to happen, as on a fresh
    clone) running every planner on two bundled scenarios: the kernels are compiled once, in the
    parent, before any worker starts (and it says so); no scenario's first timed cycle may exceed
    100x its median cycle (it was ~10000x when the compile landed in it: seconds against
    sub-millisecond cycles), and every planner's warm-up is in the manifest.  The margin is wide
    because FISS+'s first call is a cold search (2-3x its warm calls) and a shared machine adds
    milliseconds of scheduling noise to 0.6 ms cycles (20x failed once that way, at 12.99 ms
    against a 0.64 ms median, while a sweep shared the 2 cores)."""
    out = tmp_path / "run"
    r = _cli(["eval.sweep", "--scenarios", str(DATA), "--limit", "2", "--planners", "fop,fiss,sp", "--n",
              "fop=125;fiss=125;sp=8", "--workers", "1", "--out", str(out), "--no-figures"],
             env={"WARP_CACHE_PATH": str(tmp_path / "cold_kernel_cache")})
    assert r.returncode == 0, r.stderr[-2000:]
    # compiled once, in the parent, and said so (a warm cache says nothing)
    assert r.stderr.count("compiling Warp kernels for cpu") == 1 and "compiled Warp kernels in" in r.stderr
    from warp_sp.app.results import load_run
    run = load_run(out)
    assert set(run) == {("fop", 125), ("fiss", 125), ("sp", 8)}
    for key, recs in run.items():
        for rec in recs:
            c = np.asarray(rec["cycle_times_ms"], float)
            assert len(c) >= 5, (key, rec["scenario_id"])
            assert c[0] <= 100 * np.median(c), (key, rec["scenario_id"], c[:5], np.median(c))
    man = json.loads((out / "manifest.json").read_text())
    assert sorted(w["planner"] for w in man["warmup"]) == ["FISS+-125", "FOP-125", "SP-8"]
    assert all(w["warmup_s"] > 0 for w in man["warmup"])
    assert man["threads"] == {"torch": 1, "warp_cpu": 2 if len(os.sched_getaffinity(0)) >= 2 else 1, "processes": 1}
    assert all(w["threads"]["torch_threads"] == 1 and w["threads"]["opencv_threads"] == 1 for w in man["warmup"])
    import hashlib
    assert man["checkpoint"] == "warp_sp/assets/sp_default.pt"  # no machine path for the checkout's files
    assert man["checkpoint_sha256"] == hashlib.sha256((REPO / man["checkpoint"]).read_bytes()).hexdigest()
    # the Warp banner and CUDA driver warning are silenced by default
    assert "Warp CUDA warning" not in r.stderr and "initialized:" not in r.stdout + r.stderr
    assert "Module kernels.frenet" not in r.stdout + r.stderr


@pytest.mark.slow
def test_verbose_brings_warp_messages_back(tmp_path):
    r = _cli(["eval.closed_loop", "--scenarios", str(QUICK), "--max-cycles", "2", "--out", str(tmp_path / "v"),
              "--verbose"])
    assert "initialized:" in r.stdout + r.stderr  # Warp's start-up banner
    assert "Warp CUDA warning" in r.stderr or __import__("warp").is_cuda_available()


# ------------------------------------------------------------------------------------------------
# --config
# ------------------------------------------------------------------------------------------------
def test_config_file_round_trip(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[weights]\nw_d = 0.0\nw_t = 2\n[vehicle]\na_max = 8.0\nn_discs = 2\n"
                 "[evaluator]\ncheck_curvature = false\n[sampling]\nd_range = [-1.0, 1.0]\n")
    cfg = load_config(f)
    assert cfg.weights.w_d == 0.0 and cfg.weights.w_t == 2.0 and cfg.weights.w_a == 10.0  # others default
    assert cfg.vehicle.a_max == 8.0 and cfg.vehicle.n_discs == 2 and not cfg.evaluator.check_curvature
    assert cfg.box.d_range == (-1.0, 1.0) and cfg.box.v_range == (0.0, 14.0)
    g = grid_for(125, cfg.box)
    c = g.candidates()
    assert c[:, 0].min() == -1.0 and c[:, 0].max() == 1.0 and g.size == 125
    # back and forth: the manifest's dict and the TOML text give the same settings
    assert config_from_dict(config_to_dict(cfg), source=str(f)) == cfg
    f2 = tmp_path / "back.toml"
    f2.write_text(config_to_toml(cfg))
    assert load_config(f2).evaluator == cfg.evaluator and load_config(f2).box == cfg.box
    assert config_to_dict(RunConfig())["weights"]["w_d"] == 100.0


@pytest.mark.parametrize("text, message", [
    ("[weights]\nw_x = 1.0\n", r"\[weights\] unknown key 'w_x' \(known: w_v, w_a"),
    ("[weight]\nw_d = 1.0\n", r"unknown section \[weight\]"),
    ("[weights]\nw_d = -1.0\n", "CostWeights: weights must be >= 0"),
    ("[weights]\nw_d = 'high'\n", r"\[weights\] w_d must be a number, got 'high'"),
    ("[sampling]\nt_range = [3.0, 9.0]\n", r"t_range upper end 9.0 s exceeds \[evaluator\] max_horizon 5.0 s"),
    ("[weights\n", "not valid TOML"),
])
def test_config_errors_name_file_and_key(tmp_path, text, message):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=message) as e:
        load_config(f)
    assert str(f) in str(e.value)


def test_config_reaches_planner_executed_cost_and_manifest(tmp_path, capsys):
    f = tmp_path / "c.toml"
    f.write_text("[weights]\nw_d = 0.0\n[sampling]\nd_range = [-1.0, 1.0]\n")
    runs = {}
    for name, extra in (("default", []), ("config", ["--config", str(f)])):
        out = tmp_path / name
        assert closed_loop_main(["--scenarios", str(QUICK), "--out", str(out), "--max-cycles", "10"] + extra) in (0, 3)
        runs[name] = (json.loads((out / "records.jsonl").read_text().splitlines()[0]),
                      json.loads((out / "manifest.json").read_text()))
    rec0, man0 = runs["default"]
    rec1, man1 = runs["config"]
    assert man0["config"]["weights"]["w_d"] == 100.0 and man1["config"]["weights"]["w_d"] == 0.0
    assert man1["config"]["sampling"]["d_range"] == [-1.0, 1.0] and man1["config"]["source"] == str(f)
    assert rec0["J_terms"]["obstacle"] > 0 and rec1["J_terms"]["obstacle"] == 0.0  # the executed cost's weights
    assert closed_loop_main(["--config", str(tmp_path / "nope.toml")]) == 2
    assert _err_line(capsys) == f"eval.closed_loop: error: --config: no such file: {tmp_path / 'nope.toml'}"


def test_make_planner_uses_the_box():
    from warp_sp.core.evaluator import BatchEvaluator
    from warp_sp.planners.registry import PlannerOptions, make_planner
    cfg = config_from_dict({"sampling": {"d_range": [-0.5, 0.5], "v_range": [2.0, 10.0]}})
    ev = BatchEvaluator(cfg.evaluator, device="cpu", cpu_threads=1)
    def sampling(p, v0=0.0):  # through the safety layer and the per-scene box
        return p.inner._planner(p.inner.options.box_for(v0))

    fop = make_planner("fop", 216, ev, PlannerOptions(box=cfg.box))
    c = sampling(fop).sampler.candidates
    assert len(c) == 216 and c[:, 0].min() == -0.5 and c[:, 1].max() == 10.0 and c[:, 2].max() == 5.0
    sp = make_planner("sp", 4, ev, PlannerOptions(box=cfg.box))
    assert sampling(sp).fallback.grid.d_range == (-0.5, 0.5) and sampling(sp).fallback.grid.size == 125
    assert thread_plan(None, 3) == {"torch": 1, "warp_cpu": 1} and thread_plan(4, 1) == {"torch": 4, "warp_cpu": 4}


# ------------------------------------------------------------------------------------------------
# --plot, --animate, --export-solution
# ------------------------------------------------------------------------------------------------
def test_recorder_keeps_each_cycles_candidates():
    from warp_sp.planners.registry import make_planner
    from warp_sp.sim.closed_loop import run_scenario
    from warp_sp.core.evaluator import BatchEvaluator
    from warp_sp.scenes.scenario import build_scene
    from warp_sp.app.viz import CycleRecorder, EvaluatorTap, candidate_paths, reason_name

    scene = build_scene(QUICK)
    ev = BatchEvaluator(device="cpu", cpu_threads=1)
    tap = EvaluatorTap(ev)
    rec = CycleRecorder(make_planner("fop", 125, tap), tap)
    r = run_scenario(scene, rec, max_cycles=6)
    cycles = rec.trace.cycles
    assert len(cycles) == len(r["cycle_times_ms"]) == 6
    for k, cy in enumerate(cycles):
        assert cy.step == scene.t_start + k and cy.candidates.shape == (125, 3)
        assert np.array_equal(np.isfinite(cy.cost), cy.reasons == 0)  # feasible <=> no rejection bit
        assert cy.success and cy.cost_chosen == pytest.approx(float(cy.cost.min()))
        # the chosen plan is the cheapest candidate's trajectory
        best = int(np.argmin(cy.cost))
        paths, idx = candidate_paths(ev, cy)
        assert len(paths) == 125
        np.testing.assert_allclose(paths[best], cy.plan[:, [1, 2]], atol=1e-4)
        np.testing.assert_allclose(cy.pose[:2], r["executed"][k][1:3], atol=1e-4)
    assert {reason_name(m) for m in (0, 1, 16, 24, 48)} == {"feasible", "speed", "collision", "off_path"}


def test_plot_animate_export(tmp_path, capsys):
    import matplotlib.image as mpimg
    from PIL import Image

    from warp_sp.app.export import read_solution
    from warp_sp.scenes.scenario import build_scene

    out, sol_dir = tmp_path / "run", tmp_path / "solutions"
    rc = closed_loop_main(["--scenarios", str(DT01), "--out", str(out), "--max-cycles", "6", "--plot", "--animate",
                           "--export-solution", str(sol_dir)])
    assert rc in (0, 3)  # a 6-cycle cap is a timeout unless the goal came first
    sid = "DEU_Flensburg-2_1_T-1"
    img = mpimg.imread(out / "plots" / f"{sid}.png")
    assert img.ndim == 3 and img.shape[1] > 1000
    with Image.open(out / "plots" / f"{sid}.gif") as gif:
        assert gif.n_frames == 6
    rec = json.loads((out / "records.jsonl").read_text().splitlines()[0])
    assert json.loads((out / "manifest.json").read_text())["recording_candidates"] is True
    files = list(sol_dir.glob("*.xml"))
    assert len(files) == 1 and sid in files[0].name
    sol = read_solution(files[0])
    scene = build_scene(DT01)
    pps = sol.planning_problem_solutions[0]
    assert str(sol.scenario_id) == str(scene.scenario.scenario_id)
    assert pps.planning_problem_id == scene.planning_problem.planning_problem_id
    states = pps.trajectory.state_list
    ex = np.asarray(rec["executed"], float)
    assert len(states) == len(ex)  # dt 0.1 s: one solution state per executed step
    for st, e in zip(states, ex):
        assert st.time_step == int(e[0])
        np.testing.assert_allclose(st.position, e[1:3], atol=1e-4)
        assert np.hypot(st.velocity, st.velocity_y) == pytest.approx(e[4], abs=1e-4)
        assert np.arctan2(st.velocity_y, st.velocity) == pytest.approx(e[3], abs=1e-3) or e[4] < 1e-3


def test_solution_states_resample_to_the_file_step():
    """A scene recorded at 0.5 s: solution states every 5 executed steps (hand-computed)."""
    from types import SimpleNamespace

    from warp_sp.app.export import solution_states
    init = SimpleNamespace(time_step=0)
    scene = SimpleNamespace(dt=0.1, dt_source=0.5, planning_problem=SimpleNamespace(initial_state=init))
    ex = [[k, 2.0 * k, 1.0, 0.0, 5.0, 0, 0] for k in range(12)]  # x = 2 k, heading 0, v = 5
    rows = solution_states({"executed": ex}, scene)
    assert [r[0] for r in rows] == [0, 1, 2]
    assert [r[1] for r in rows] == [0.0, 10.0, 20.0] and all(r[3] == 5.0 and r[4] == 0.0 for r in rows)


def test_animate_mp4_without_ffmpeg(capsys, monkeypatch):
    from matplotlib import animation
    monkeypatch.setattr(animation.writers, "is_available", lambda name: False)
    assert closed_loop_main(["--animate", "mp4"]) == 2
    assert _err_line(capsys) == "eval.closed_loop: error: --animate mp4: ffmpeg is not on the PATH; use --animate (gif)"


# ------------------------------------------------------------------------------------------------
# help and console scripts
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("parser", [sweep_parser, closed_loop_parser, record_parser])
def test_every_flag_has_help_and_the_shared_flags_exist(parser):
    ap = parser()
    opts = {s for a in ap._actions for s in a.option_strings}
    assert {"--device", "--threads", "--resume", "--config", "--verbose", "--out", "--scenarios"} <= opts
    for a in ap._actions:
        assert a.help and len(a.help) > 8, a.option_strings
    assert "default: None" not in ap.format_help()


def test_console_scripts_point_at_mains(tmp_path):
    import tomllib

    from warp_sp.app import programs
    proj = tomllib.loads((REPO / "pyproject.toml").read_text())
    scripts = proj["project"]["scripts"]
    assert set(scripts) == set(programs.PROGRAMS)
    for name, target in scripts.items():
        mod, fn = target.split(":")
        assert getattr(importlib.import_module(mod), fn).__name__ == name.replace("-", "_")
        assert callable(importlib.import_module(programs.PROGRAMS[name]).main), name
    # generic program folders are not installed packages
    assert proj["tool"]["setuptools"]["packages"]["find"]["include"] == ["warp_sp*", "kernels*"]
    # a console script runs the checkout's program from any folder
    code = "import sys; from warp_sp.app.programs import sweep_entry; sys.argv = ['warp-sp-sweep', '--help']; sweep_entry()"
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert r.returncode == 0 and r.stdout.startswith("usage: eval.sweep"), r.stderr[-500:]


def test_cost_presets_and_overrides(tmp_path):
    from warp_sp.core.config import ConfigError, RunConfig, load_config
    from warp_sp.core.params import PAPER_WEIGHTS, PLANNING_WEIGHTS, CostWeights
    assert RunConfig().weights == PLANNING_WEIGHTS == load_config(None).weights
    assert load_config(None, cost="paper").weights == PAPER_WEIGHTS == CostWeights(w_v=0.1, t_tail=0.0)
    assert PLANNING_WEIGHTS.w_v == 1.0 and PLANNING_WEIGHTS.t_tail == 5.0 and PAPER_WEIGHTS.t_tail == 0.0
    f = tmp_path / "c.toml"
    f.write_text("[weights]\nw_d = 50.0\n")
    ours, paper = load_config(f), load_config(f, cost="paper")
    assert ours.weights.w_d == paper.weights.w_d == 50.0
    assert (ours.weights.w_v, ours.weights.t_tail) == (1.0, 5.0) and (paper.weights.w_v, paper.weights.t_tail) == (0.1, 0.0)
    with pytest.raises(ConfigError, match="--cost"):
        load_config(None, cost="cheap")


def test_sweep_refuses_a_stale_scene_cache_in_one_line(tmp_path, capsys):
    """A cache written by other scene code: one line naming the folder, exit 2, no traceback."""
    import json as _json
    from eval.sweep import main
    (tmp_path / "index.json").write_text(_json.dumps({"format": 2, "code_key": "0000000000000000", "entries": {}}))
    rc = main(["--scenarios", "test", "--scene-cache", str(tmp_path), "--planners", "fop", "--n", "125",
               "--out", str(tmp_path / "out"), "--no-figures"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and str(tmp_path) in err[0] and "Traceback" not in err[0]


def test_sweep_sp_fallback_n_reaches_the_planner():
    """--sp-fallback-n sets SP's fallback grid (PlannerOptions.fallback_n; 0: none)."""
    from eval.sweep import planner_options
    from warp_sp.core.evaluator import BatchEvaluator
    from warp_sp.planners.registry import make_planner

    ev = BatchEvaluator(device="cpu", cpu_threads=1)
    for n_fb in (216, 0):
        opts = planner_options({"sp_fallback_n": n_fb}, None)
        assert opts.fallback_n == n_fb
        inner = make_planner("sp", 8, ev, opts).inner  # the safety layer wraps one planner per box
        fb = inner._planner(opts.box).fallback
        assert (fb is None) if n_fb == 0 else (len(fb.candidates) == n_fb)
    assert planner_options({}, None).fallback_n == 125  # the paper's FOP-125
