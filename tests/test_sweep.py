"""The N-table sweep: table structure on 2 bundled scenarios, and kill-and-resume."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from eval.sweep import load_run, main as sweep_main, summarize
from warp_sp.planners.cvae import CVAE, CVAEConfig, save_checkpoint

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    torch.manual_seed(0)
    p = tmp_path_factory.mktemp("ck") / "tiny.pt"
    save_checkpoint(p, CVAE(CVAEConfig(width_mult=0.125)), fp16=True)
    return p


def test_sweep_table_structure(tmp_path, ckpt):
    out = tmp_path / "run"
    rc = sweep_main(["--scenarios", str(REPO / "data" / "scenarios"), "--limit", "2", "--planners", "fop,fiss,sp",
                     "--n", "fop=125;fiss=125;sp=1,8", "--workers", "1", "--checkpoint", str(ckpt),
                     "--out", str(out), "--no-figures"])
    assert rc == 0
    table = json.loads((out / "table.json").read_text())
    cells = {(r["planner"], r["N"]) for r in table["rows"]}
    assert cells == {("FOP", 125), ("FISS+", 125), ("SP", 1), ("SP", 8)}
    run = load_run(out)
    # J_bar uses exactly the scenarios every planner/N completed
    common = set(table["common_ids"])
    for (kind, n), recs in run.items():
        assert len(recs) == 2
        ok = {r["scenario_id"] for r in recs if r.get("success")}
        assert common <= ok
    for r in table["rows"]:
        recs = run[(r["kind"], r["N"])]
        js = [x["J_total"] for x in recs if x["scenario_id"] in common]
        if js:
            assert r["J_bar"] == pytest.approx(sum(js) / len(js))
        assert 0.0 <= r["N_fail"] <= 1.0 and r["t_mean_ms"] > 0
        if r["planner"] == "SP":
            assert 0.0 <= r["p_B"] <= 1.0
        else:
            assert r["p_B"] is None
    md = (out / "table.md").read_text()
    assert "J̄" in md and "p_B" in md and "N_fail" in md
    assert (out / "table.csv").exists() and (out / "manifest.json").exists()
    man = json.loads((out / "manifest.json").read_text())
    assert man["commit"] and man["versions"]["warp-lang"] and man["device"] == "cpu"


@pytest.mark.slow
def test_sweep_kill_and_resume(tmp_path):
    out = tmp_path / "run"
    args = [sys.executable, "-m", "eval.sweep", "--scenarios", str(REPO / "data" / "scenarios"), "--limit", "3",
            "--planners", "fop", "--n", "125,216", "--workers", "1", "--out", str(out), "--no-figures"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(args, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rec = out / "records"
    t0 = time.time()
    while time.time() - t0 < 240:
        n = sum(len([l for l in open(f) if l.strip()]) for f in rec.glob("*.jsonl")) if rec.exists() else 0
        if n >= 1:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    first = sum(len([l for l in open(f) if l.strip()]) for f in rec.glob("*.jsonl"))
    assert 1 <= first < 6, "the kill should land mid-sweep"
    rc = subprocess.run(args + ["--resume"], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert rc.returncode == 0, rc.stderr[-2000:]
    run = load_run(out)
    assert set(run) == {("fop", 125), ("fop", 216)}
    for recs in run.values():
        ids = [r["scenario_id"] for r in recs]
        assert len(ids) == 3 and len(set(ids)) == 3  # none lost, none duplicated
    assert summarize(run)["rows"]


def test_p_b_of_lockstep_records_counts_executed_cycles():
    """Lockstep records carry no per-problem cycle times; p_B then divides by the executed cycles,
    and equals the per-scenario value for the same fallbacks and cycles."""
    from eval.sweep import _row
    base = {"scenario_id": "a", "success": True, "reason": "goal_reached", "J_total": 1.0, "goal_reachable": True,
            "n_layers": {}, "mean_plan_cost": 1.0}
    lock = [dict(base, scenario_id="a", n_cycles=30, n_fallback=3, cycle_times_ms=[]),
            dict(base, scenario_id="b", n_cycles=10, n_fallback=1, cycle_times_ms=[])]
    per = [dict(r, cycle_times_ms=[1.0] * r["n_cycles"]) for r in lock]
    assert _row("sp", 64, lock, {"a", "b"})["p_B"] == pytest.approx(4 / 40)
    assert _row("sp", 64, per, {"a", "b"})["p_B"] == pytest.approx(4 / 40)
    assert _row("fop", 1000, lock, {"a", "b"})["p_B"] is None


def test_paired_ratio_hand_cases():
    """Scaling every scenario by 1.1 is +10 % with a zero-width interval; equal runs are 0 %; the
    interval of a noisy pair contains its ratio, and the counts are the per-scenario signs."""
    import numpy as np

    from warp_sp.app.results import paired_ratio
    a = np.array([100.0, 200.0, 400.0, 800.0])
    r = paired_ratio(a, 1.1 * a, n_boot=500)
    assert r["ratio"] == pytest.approx(0.1) and r["ci95"] == pytest.approx((0.1, 0.1))
    assert r["median_ratio"] == pytest.approx(0.1) and (r["lower"], r["higher"]) == (0, 4)
    r = paired_ratio(a, a, n_boot=200)
    assert r["ratio"] == 0.0 and r["ci95"] == (0.0, 0.0) and (r["lower"], r["higher"]) == (0, 0)
    b = np.array([90.0, 230.0, 380.0, 900.0])  # mean 400 vs 375: +6.67 %
    r = paired_ratio(a, b, n_boot=4000, seed=3)
    assert r["ratio"] == pytest.approx(400.0 / 375.0 - 1.0)
    assert r["ci95"][0] <= r["ratio"] <= r["ci95"][1] and r["ci95"][0] < 0.0 < r["ci95"][1]
    assert (r["lower"], r["higher"], r["n"]) == (2, 2, 4)
    assert paired_ratio(a, b, n_boot=4000, seed=3) == r  # seeded
    with pytest.raises(ValueError):
        paired_ratio(a, b[:3])


@pytest.mark.slow
def test_sweep_under_an_ascii_locale(tmp_path):
    """A plain "C" locale without Python's coercion makes text files and redirected output ASCII
    by default; the sweep writes its tables (J̄, µ) as UTF-8 anyway and finishes (the device
    machine's second run of 2026-12-22 died in table.md with UnicodeEncodeError)."""
    out = tmp_path / "run"
    env = dict(os.environ, LC_ALL="C", LANG="C", PYTHONCOERCECLOCALE="0", PYTHONUTF8="0", PYTHONIOENCODING="")
    probe = subprocess.run([sys.executable, "-c", "import locale; print(locale.getpreferredencoding(False))"],
                           env=env, capture_output=True, text=True)
    if "utf" in probe.stdout.lower():
        pytest.skip("this Python coerces the C locale to UTF-8 anyway")
    rc = subprocess.run([sys.executable, "-m", "eval.sweep", "--scenarios", str(REPO / "data" / "scenarios"),
                         "--limit", "1", "--planners", "fop", "--n", "125", "--workers", "1", "--out", str(out),
                         "--no-figures"], cwd=REPO, env=env, capture_output=True, timeout=600)
    assert rc.returncode == 0, rc.stderr.decode("utf-8", "replace")[-2000:]
    assert "J̄" in (out / "table.md").read_text(encoding="utf-8")
    assert "J̄".encode() in rc.stdout  # the table printed as UTF-8
