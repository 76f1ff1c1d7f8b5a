"""``--validate commonroad`` (warp_sp.app.validate): CommonRoad's own checkers on executed runs.

* The bundled scenarios, FOP-125 closed loop: our exact collision test and CommonRoad's collision
  checker agree on every run's verdict and on every executed pose on the file's time grid, moved
  into the neighbouring lanes and 6 m ahead and behind as well (many contacts); CommonRoad's
  feasibility verdicts agree with the executed accelerations (a velocity change beyond the
  friction circle is infeasible).
* The differences, each shown on a hand-placed case: a circle obstacle (SinD's and inD's
  pedestrians) is its bounding square for us and a circle for CommonRoad; the recorded ego's copy
  among the obstacles (OSC_Overtake's obstacle 256) is removed by both of our checks, and would
  collide at the start in CommonRoad's plain scenario checker; a contact between two of the file's
  time steps (SinD: 0.5 s) is seen by our 0.1 s check only.
* Negative cases: a parked car on the path is reported at our first colliding step, a teleport
  and a velocity jump are infeasible at the transition made, a straight run at 13 m/s^2 is
  infeasible and one at 10 m/s^2 is not.
* A cached scene is validated from its scenario file, or "not validated (no CommonRoad scenario)".
* The programs: ``eval.sweep --validate commonroad`` (lockstep and per-scenario jobs in one run)
  writes the record keys and the table's "CommonRoad-valid" row and CSV column; ``eval.closed_loop``
  prints the share; without the extra both stop with one line; the default path never imports
  commonroad_dc.
"""
import copy
import csv
import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "data" / "scenarios"
FILES = sorted(DATA.glob("*.xml.gz"))
EXTRA_REASON = 'needs the commonroad extra: install .[commonroad] (pip install -e ".[commonroad]")'
L, W = 4.569, 1.844  # the exported vehicle (VW_VANAGON) and our ego (VehicleParams), the same


@pytest.fixture(scope="module")
def cr():
    """commonroad_dc, or a skip naming the extra (CI installs it: there a missing one fails)."""
    if os.environ.get("CI"):
        import commonroad_dc
        return commonroad_dc
    return pytest.importorskip("commonroad_dc", reason=EXTRA_REASON)


@pytest.fixture(scope="module")
def runs(cr):
    """{scenario id: (scene, FOP-125 record, validation)} of every bundled scenario."""
    from warp_sp.app.validate import validate_run
    from warp_sp.core.evaluator import BatchEvaluator
    from warp_sp.planners.registry import make_planner
    from warp_sp.scenes.scenario import build_scene
    from warp_sp.sim.closed_loop import run_scenario

    planner = make_planner("fop", 125, BatchEvaluator(device="cpu", cpu_threads=1))
    out = {}
    for f in FILES:
        scene = build_scene(f)
        rec = run_scenario(scene, planner)
        out[scene.scenario_id] = (scene, rec, validate_run(rec, scene))
    return out


def _common_steps(scene, rec):
    """[(file time step k, our step j, x, y, heading)] of the executed poses on the file's grid."""
    r = scene.dt_source / scene.dt
    out = []
    for e in rec["executed"]:
        k = e[0] / r
        if abs(k - round(k)) < 1e-9:
            out.append((int(round(k)), int(e[0]), float(e[1]), float(e[2]), float(e[3])))
    return out


def _commonroad_checker(scenario, exclude=()):
    """CommonRoad's collision checker of the scenario's obstacles (create_collision_object), without ``exclude``."""
    from commonroad_dc.collision.collision_detection.pycrcc_collision_dispatch import create_collision_object
    from commonroad_dc.pycrcc import CollisionChecker

    cc = CollisionChecker()
    for ob in list(scenario.dynamic_obstacles) + list(scenario.static_obstacles):
        if int(ob.obstacle_id) not in set(exclude):
            cc.add_collision_object(create_collision_object(ob))
    return cc


def _record(rows):
    """A record whose executed states are ``rows`` of (step, x, y, heading, v)."""
    return {"scenario_id": "hand", "executed": [[int(k), x, y, th, v, 0.0, 0.0] for k, x, y, th, v in rows]}


