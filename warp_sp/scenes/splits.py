"""Deterministic train / val / test split of the scenario collection, by map.

Every file of ``manifest.csv`` belongs to one map (the ``map`` column, ``COUNTRY_SCENE-MAPID``).
Maps are ordered by the SHA-1 of their name (a stable, platform-independent hash) and cut where
the cumulative *file* count passes 70 % and 90 % of all files: train / val / test get about
70 / 20 / 10 % of the files and no map is in two splits (files cut from one recording, e.g.
highD windows, share a map, so they never leak across splits).

The committed result is ``data/splits.csv`` (columns file, benchmark_id, map, split);
``load_split`` reads it, ``make_splits`` recomputes it from a manifest.
"""
from __future__ import annotations

import csv
import os
import hashlib
from pathlib import Path
from typing import Optional, Union

SPLITS = ("train", "val", "test")
FRACTIONS = (0.7, 0.2, 0.1)
from ..core.paths import CHECKOUT as REPO_ROOT  # noqa: E402
SPLITS_CSV = REPO_ROOT / "data" / "splits.csv"
USABLE_CSV = REPO_ROOT / "data" / "usable.csv"
def scenario_root() -> Path:
    """The scenario collection, resolved when called: $WARP_SP_SCENARIOS, else ../shared/scenarios
    beside the checkout (which may not exist: callers say so in one line)."""
    env = os.environ.get("WARP_SP_SCENARIOS")
    return Path(env) if env else REPO_ROOT.parent / "shared" / "scenarios"


def default_manifest() -> Path:
    return scenario_root() / "manifest.csv"


def __getattr__(name: str):
    # SHARED_SCENARIOS / DEFAULT_MANIFEST: resolved at access time (nothing decided at import time)
    if name == "SHARED_SCENARIOS":
        return scenario_root()
    if name == "DEFAULT_MANIFEST":
        return default_manifest()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def map_hash(map_name: str) -> str:
    """Hex SHA-1 of the map name (the split's sort key)."""
    return hashlib.sha1(map_name.encode("utf-8")).hexdigest()


