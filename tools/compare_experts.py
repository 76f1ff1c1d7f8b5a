"""Compare two recordings of the dense-FOP expert scenario by scenario (e.g. the CUDA recorder
against the CPU one): sample counts, identical labels, where they first differ and how far the
executed Frenet states drift apart.  Reads the ``parts/<scenario>.npz`` files of each recording.

    python tools/compare_experts.py A_PARTS_DIR B_PARTS_DIR [B_PARTS_DIR2 ...] [--out FILE.json]

The second and later folders are searched in order for each scenario of the first (a recording
split into train and val folders).  Labels count as identical within 1e-4 in d_f [m], s_d_f
[m/s] and T [s] (the grid spacing is 0.1 or more)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def compare(a_dir: Path, b_dirs: list, tol: float = 1e-4) -> dict:
    n = same_len = eq = tot = 0
    first_diff, drift = [], []
    for fa in sorted(a_dir.glob("*.npz")):
        fb = next((d / fa.name for d in b_dirs if (d / fa.name).exists()), None)
        if fb is None:
            continue
        a, b = np.load(fa), np.load(fb)
        n += 1
        la, lb = a["label"], b["label"]
        m = min(len(la), len(lb))
        same_len += int(len(la) == len(lb))
        ok = np.all(np.abs(la[:m] - lb[:m]) <= tol, axis=1)
        eq += int(ok.sum())
        tot += m
        if not ok.all():
            first_diff.append(int(np.argmin(ok)))
        if m:
            drift.append(float(np.abs(a["frenet"][:m] - b["frenet"][:m]).max()))
    return {"scenarios": n, "same_sample_count": same_len, "labels_compared": tot, "labels_identical": eq,
            "identical_share": eq / tot if tot else None, "scenarios_with_a_different_label": len(first_diff),
            "first_different_sample_median": float(np.median(first_diff)) if first_diff else None,
            "frenet_max_abs_diff": {"median": float(np.median(drift)) if drift else None,
                                    "max": float(np.max(drift)) if drift else None,
                                    "scenarios_above_1e-3": int(sum(d > 1e-3 for d in drift))},
            "tolerance": tol}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="tools/compare_experts.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("a")
    ap.add_argument("b", nargs="+")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    dirs = [Path(p) for p in [args.a] + args.b]
    for d in dirs:
        if not d.is_dir():
            print(f"compare_experts: {d}: not a folder of parts", file=sys.stderr)
            return 2
    res = compare(dirs[0], dirs[1:])
    res["a"], res["b"] = str(dirs[0]), [str(d) for d in dirs[1:]]
    text = json.dumps(res, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