# ------------------------------------------------------------------------------------------------
# the bundled runs
# ------------------------------------------------------------------------------------------------
def test_bundled_runs_agree_with_our_exact_collision_test(runs):
    from commonroad_dc.pycrcc import RectOBB

    assert len(runs) == len(FILES) == 13
    n_poses = n_contacts = 0
    for sid, (scene, rec, v) in runs.items():
        assert v.validated, (sid, v.reason)
        # the run's verdict: ours is the record's outcome (the closed loop stops at a contact)
        assert v.collision_free == (rec["reason"] != "collision"), sid
        # every executed pose on the file's grid, and the same pose shifted into the neighbouring
        # lanes and 6 m along: our exact rectangles against CommonRoad's checker, one by one
        cc = _commonroad_checker(scene.scenario, scene.ego_duplicate_ids)
        for k, j, x, y, th in _common_steps(scene, rec):
            at_k = cc.time_slice(k)
            c, s = math.cos(th), math.sin(th)
            for dl in (-6.0, 0.0, 6.0):
                for dd in (-3.5, -1.75, 0.0, 1.75, 3.5):
                    px, py = x + c * dl - s * dd, y + s * dl + c * dd
                    ours = scene.collides(px, py, th, j, L, W)
                    assert ours == at_k.collide(RectOBB(L / 2, W / 2, th, px, py)), (sid, k, dl, dd)
                    n_poses += 1
                    n_contacts += ours
    assert n_poses > 5000 and n_contacts > 300, (n_poses, n_contacts)  # many contacts among them (15075, 2367)


def test_bundled_feasibility_verdicts_follow_the_executed_accelerations(runs):
    """The point-mass model's friction circle, |a| <= 11.5 m/s^2: a velocity change between two of
    the solution's states that no admissible input reaches (beyond the circle by more than the
    checker's 0.02 m/s velocity tolerance) makes the run infeasible, at that transition or before."""
    from warp_sp.app.export import solution_states

    n_feasible = 0
    for sid, (scene, rec, v) in runs.items():
        rows = np.asarray(solution_states(rec, scene))
        dv = np.hypot(*np.diff(rows[:, 3:5], axis=0).T)
        beyond = np.nonzero(dv > 11.5 * scene.dt_source + 0.03)[0]
        if len(beyond):
            assert not v.feasible and v.infeasible_step <= rows[beyond[0], 0], sid
        if v.feasible:
            n_feasible += 1
        else:
            assert v.reason.startswith("infeasible for PM (VW_VANAGON) from time step "), (sid, v.reason)
            assert 0 <= v.infeasible_step < rows[-1, 0]
    assert n_feasible >= 5  # the bundled runs have both verdicts (see docs/usage.md for FOP-125's)


def test_circle_obstacle_is_a_square_for_us_and_a_circle_for_commonroad(runs):
    """Our scenes keep one rectangle per obstacle: a circle (a pedestrian of SinD) becomes its
    bounding square.  An ego whose corner lies in the square's corner, outside the circle: ours
    reports a contact, CommonRoad's checker none."""
    from commonroad.geometry.shape import Circle
    from commonroad_dc.pycrcc import RectOBB

    scene = runs["CHN_SIND-861_2406_T-2417"][0]
    ob = next(o for o in scene.scenario.dynamic_obstacles if isinstance(o.obstacle_shape, Circle))
    m = int(np.nonzero(scene.obstacles.ids == ob.obstacle_id)[0][0])
    j = int(np.nonzero(scene.obstacles.valid[:, m])[0][0])
    k = j * scene.dt / scene.dt_source
    assert k == int(k)  # a step of the file
    r = float(ob.obstacle_shape.radius)
    assert scene.obstacles.length[m] == pytest.approx(2 * r) == scene.obstacles.width[m]
    cx, cy = scene.obstacles.center[j, m]
    h = float(scene.obstacles.heading[j, m])
    d = 0.1 * r  # the ego's corner 0.1 r inside the square's corner: sqrt(2) 0.9 r > r from the centre
    ux, uy = r + L / 2 - d, r + W / 2 - d
    x, y = cx + math.cos(h) * ux - math.sin(h) * uy, cy + math.sin(h) * ux + math.cos(h) * uy
    assert scene.collides(x, y, h, j, L, W)
    cc = _commonroad_checker(scene.scenario, scene.ego_duplicate_ids)
    assert not cc.time_slice(int(k)).collide(RectOBB(L / 2, W / 2, h, x, y))
    # moved 2 d towards the obstacle, the corner enters the circle: both see it
    x2, y2 = x - 2 * d * (math.cos(h) - math.sin(h)), y - 2 * d * (math.sin(h) + math.cos(h))
    assert scene.collides(x2, y2, h, j, L, W) and cc.time_slice(int(k)).collide(RectOBB(L / 2, W / 2, h, x2, y2))