def make_splits(manifest_csv: Union[str, Path, None] = None,
                fractions: tuple = FRACTIONS) -> dict:
    """Split a manifest by map.

    Returns {"rows": [{file, benchmark_id, map, split}, ...] (manifest order),
             "maps": {map: split}, "counts": {split: {"files": n, "maps": n}}}.
    manifest_csv: default the collection's manifest.csv (``default_manifest``)."""
    manifest_csv = manifest_csv or default_manifest()
    with open(manifest_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    files_per_map: dict = {}
    for r in rows:
        files_per_map[r["map"]] = files_per_map.get(r["map"], 0) + 1
    maps = sorted(files_per_map, key=lambda m: (map_hash(m), m))
    total = sum(files_per_map.values())
    c1 = fractions[0] * total
    c2 = (fractions[0] + fractions[1]) * total
    assign: dict = {}
    cum = 0
    for m in maps:
        # the map's split is decided by where its first file falls in the cumulative count
        assign[m] = "train" if cum < c1 else ("val" if cum < c2 else "test")
        cum += files_per_map[m]
    out_rows = [{"file": r["file"], "benchmark_id": r["benchmark_id"], "map": r["map"], "split": assign[r["map"]]}
                for r in rows]
    counts = {s: {"files": sum(1 for r in out_rows if r["split"] == s),
                  "maps": sum(1 for m in assign.values() if m == s)} for s in SPLITS}
    return {"rows": out_rows, "maps": assign, "counts": counts}


def write_splits(manifest_csv: Union[str, Path, None] = None, out_csv: Union[str, Path] = SPLITS_CSV) -> dict:
    """Compute the split and write it as CSV (file, benchmark_id, map, split)."""
    res = make_splits(manifest_csv)
    Path(out_csv).parent.mkdir(parents=True, exist_ok=True)
    with open(out_csv, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["file", "benchmark_id", "map", "split"])
        w.writeheader()
        w.writerows(res["rows"])
    return res


def split_of_files(splits_csv: Union[str, Path] = SPLITS_CSV) -> dict:
    """{file name: split} from the committed CSV."""
    with open(splits_csv, newline="") as f:
        return {r["file"]: r["split"] for r in csv.DictReader(f)}


def load_split(name: str, splits_csv: Union[str, Path] = SPLITS_CSV, usable_only: bool = False,
               usable_csv: Union[str, Path] = USABLE_CSV) -> list:
    """File names (``<id>.xml.gz``) of one split, sorted; usable_only keeps those marked usable
    in ``data/usable.csv``."""
    if name not in SPLITS:
        raise ValueError(f"unknown split {name!r}, expected one of {SPLITS}")
    files = sorted(f for f, s in split_of_files(splits_csv).items() if s == name)
    if usable_only:
        with open(usable_csv, newline="") as f:
            ok = {r["file"] for r in csv.DictReader(f) if r["usable"] in ("1", "True", "true")}
        files = [f for f in files if f in ok]
    return files


#: The in-box view (a second view; the headline population is the whole usable split).  The
#: paper's sampling box tops out at s_d = 14 m/s, and where the disc covers already overlap an
#: obstacle at the start (rectangle gap < ~0.9 m) every candidate is infeasible in the first
#: cycle.  This subset keeps the starts inside the box (v0 <= 15 m/s) and clear by >= 0.9 m.
#: On unseen data, starts above 15 m/s did not fail more often, so it is no longer the
#: evaluation population.
IN_BOX_MAX_V0 = 15.0  # [m/s]
IN_BOX_MIN_CLEARANCE = 0.9  # [m]

#: Population names accepted by ``scenario_paths`` / ``population_files``, after "<split>-":
#:   usable     every usable file of the split (what "<split>" alone means there too),
#:   reachable  the usable files whose goal can be reached inside the scene's window
#:              (``warp_sp.scenes.scenario.goal_reachable``: the population of the goal-reached rate),
#:   inbox      the usable files inside the sampling box (``in_box_files``).
POPULATIONS = ("usable", "reachable", "inbox")


def is_in_box(v0: float, start_clearance_m: float, max_v0: float = IN_BOX_MAX_V0,
              min_clearance: float = IN_BOX_MIN_CLEARANCE) -> bool:
    """The in-box rule: the start inside the sampling box's speeds and clear of every obstacle."""
    return float(v0) <= max_v0 and float(start_clearance_m) >= min_clearance


class NotInPopulation(ValueError):
    """A scene outside the population a run was asked for (``--filter``); the message says why."""

    def __init__(self, population: str, reason: str):
        super().__init__(f"not {population}: {reason}")
        self.population = population


def check_population(scene, population: str) -> None:
    """Raise ``NotInPopulation`` unless a built (hence usable) scene belongs to ``population``
    ("usable", "reachable" or "inbox", ``POPULATIONS``): the rules of the split names, applied to
    any scene (``--scenarios DIR --filter ...``), so that a folder needs no ``data/usable.csv``."""
    if population not in POPULATIONS:
        raise ValueError(f"unknown population {population!r}: one of {', '.join(POPULATIONS)}")
    if population == "reachable" and not scene.goal_reachable:
        raise NotInPopulation(population, getattr(scene, "goal_reason", "") or "the goal cannot be reached")
    if population == "inbox":
        x, y, th, v0 = (float(u) for u in scene.initial_pose)
        from ..core.params import VehicleParams
        veh = VehicleParams()
        clear = scene.min_obstacle_distance(x, y, th, int(scene.t_start), veh.length, veh.width)
        if not is_in_box(v0, clear):
            raise NotInPopulation(population, f"v0 {v0:.1f} m/s, start clearance {clear:.2f} m "
                                              f"(in-box: <= {IN_BOX_MAX_V0:g} m/s, >= {IN_BOX_MIN_CLEARANCE:g} m)")


def _usable_rows(usable_csv: Union[str, Path] = USABLE_CSV) -> dict:
    with open(usable_csv, newline="") as f:
        return {r["file"]: r for r in csv.DictReader(f)}


def _true(v) -> bool:
    return str(v) in ("1", "True", "true")


def in_box_files(name: str, usable_csv: Union[str, Path] = USABLE_CSV, splits_csv: Union[str, Path] = SPLITS_CSV,
                 max_v0: float = IN_BOX_MAX_V0, min_clearance: float = IN_BOX_MIN_CLEARANCE) -> list:
    """Usable files of a split whose initial speed is inside the sampling box and whose start
    is clear of every obstacle by at least ``min_clearance`` metres."""
    files = set(load_split(name, splits_csv, usable_only=True, usable_csv=usable_csv))
    out = []
    for r in _usable_rows(usable_csv).values():
        if r["file"] not in files:
            continue
        try:
            v0, clear = float(r["v0"]), float(r["start_clearance_m"] or "inf")
        except (KeyError, ValueError):
            continue
        if is_in_box(v0, clear, max_v0, min_clearance):
            out.append(r["file"])
    return sorted(out)


def reachable_files(name: str, usable_csv: Union[str, Path] = USABLE_CSV,
                    splits_csv: Union[str, Path] = SPLITS_CSV) -> list:
    """Usable files of a split whose goal is reachable (``goal_reachable`` column)."""
    files = set(load_split(name, splits_csv, usable_only=True, usable_csv=usable_csv))
    return sorted(f for f, r in _usable_rows(usable_csv).items() if f in files and _true(r.get("goal_reachable")))


def population_files(name: str, usable_csv: Union[str, Path] = USABLE_CSV,
                     splits_csv: Union[str, Path] = SPLITS_CSV) -> list:
    """File names of a population: "<split>" or "<split>-usable" (all usable files of the split),
    "<split>-reachable", "<split>-inbox"; see ``POPULATIONS``."""
    split, _, pop = name.partition("-")
    pop = pop or "usable"
    if pop not in POPULATIONS:
        raise ValueError(f"unknown population {name!r}: expected <split> or <split>-{{{','.join(POPULATIONS)}}}")
    if pop == "inbox":
        return in_box_files(split, usable_csv, splits_csv)
    if pop == "reachable":
        return reachable_files(split, usable_csv, splits_csv)
    return load_split(split, splits_csv, usable_only=True, usable_csv=usable_csv)


def scenario_paths(name: str, root: Union[str, Path, None] = None, usable_only: bool = True,
                   limit: Optional[int] = None) -> list:
    """Full paths of a population's files under ``root``.  ``name`` is a split ("test": its
    usable files, or every file with usable_only=False) or "<split>-usable" / "<split>-reachable"
    / "<split>-inbox" (``population_files``)."""
    if "-" in name:
        files = population_files(name)
    else:
        files = load_split(name, usable_only=usable_only)
    root = Path(root) if root is not None else scenario_root()
    if limit is not None:
        files = files[:limit]
    return [str(Path(root) / f) for f in files]


def reason_category(reason: str) -> str:
    """A skip reason without its numbers and details, for counting ("route end only # m ahead of
    the ego", "no route found", ...)."""
    import re

    head = reason.split(" (", 1)[0]
    return re.sub(r"-?\d+(\.\d+)?", "#", head).strip()


def population_counts(usable_csv: Union[str, Path] = USABLE_CSV, splits_csv: Union[str, Path] = SPLITS_CSV) -> dict:
    """Per split: files, loaded (parsed as CommonRoad), usable, skipped with reason counts,
    in_box, goal_reachable (of the usable), start_not_clear (usable files with a spawn_conflict),
    start_off_road (usable files whose initial pose is off the lanelet network), multi_problem
    (files with several planning problems)."""
    rows = _usable_rows(usable_csv)
    split = split_of_files(splits_csv)
    out = {}
    for s in SPLITS:
        mine = [r for f, r in rows.items() if split.get(f) == s]
        unparsed = [r for r in mine if not _true(r["usable"]) and
                    r["reason"].startswith(("cannot parse", "file not found", "corrupt gzip"))]
        usable = [r for r in mine if _true(r["usable"])]
        skipped: dict = {}
        for r in mine:
            if not _true(r["usable"]):
                c = reason_category(r["reason"])
                skipped[c] = skipped.get(c, 0) + 1
        out[s] = {"files": len(mine), "loaded": len(mine) - len(unparsed), "usable": len(usable),
                  "skipped": len(mine) - len(usable), "skip_reasons": dict(sorted(skipped.items(), key=lambda kv: -kv[1])),
                  "in_box": len(in_box_files(s, usable_csv, splits_csv)),
                  "goal_reachable": sum(_true(r.get("goal_reachable")) for r in usable),
                  "start_not_clear": sum(bool(r.get("spawn_conflict")) for r in usable),
                  "start_off_road": sum(r.get("start_on_road") == "0" for r in usable),
                  "multi_problem": sum(int(r.get("n_planning_problems") or 1) > 1 for r in mine)}
    return out


if __name__ == "__main__":
    import argparse
    import json
    import sys

    ap = argparse.ArgumentParser(description="recompute data/splits.csv from a manifest, or print population counts")
    ap.add_argument("manifest", nargs="?", default=None)
    ap.add_argument("--counts", action="store_true", help="print per-split counts from data/usable.csv instead")
    a = ap.parse_args()
    if a.counts:
        print(json.dumps(population_counts(), indent=1))
        sys.exit(0)
    a.manifest = a.manifest or str(default_manifest())
    if not Path(a.manifest).is_file():
        print(f"warp_sp.scenes.splits: manifest {a.manifest} not found", file=sys.stderr)
        sys.exit(2)
    r = write_splits(a.manifest)
    print(r["counts"])
