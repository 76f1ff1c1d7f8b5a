"""The Ray backend of ``eval.sweep`` and ``training.record`` (warp_sp.sim.runner) against the local one.

* A private local Ray cluster with 2 CPUs runs the sweep on 2 bundled scenarios and writes the
  same records as the local backend (2 worker processes): every field except timings.
* A Ray worker (actor) is SIGKILLed while it runs a task, in the middle of a
  ``python -m eval.sweep --backend ray`` run: every (planner, N, scenario) record is there once,
  equal to the local backend's, and the run reports the retried task.
* The recorder with ``--backend ray`` (the driver writes the workers' files) writes the same
  records, samples, BEV scenes and problems as the local recorder.
* The runner alone, one Ray worker whose tasks kill it: a task whose worker dies runs again on
  the restarted worker; a task that always kills its worker is given up after max_task_retries
  and listed as lost while the others complete; scenario bytes arrive intact.
* A scenario built from shipped bytes equals the one read from its file, and a bad file gives the
  same skip reason either way (the sweeps above include one: its skipped records must match too).
* Bad runner flags: one line, exit code 2.
"""
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from eval.sweep import load_run, main as sweep_main
from warp_sp.sim.runner import RunnerConfig, TaskRunner, WorkerSpec, task_scene
from warp_sp.scenes.scenario import ScenarioError

if os.environ.get("CI"):
    import ray  # noqa: F401  CI installs the ray extra: a missing Ray fails there, never skips
else:
    pytest.importorskip("ray", reason='needs the ray extra: install .[ray] (pip install -e ".[ray]")')

pytestmark = pytest.mark.slow  # local Ray clusters: tens of seconds each

REPO = Path(__file__).resolve().parents[1]
BUNDLED = REPO / "data" / "scenarios"
# two short bundled scenarios (27 to 79 closed-loop cycles for these planners)
SCENARIOS = ("CHN_SIND-861_2406_T-2417.xml.gz", "CHN_SIND-863_1579_T-1654.xml.gz")
BROKEN = "ZZZ_broken-1_1_T-1.xml.gz"  # a corrupt gzip file, skipped by every planner
N_JOBS = 3 * (len(SCENARIOS) + 1)
PLANNERS = ["--planners", "fop,fiss,sp", "--n", "fop=125;fiss=125;sp=16"]
CELLS = {("fop", 125), ("fiss", 125), ("sp", 16)}
# timing fields of a record (cycle_times_ms, mean_cycle_ms, stage_ms, wall_s, ...): excluded from
# the comparison; every other field, including ones added later, must be identical
TIMING = re.compile(r"(^|_)(ms|s)$|time")
MUST_COMPARE = {"J_total", "J_terms", "success", "reason", "mean_n_evaluated", "n_cycles", "executed"}


def _untimed(rec: dict) -> dict:
    return {k: v for k, v in rec.items() if not TIMING.search(k)}


def _by_id(recs: list) -> dict:
    ids = [r["scenario_id"] for r in recs]
    assert len(ids) == len(set(ids)), f"duplicated records: {sorted(ids)}"
    return {r["scenario_id"]: r for r in recs}


def _assert_same_records(run: dict, ref: dict) -> None:
    assert set(run) == set(ref) == CELLS
    broken = BROKEN[: -len(".xml.gz")]
    for cell in CELLS:
        got, want = _by_id(run[cell]), _by_id(ref[cell])
        assert set(got) == set(want) == {s[: -len(".xml.gz")] for s in SCENARIOS} | {broken}, cell
        assert want[broken]["skipped"] and "corrupt gzip" in want[broken]["reason"]
        assert got[broken] == want[broken], cell  # the same skipped record (file, reason)
        for sid, w in want.items():
            if sid == broken:
                continue
            assert not w.get("skipped"), (cell, sid, w.get("reason"))
            assert MUST_COMPARE <= set(_untimed(w)), "the comparison must cover the outcome fields"
            assert _untimed(got[sid]) == _untimed(w), (cell, sid)


@pytest.fixture(scope="module")
def scen_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("scen")
    for s in SCENARIOS:
        shutil.copy(BUNDLED / s, d / s)
    (d / BROKEN).write_bytes(b"\x1f\x8b" + b"not gzip data" * 8)
    return d