def test_the_recorded_ego_copy_is_left_out_as_in_our_scenes(runs):
    from commonroad_dc.pycrcc import RectOBB

    scene, rec, v = runs["OSC_Overtake-1_1_T-1"]
    assert scene.ego_duplicate_ids == [256] and 256 not in set(scene.obstacles.ids.tolist())
    assert v.collision_free and rec["reason"] != "collision"
    k, j, x, y, th = _common_steps(scene, rec)[0]
    assert not scene.collides(x, y, th, j, L, W)
    # CommonRoad's plain scenario checker keeps the copy, and the ego starts inside it
    assert _commonroad_checker(scene.scenario).time_slice(k).collide(RectOBB(L / 2, W / 2, th, x, y))


def test_a_contact_between_the_files_time_steps_is_ours_only(runs):
    """SinD is recorded every 0.5 s: the solution has a state every 5 of our steps, and CommonRoad
    checks those; a contact at our step 3 alone is not among them."""
    from warp_sp.app.validate import validate_run

    scene = runs["CHN_SIND-861_2406_T-2417"][0]
    assert scene.dt_source == pytest.approx(0.5)
    x0, y0, th0, _ = scene.initial_pose
    ob = scene.obstacles
    m = int(np.nonzero(ob.valid[3])[0][0])  # an obstacle present at our step 3
    rows = [(k, x0, y0, th0, 0.0) for k in range(6)]
    rows[3] = (3, float(ob.center[3, m, 0]), float(ob.center[3, m, 1]), float(ob.heading[3, m]), 0.0)
    rec = _record(rows)
    assert [scene.collides(*row[1:4], row[0], L, W) for row in rows] == [False] * 3 + [True] + [False] * 2
    v = validate_run(rec, scene)
    assert v.n_states == 2 and v.collision_free  # file steps 0 and 1 = our steps 0 and 5


# ------------------------------------------------------------------------------------------------
# hand-built negatives
# ------------------------------------------------------------------------------------------------
def _with_parked_car(scene, x, y, th, oid=900001):
    """``scene`` with a parked car (a static 4.5 x 1.8 m obstacle) at (x, y, th), in our obstacle
    table and in CommonRoad's scenario alike."""
    from commonroad.geometry.shape import Rectangle
    from commonroad.scenario.obstacle import ObstacleType, StaticObstacle
    from commonroad.scenario.state import InitialState

    from warp_sp.core.containers import ObstaclePrediction

    ob = scene.obstacles
    S = ob.n_steps
    pred = ObstaclePrediction(np.concatenate([ob.center, np.tile([[[x, y]]], (S, 1, 1))], axis=1),
                              np.concatenate([ob.heading, np.full((S, 1), th)], axis=1),
                              np.concatenate([ob.valid, np.ones((S, 1), bool)], axis=1),
                              np.r_[ob.length, 4.5], np.r_[ob.width, 1.8], np.r_[ob.ids, oid])
    scenario = copy.deepcopy(scene.scenario)
    scenario.add_objects(StaticObstacle(oid, ObstacleType.PARKED_VEHICLE, Rectangle(4.5, 1.8),
                                        InitialState(time_step=0, position=np.array([x, y]), orientation=th,
                                                     velocity=0.0)))
    return dataclasses.replace(scene, obstacles=pred, scenario=scenario)


def test_a_run_through_a_parked_car_collides_where_ours_does(runs):
    from warp_sp.app.validate import validate_run

    scene, rec, v = runs["USA_US101-21_2_T-1"]
    assert v.valid and scene.dt_source == scene.dt  # a valid run at 0.1 s: file steps = our steps
    ex = rec["executed"]
    e = ex[40]
    hit = _with_parked_car(scene, e[1], e[2], e[3])
    ours = next(int(s[0]) for s in ex if hit.collides(s[1], s[2], s[3], int(s[0]), L, W))
    assert ours < 40  # the car is met before its spot
    got = validate_run(rec, hit)
    assert not got.valid and not got.collision_free and got.feasible
    assert got.collision_step == ours and got.collision_obstacles == (900001,)
    assert got.reason == f"collision at time step {ours} with obstacle 900001"
    assert validate_run(rec, scene).valid  # the copy left the scene as it was


