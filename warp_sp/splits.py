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
REPO_ROOT = Path(__file__).resolve().parent.parent
SPLITS_CSV = REPO_ROOT / "data" / "splits.csv"
USABLE_CSV = REPO_ROOT / "data" / "usable.csv"
def _shared_scenarios() -> Path:
    """The scenario collection: $WARP_SP_SCENARIOS, else ../shared/scenarios beside the checkout."""
    env = os.environ.get("WARP_SP_SCENARIOS")
    if env:
        return Path(env)
    beside = REPO_ROOT.parent / "shared" / "scenarios"
    return beside if beside.is_dir() else Path("/work/shared/scenarios")


SHARED_SCENARIOS = _shared_scenarios()
DEFAULT_MANIFEST = SHARED_SCENARIOS / "manifest.csv"


def map_hash(map_name: str) -> str:
    """Hex SHA-1 of the map name (the split's sort key)."""
    return hashlib.sha1(map_name.encode("utf-8")).hexdigest()


def make_splits(manifest_csv: Union[str, Path] = DEFAULT_MANIFEST,
                fractions: tuple = FRACTIONS) -> dict:
    """Split a manifest by map.

    Returns {"rows": [{file, benchmark_id, map, split}, ...] (manifest order),
             "maps": {map: split}, "counts": {split: {"files": n, "maps": n}}}."""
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


def write_splits(manifest_csv: Union[str, Path] = DEFAULT_MANIFEST, out_csv: Union[str, Path] = SPLITS_CSV) -> dict:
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


#: The evaluation population ("in-box" scenarios).  The paper's sampling box tops out at
#: s_d = 14 m/s, so an ego that starts far faster must brake hard and is rear-ended by the
#: recorded (non-reacting) traffic whatever it samples; and where the disc covers already
#: overlap an obstacle at the start (rectangle gap < ~0.9 m) every candidate is infeasible in
#: the first cycle.  Neither says anything about the samplers, so both are left out of the
#: dataset and of the N-table (and listed in data/usable.csv for anyone who wants them).
IN_BOX_MAX_V0 = 15.0  # [m/s]
IN_BOX_MIN_CLEARANCE = 0.9  # [m]


def in_box_files(name: str, usable_csv: Union[str, Path] = USABLE_CSV, splits_csv: Union[str, Path] = SPLITS_CSV,
                 max_v0: float = IN_BOX_MAX_V0, min_clearance: float = IN_BOX_MIN_CLEARANCE) -> list:
    """Usable files of a split whose initial speed is inside the sampling box and whose start
    is clear of every obstacle by at least ``min_clearance`` metres."""
    files = set(load_split(name, splits_csv, usable_only=True, usable_csv=usable_csv))
    out = []
    with open(usable_csv, newline="") as f:
        for r in csv.DictReader(f):
            if r["file"] not in files:
                continue
            try:
                v0, clear = float(r["v0"]), float(r["start_clearance_m"] or "inf")
            except (KeyError, ValueError):
                continue
            if v0 <= max_v0 and clear >= min_clearance:
                out.append(r["file"])
    return sorted(out)


def scenario_paths(name: str, root: Union[str, Path] = DEFAULT_MANIFEST.parent, usable_only: bool = True,
                   limit: Optional[int] = None) -> list:
    """Full paths of a split's files under ``root``.  ``name`` is a split ("test"), or
    "<split>-inbox" for its in-box population (``in_box_files``); usable_only keeps the
    usable ones."""
    if name.endswith("-inbox"):
        files = in_box_files(name[: -len("-inbox")])
    else:
        files = load_split(name, usable_only=usable_only)
    if limit is not None:
        files = files[:limit]
    return [str(Path(root) / f) for f in files]


if __name__ == "__main__":
    import sys

    r = write_splits(sys.argv[1] if len(sys.argv) > 1 else DEFAULT_MANIFEST)
    print(r["counts"])