@pytest.fixture(scope="module")
def local_run(scen_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "run"
    rc = sweep_main(["--scenarios", str(scen_dir), *PLANNERS, "--workers", "2", "--out", str(out), "--no-figures"])
    assert rc == 0
    return load_run(out)


def test_runner_timing_filter():
    """The filter drops exactly the timing fields of today's records."""
    rec = {"cycle_times_ms": [], "mean_cycle_ms": 1, "p95_cycle_ms": 1, "stage_ms": {}, "wall_s": 1, "J_total": 1,
           "n_steps": 1, "t_start": 0, "success": True, "mean_n_evaluated": 1, "min_obstacle_distance": 1}
    assert set(_untimed(rec)) == {"J_total", "n_steps", "t_start", "success", "mean_n_evaluated",
                                  "min_obstacle_distance"}


def test_ray_sweep_equals_local(local_run, scen_dir, tmp_path):
    out = tmp_path / "ray"
    rc = sweep_main(["--scenarios", str(scen_dir), *PLANNERS, "--workers", "2", "--backend", "ray",
                     "--ship-scenarios", "bytes", "--out", str(out), "--no-figures"])
    assert rc == 0
    _assert_same_records(load_run(out), local_run)
    man = json.loads((out / "manifest.json").read_text())
    assert man["runner"]["backend"] == "ray" and man["runner"]["done"] == N_JOBS and man["runner"]["lost"] == 0
    assert man["runner"]["ray"]["cluster_resources"]["CPU"] == 2.0  # a private local cluster, num_cpus = --workers
    assert (out / "table.json").exists()


def _actor_pids(tag: str, running: bool) -> list:
    """Ray actors of the run marked by ``tag`` (in their environment), optionally only those
    executing a task (Ray titles them "ray::_RayWorker.run" while they do)."""
    pids = []
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            if f"WARP_SP_TEST_TAG={tag}".encode() not in (p / "environ").read_bytes():
                continue
            cmd = (p / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            continue
        if cmd.startswith("ray::_RayWorker") and (not running or cmd.startswith("ray::_RayWorker.run")):
            pids.append(int(p.name))
    return pids


def _n_lines(rec_dir: Path) -> int:
    return sum(len([ln for ln in open(f) if ln.strip()]) for f in rec_dir.glob("*.jsonl")) if rec_dir.exists() else 0


@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="needs /proc to find the Ray worker processes")
def test_ray_worker_killed_mid_run(local_run, scen_dir, tmp_path):
    out = tmp_path / "ray_kill"
    tag = uuid.uuid4().hex
    env = dict(os.environ, PYTHONUNBUFFERED="1", WARP_SP_TEST_TAG=tag)
    args = [sys.executable, "-m", "eval.sweep", "--scenarios", str(scen_dir), *PLANNERS, "--workers", "2",
            "--backend", "ray", "--ship-scenarios", "paths", "--out", str(out), "--no-figures"]
    proc = subprocess.Popen(args, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    killed = None
    try:
        t0 = time.time()
        while time.time() - t0 < 300 and proc.poll() is None:
            if _n_lines(out / "records") >= 1:  # mid-run: something done, something running
                running = _actor_pids(tag, running=True)
                if running:
                    killed = running[0]
                    os.kill(killed, signal.SIGKILL)
                    break
            time.sleep(0.02)
        assert killed is not None, "no running Ray worker found to kill"
        done_at_kill = _n_lines(out / "records")
        log, _ = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=60)
    assert proc.returncode == 0, log[-3000:]
    assert 1 <= done_at_kill < N_JOBS, "the kill should land mid-run"
    _assert_same_records(load_run(out), local_run)  # nothing lost, nothing duplicated, same results
    man = json.loads((out / "manifest.json").read_text())
    assert man["runner"]["retried"] >= 1 and man["runner"]["lost"] == 0 and man["runner"]["done"] == N_JOBS
    assert man["runner"]["ray"]["ship_scenarios"] == "paths"
    assert not _actor_pids(tag, running=False), "the run must stop its Ray workers"


def _record(backend: str, files: list, out: Path) -> None:
    from training.record import main as record_main
    rc = record_main(["--files", *files, "--out", str(out), "--workers", "1", "--grid", "125", "--max-cycles", "12",
                      "--backend", backend])
    assert rc == 0


def test_ray_recorder_equals_local(tmp_path):
    files = [str(BUNDLED / s) for s in SCENARIOS]
    _record("local", files, tmp_path / "local")
    _record("ray", files, tmp_path / "ray")
    recs = {b: _by_id([json.loads(ln) for ln in open(tmp_path / b / "record.jsonl") if ln.strip()])
            for b in ("local", "ray")}
    assert set(recs["ray"]) == set(recs["local"]) == {s[: -len(".xml.gz")] for s in SCENARIOS}
    for sid, want in recs["local"].items():
        assert want["n_samples"] > 0 and {"J_total", "success", "reason", "n_samples"} <= set(_untimed(want))
        assert _untimed(recs["ray"][sid]) == _untimed(want)
        for sub in ("parts", "scenes", "problems"):  # files written by the driver (ray) or the worker (local)
            with np.load(tmp_path / "local" / sub / f"{sid}.npz") as a, np.load(tmp_path / "ray" / sub / f"{sid}.npz") as b:
                assert set(a.files) == set(b.files)
                for k in a.files:
                    if k != "eval_s":  # per-cycle evaluation time
                        np.testing.assert_array_equal(a[k], b[k], err_msg=f"{sub}/{sid}.npz {k}")
    with np.load(tmp_path / "local" / "samples.npz") as a, np.load(tmp_path / "ray" / "samples.npz") as b:
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"samples.npz {k}")
    man = json.loads((tmp_path / "ray" / "manifest.json").read_text())
    assert man["runner"]["backend"] == "ray" and man["runner"]["done"] == 2