@pytest.mark.parametrize("change", ["teleport", "velocity_jump"])
def test_jumps_are_infeasible_at_the_transition_made(runs, change):
    from warp_sp.app.validate import validate_run

    scene, rec, v = runs["USA_US101-21_2_T-1"]
    assert v.feasible
    j = 30
    ex = [list(e) for e in rec["executed"]]
    for e in ex[j:]:
        if change == "teleport":  # 3 m sideways, speed kept
            e[1] += 3.0 * -math.sin(e[3])
            e[2] += 3.0 * math.cos(e[3])
        else:  # +2 m/s in 0.1 s: 20 m/s^2 beyond the friction circle, positions unchanged
            e[4] += 2.0
    got = validate_run({**rec, "executed": ex}, scene)
    assert not got.feasible and not got.valid and got.infeasible_step == j - 1
    assert f"infeasible for PM (VW_VANAGON) from time step {j - 1} to {j}: " in got.reason
    # the moved run meets other cars or not, and both checks say so alike (dt 0.1 s: same steps)
    ours = [int(e[0]) for e in ex if scene.collides(e[1], e[2], e[3], int(e[0]), L, W)]
    assert got.collision_step == (ours[0] if ours else None)


@pytest.mark.parametrize("a, feasible", [(10.0, True), (13.0, False)])
def test_straight_run_against_the_friction_circle(runs, a, feasible):
    """Constant acceleration along a straight line, positions and speeds consistent: the point mass
    accepts 10 m/s^2 and refuses 13 m/s^2 (a_max 11.5), from the first transition on."""
    from warp_sp.app.validate import validate_run

    scene = runs["USA_US101-21_2_T-1"][0]
    x0, y0, th, v0 = scene.initial_pose
    rows = []
    for k in range(6):
        t = 0.1 * k
        d = v0 * t + 0.5 * a * t * t
        rows.append((k, x0 + d * math.cos(th), y0 + d * math.sin(th), th, v0 + a * t))
    got = validate_run(_record(rows), scene)
    assert got.feasible is feasible and got.n_states == 6
    if not feasible:
        assert got.infeasible_step == 0 and "the velocity change needs |a| = 13.00 m/s^2" in got.reason


# ------------------------------------------------------------------------------------------------
# scenes, results
# ------------------------------------------------------------------------------------------------
def test_a_cached_scene_is_validated_from_its_file(runs):
    from warp_sp.app.validate import NO_SCENARIO, validate_run
    from warp_sp.scenes.scene_cache import cache_scene

    scene, rec, v = runs["DEU_Flensburg-2_1_T-1"]
    cached = cache_scene(scene)
    assert getattr(cached, "scenario", None) is None
    none = validate_run(rec, cached)
    assert not none.validated and none.reason == NO_SCENARIO and none.as_record()["cr_valid"] is None
    got = validate_run(rec, cached, scenario_file=DATA / "DEU_Flensburg-2_1_T-1.xml.gz")
    assert got.as_record() | {"cr_ms": 0} == v.as_record() | {"cr_ms": 0}
    assert validate_run(rec, cached, scenario_file=DATA / "no_such_file.xml").reason == NO_SCENARIO


def test_result_fields_are_consistent():
    from warp_sp.app.validate import CommonRoadValidation, not_validated, valid_share

    with pytest.raises(ValueError):
        CommonRoadValidation(valid=True, collision_free=False, feasible=True, reason="x", collision_step=3)
    with pytest.raises(ValueError):
        CommonRoadValidation(valid=False, collision_free=True, feasible=False, reason="")
    with pytest.raises(ValueError):
        not_validated("")
    recs = [{"cr_valid": True}, {"cr_valid": False}, {"cr_valid": True}, {"cr_valid": None}, {"skipped": True}]
    assert valid_share(recs) == (pytest.approx(2 / 3), 3) and valid_share([{}]) == (None, 0)


