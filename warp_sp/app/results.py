"""Reading what a run wrote: the records (JSON lines), a sweep run folder, its manifest and table.

Shared by ``eval.sweep`` (which writes the table) and ``eval.figures`` (which draws it), so that
neither entry point imports the other.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Union

from ..sim.outcomes import FAILURE_REASONS, OUTCOMES, SUCCESS_REASONS  # noqa: F401  (re-read by the tables)
from ..sim.records import read_records

PathLike = Union[str, os.PathLike]

def record_files(run_dir: PathLike) -> list:
    """``records/<planner>-<N>.jsonl`` of a sweep run folder, sorted."""
    return sorted((Path(run_dir) / "records").glob("*.jsonl"))


def holds_records(run_dir: PathLike) -> bool:
    """Whether a run folder already holds at least one record file."""
    return any(Path(run_dir, "records").glob("*.jsonl")) if Path(run_dir, "records").is_dir() else False


def load_run(run_dir: PathLike) -> dict:
    """{(kind, N): [records]} of a sweep run folder (skipped scenarios included, marked
    ``"skipped": true``)."""
    out = {}
    for f in record_files(run_dir):
        kind, n = f.stem.rsplit("-", 1)
        out[(kind, int(n))] = read_records(f)
    return out


def load_manifest(run_dir: PathLike) -> dict:
    """The run's manifest.json ({} if there is none)."""
    p = Path(run_dir) / "manifest.json"
    return json.loads(p.read_text(encoding="utf-8")) if p.exists() else {}


def load_table(run_dir: PathLike) -> dict:
    """The run's table.json (the N-table summary written by ``eval.sweep``)."""
    p = Path(run_dir) / "table.json"
    if not p.exists():
        raise FileNotFoundError(f"{p}: no table; run `python -m eval.sweep --out {run_dir} --resume` to write it")
    return json.loads(p.read_text(encoding="utf-8"))


def paired_ratio(ref, other, n_boot: int = 10000, seed: int = 0) -> dict:
    """How ``other``'s mean compares with ``ref``'s over the same scenarios (paired arrays, e.g.
    each run's J_total on the common-success set): the ratio of the means minus 1, its 95 %
    percentile-bootstrap interval (scenarios resampled with replacement, ``n_boot`` times, seeded),
    the median of the per-scenario ratios minus 1, and in how many scenarios ``other`` is lower /
    higher."""
    import numpy as np

    a = np.asarray(ref, dtype=np.float64)
    b = np.asarray(other, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1 or len(a) == 0:
        raise ValueError(f"paired_ratio: two equal-length 1-D arrays needed, got {a.shape} and {b.shape}")
    idx = np.random.default_rng(seed).integers(0, len(a), (n_boot, len(a)))
    boot = b[idx].mean(1) / a[idx].mean(1) - 1.0
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return {"n": int(len(a)), "ratio": float(b.mean() / a.mean() - 1.0), "ci95": (float(lo), float(hi)),
            "median_ratio": float(np.median(b / a) - 1.0), "lower": int((b < a).sum()), "higher": int((b > a).sum())}


__all__ = ["paired_ratio", "SUCCESS_REASONS", "FAILURE_REASONS", "OUTCOMES", "read_records", "record_files", "holds_records", "load_run", "load_manifest", "load_table"]