@pytest.mark.parametrize("flags, msg", [
    (["--backend", "ray", "--gpus-per-worker", "-1"], "--gpus-per-worker: must be >= 0"),
    (["--gpus-per-worker", "0.5"], "--gpus-per-worker: only with --backend ray"),
    (["--backend", "ray", "--device", "cuda"], "--gpus-per-worker: --device cuda with --backend ray"),
    (["--backend", "ray", "--workers", "0"], "--workers: must be an integer >= 1"),
])
def test_bad_runner_flags(flags, msg, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        sweep_main(["--out", str(tmp_path / "x"), "--no-figures", *flags])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].endswith(msg) or msg in err[-1]
    assert not (tmp_path / "x").exists(), "bad flags must fail before anything is written"


def test_task_scene_from_bytes_equals_from_file(tmp_path):
    path = str(BUNDLED / SCENARIOS[0])
    a, b = task_scene(path), task_scene(path, Path(path).read_bytes())
    assert (a.scenario_id, a.t_start, a.n_steps, a.v_target, a.dt_source) == \
           (b.scenario_id, b.t_start, b.n_steps, b.v_target, b.dt_source)
    np.testing.assert_array_equal(a.path.xy, b.path.xy)
    for k in ("center", "heading", "valid", "length", "width"):
        np.testing.assert_array_equal(getattr(a.obstacles, k), getattr(b.obstacles, k), err_msg=k)
    bad = {"corrupt.xml.gz": b"\x1f\x8b" + b"x" * 40, "junk.xml": b"<commonroad><oops",
           "empty.xml": b"<?xml version='1.0'?><commonRoad></commonRoad>"}
    for name, raw in bad.items():
        f = tmp_path / name
        f.write_bytes(raw)
        with pytest.raises(ScenarioError) as from_file:
            task_scene(str(f))
        with pytest.raises(ScenarioError) as from_bytes:
            task_scene(str(f), raw)
        assert str(from_bytes.value) == str(from_file.value) and str(f) in str(from_file.value), name


def test_recorder_rejects_ray_with_lockstep(tmp_path, capsys):
    from training.record import main as record_main
    with pytest.raises(SystemExit) as e:
        record_main(["--files", str(BUNDLED / SCENARIOS[0]), "--out", str(tmp_path / "x"), "--backend", "ray",
                     "--lockstep", "4"])
    assert e.value.code == 2
    assert "--backend ray: not with --lockstep" in capsys.readouterr().err.strip().splitlines()[-1]
    assert not (tmp_path / "x").exists()


def test_runner_config_validates():
    with pytest.raises(ValueError, match="--ship-scenarios"):
        RunnerConfig(backend="ray", ship_scenarios="nfs")
    with pytest.raises(ValueError, match="--backend"):
        RunnerConfig(backend="dask")
    assert RunnerConfig(backend="ray", workers=4, gpus_per_worker=0.25).gpus_per_worker == 0.25


# --- the runner alone: worker functions at module level (a Ray worker imports them by name) --------
def _noop_init() -> None:
    pass


def _dying_job(task, data=None):
    """Kills its own worker process the first time it sees a task with i in (0, 3), and every
    time for i == 4; otherwise returns (i, pid, bytes received)."""
    i, path, marker_dir = task
    marker = Path(marker_dir) / f"{i}.died"
    if i == 4 or (i in (0, 3) and not marker.exists()):
        marker.touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return i, os.getpid(), len(data) if data is not None else None


def test_runner_retries_on_a_restarted_worker_and_gives_up_a_killer_task(tmp_path):
    path = str(BUNDLED / SCENARIOS[0])
    tasks = [(i, path, str(tmp_path)) for i in range(6)]
    spec = WorkerSpec(init=_noop_init, job=_dying_job, scenario_index=1)
    cfg = RunnerConfig(backend="ray", workers=1, max_task_retries=2, ship_scenarios="bytes")
    with TaskRunner(spec, cfg) as r:
        results = list(r.imap(tasks))
    assert sorted(i for i, _, _ in results) == [0, 1, 2, 3, 5]  # each once, task 4 missing
    assert {n for _, _, n in results} == {(BUNDLED / SCENARIOS[0]).stat().st_size}  # the file's bytes
    assert [t for t, _ in r.lost] == [tasks[4]]
    # 0 and 3 died once, 4 died 1 + max_task_retries times: 2 + 2 retries; the one worker came back
    assert r.stats.retried == 4 and r.stats.lost == 1 and r.stats.done == 5
    assert len({pid for _, pid, _ in results}) >= 3  # tasks ran on the first and restarted processes