# ------------------------------------------------------------------------------------------------
# the programs
# ------------------------------------------------------------------------------------------------
def test_sweep_validates_lockstep_and_per_scenario_runs(runs, tmp_path):
    from eval.sweep import load_run, main as sweep_main, markdown_table, summarize
    from warp_sp.app.validate import RECORD_KEYS, validate_run

    out = tmp_path / "run"
    rc = sweep_main(["--limit", "2", "--planners", "fop,fiss", "--n", "125", "--lockstep", "2", "--workers", "1",
                     "--validate", "commonroad", "--out", str(out), "--no-figures"])
    assert rc == 0
    run = load_run(out)
    assert set(run) == {("fop", 125), ("fiss", 125)}
    for (kind, n), recs in run.items():
        assert len(recs) == 2
        for r in recs:
            assert set(RECORD_KEYS) <= set(r) and (r.get("timing") == "lockstep") == (kind == "fop")
            scene = runs[r["scenario_id"]][0]
            again = validate_run(r, scene).as_record()
            assert {k: r[k] for k in RECORD_KEYS if k != "cr_ms"} == {k: again[k] for k in RECORD_KEYS if k != "cr_ms"}
    table = json.loads((out / "table.json").read_text())
    for row in table["rows"]:
        recs = run[(row["kind"], row["N"])]
        assert row["n_cr_validated"] == 2
        assert row["cr_valid_share"] == pytest.approx(sum(bool(r["cr_valid"]) for r in recs) / 2)
    md = (out / "table.md").read_text()
    assert md.count("| CommonRoad-valid (%) |") == 2
    with open(out / "table.csv", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    assert {"cr_valid_share", "n_cr_validated"} <= set(rows[0])
    man = json.loads((out / "manifest.json").read_text())
    assert man["validate"]["mode"] == "commonroad" and "commonroad-drivability-checker" in man["validate"]["checker"]
    # without validated records the table has neither the row nor the note
    plain = {key: [{k: v for k, v in r.items() if not k.startswith("cr_")} for r in recs] for key, recs in run.items()}
    assert "CommonRoad-valid" not in markdown_table(summarize(plain))


def test_closed_loop_validates_and_prints_the_share(cr, tmp_path, capsys):
    from eval.closed_loop import main as closed_loop_main
    from warp_sp.app.validate import RECORD_KEYS

    out = tmp_path / "cl"
    rc = closed_loop_main(["--scenarios", str(DATA / "USA_US101-21_2_T-1.xml.gz"), "--max-cycles", "12",
                           "--validate", "commonroad", "--out", str(out)])
    assert rc in (0, 3)  # a 12-cycle cap is a timeout
    rec = json.loads((out / "records.jsonl").read_text().splitlines()[0])
    assert set(RECORD_KEYS) <= set(rec) and rec["cr_valid"] is True and rec["cr_reason"] == ""
    assert "CommonRoad-valid: 1/1 validated runs (100.0 %)" in capsys.readouterr().out


@pytest.mark.parametrize("prog", ["eval.sweep", "eval.closed_loop"])
def test_without_the_extra_one_line_and_exit_2(prog, tmp_path, capsys, monkeypatch):
    from eval.closed_loop import main as closed_loop_main
    from eval.sweep import main as sweep_main

    for name in [m for m in sys.modules if m == "commonroad_dc" or m.startswith("commonroad_dc.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "commonroad_dc", None)  # import commonroad_dc raises ImportError
    main = sweep_main if prog == "eval.sweep" else closed_loop_main
    assert main(["--validate", "commonroad", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"{prog}: error: --validate commonroad needs the extra: pip install -e '.[commonroad]'"]
    assert not (tmp_path / "x").exists()
    with pytest.raises(SystemExit) as e:
        main(["--validate", "yes"])
    assert e.value.code == 2


def test_the_default_path_never_imports_commonroad_dc():
    code = ("import sys\n"
            "from eval.sweep import build_parser, markdown_table, summarize\n"
            "from eval.closed_loop import build_parser as cl\n"
            "build_parser().parse_args([]); cl().parse_args([])\n"
            "rec = {'scenario_id': 'a', 'success': True, 'reason': 'goal_reached', 'J_total': 1.0}\n"
            "markdown_table(summarize({('fop', 125): [rec]}))\n"
            "import warp_sp.app.validate\n"
            "print(sorted(m for m in sys.modules if m.startswith('commonroad_dc')))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
