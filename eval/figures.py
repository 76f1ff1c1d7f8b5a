"""``python -m eval.figures RUN_DIR``: the sweep's figures from saved results (never re-runs a planner).

Writes PNG and PDF into ``figures/`` (or ``--out``):
  cost_vs_runtime     J_bar against t_bar per planner, one point per N (paper Fig. 3)
  runtime_variability per-scenario mean vs std of the cycle time, FISS+ and SP (paper Fig. 4)
  qualitative         two scenarios: road, obstacles, executed paths of FOP, FISS+ and SP (Fig. 2)
  fallback_failure    SP fallback rate and every planner's failure rate against N
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
COLORS = {"FOP": "tab:blue", "FISS+": "tab:orange", "SP": "tab:green"}


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(fig, out: Path, name: str, prefix: str) -> list:
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for ext in ("png", "pdf"):
        p = out / f"{prefix}{name}.{ext}"
        fig.savefig(p, dpi=140, bbox_inches="tight")
        paths.append(p)
    return paths


def cost_vs_runtime(summary: dict, out: Path, prefix: str):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for p in ("FOP", "FISS+", "SP"):
        rows = sorted([r for r in summary["rows"] if r["planner"] == p and r["J_bar"] is not None
                       and r["t_mean_ms"] is not None], key=lambda r: r["N"])
        if not rows:
            continue
        t = [r["t_mean_ms"] for r in rows]
        j = [r["J_bar"] for r in rows]
        ax.plot(t, j, "o-", color=COLORS[p], label=p)
        for r in rows:
            ax.annotate(str(r["N"]), (r["t_mean_ms"], r["J_bar"]), textcoords="offset points", xytext=(4, 4),
                        fontsize=8)
    ax.set_xscale("log")
    ax.set_xlabel("mean planning time per cycle t̄ [ms] (log)")
    ax.set_ylabel("mean executed cost J̄ (common-success scenarios)")
    ax.set_title("Cost vs runtime (labels: N)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    return _save(fig, out, "cost_vs_runtime", prefix)


def runtime_variability(run: dict, out: Path, prefix: str):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for kind, label in (("fiss", "FISS+"), ("sp", "SP")):
        keys = sorted(k for k in run if k[0] == kind)
        if not keys:
            continue
        key = max(keys, key=lambda k: (k[1] == 64 if kind == "sp" else k[1] == 1000, k[1]))
        pts = [(np.mean(r["cycle_times_ms"]), np.std(r["cycle_times_ms"])) for r in run[key]
               if not r.get("skipped") and r.get("cycle_times_ms")]
        if pts:
            a = np.asarray(pts)
            ax.scatter(a[:, 0], a[:, 1], s=18, alpha=0.7, color=COLORS[label], label=f"{label} (N={key[1]})")
    ax.set_xlabel("mean cycle time per scenario [ms]")
    ax.set_ylabel("std of cycle time per scenario [ms]")
    ax.set_title("Runtime variability (one point per scenario)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    return _save(fig, out, "runtime_variability", prefix)


def fallback_failure(summary: dict, out: Path, prefix: str):
    plt = _plt()
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.8))
    sp = sorted([r for r in summary["rows"] if r["planner"] == "SP" and r["p_B"] is not None], key=lambda r: r["N"])
    if sp:
        axs[0].plot([r["N"] for r in sp], [100 * r["p_B"] for r in sp], "o-", color=COLORS["SP"])
    axs[0].set_xscale("log")
    axs[0].set_xlabel("samples N (log)")
    axs[0].set_ylabel("SP fallback rate p_B [%]")
    axs[0].set_title("Fallback rate")
    axs[0].grid(True, alpha=0.3)
    for p in ("FOP", "FISS+", "SP"):
        rows = sorted([r for r in summary["rows"] if r["planner"] == p and r["N_fail"] is not None],
                      key=lambda r: r["N"])
        if rows:
            axs[1].plot([r["N"] for r in rows], [100 * r["N_fail"] for r in rows], "o-", color=COLORS[p], label=p)
    axs[1].set_xscale("log")
    axs[1].set_xlabel("samples N (log)")
    axs[1].set_ylabel("failed scenarios N_fail [%]")
    axs[1].set_title("Failure rate")
    axs[1].grid(True, alpha=0.3)
    axs[1].legend()
    fig.tight_layout()
    return _save(fig, out, "fallback_failure", prefix)


#: Preferred pair for the bundled set: lane following behind a lead vehicle (NGSIM US-101) and a
#: drive-brake-drive (a SUMO lead that brakes and drives on again, see data/scenarios/SOURCES.md).
QUALITATIVE_DEFAULT = ("USA_US101-21_2_T-1", "DEU_Flensburg-72_1_T-1")


def _pick_qualitative(run: dict, manifest: dict) -> list:
    """Two scenarios that FOP, FISS+ and SP all ran: one with a lead vehicle (small min
    distance, little lateral motion), one drive-brake-drive (largest speed dip)."""
    by_id: dict = {}
    for (kind, n), recs in run.items():
        for r in recs:
            if not r.get("skipped") and r.get("executed"):
                by_id.setdefault(r["scenario_id"], {})[(kind, n)] = r
    scored = []
    for sid, d in by_id.items():
        kinds = {k for k, _ in d}
        ex = np.asarray(next(iter(d.values()))["executed"], float)
        if len(ex) < 10:
            continue
        v = ex[:, 4]
        dip = float(np.max(v) - np.min(v[np.argmax(v[: len(v) // 2 + 1]):])) if len(v) > 2 else 0.0
        mind = min((r.get("min_obstacle_distance") or 1e9) for r in d.values())
        scored.append((sid, len(kinds), dip, mind))
    if not scored:
        return []
    pref = [sid for sid in QUALITATIVE_DEFAULT if sid in by_id and len({k for k, _ in by_id[sid]}) == max(
        s[1] for s in scored)]
    if len(pref) == 2:
        return pref
    scored.sort(key=lambda s: (-s[1], s[3]))
    lead = scored[0][0]
    rest = [s for s in scored if s[0] != lead]
    brake = max(rest, key=lambda s: (s[1], s[2]))[0] if rest else None
    return [s for s in (lead, brake) if s]


def qualitative(run: dict, manifest: dict, out: Path, prefix: str, scenario_dir: Path | None = None):
    plt = _plt()
    from matplotlib.patches import Polygon as MplPolygon
    ids = _pick_qualitative(run, manifest)
    if not ids:
        return []
    fig, axs = plt.subplots(1, len(ids), figsize=(7 * len(ids), 5.5), squeeze=False)
    names = {Path(f).name.split(".xml")[0]: f for f in manifest.get("scenarios", [])}
    for ax, sid in zip(axs[0], ids):
        src = None
        for root in [scenario_dir, REPO / "data" / "scenarios", __import__("warp_sp.splits", fromlist=["x"]).SHARED_SCENARIOS]:
            if root is None:
                continue
            for ext in (".xml.gz", ".xml"):
                cand = Path(root) / (names.get(sid, sid + ".xml.gz").split(".xml")[0] + ext)
                if cand.is_file():
                    src = cand
                    break
            if src:
                break
        recs = {k: r for k, recs in run.items() for r in recs if r.get("scenario_id") == sid and r.get("executed")}
        pts = np.concatenate([np.asarray(r["executed"], float)[:, 1:3] for r in recs.values()])
        lo, hi = pts.min(0) - 25, pts.max(0) + 25
        if src is not None:
            try:
                from warp_sp.scenario import load_scenario
                scenario, _ = load_scenario(src)
                for l in scenario.lanelet_network.lanelets:
                    poly = np.vstack([l.left_vertices, l.right_vertices[::-1]])
                    if np.any((poly >= lo).all(1) & (poly <= hi).all(1)):
                        ax.add_patch(MplPolygon(poly, closed=True, fc="0.9", ec="0.7", lw=0.5))
                from warp_sp.bev import box_corners
                from warp_sp.scenario import build_scene, obstacle_boxes
                scene = build_scene(src)
                boxes, valid = obstacle_boxes(scene)
                n_exec = max(len(r["executed"]) for r in recs.values())
                for frac, alpha in ((0.0, 0.25), (0.5, 0.5), (1.0, 0.9)):
                    st = min(int(scene.t_start + frac * (n_exec - 1)), boxes.shape[0] - 1)
                    for j in np.nonzero(valid[st])[0]:
                        c = box_corners(boxes[st, j][None])[0]
                        ax.add_patch(MplPolygon(c, closed=True, fc="tab:red", alpha=alpha * 0.6, ec="none"))
            except Exception as e:  # noqa: BLE001  the paths are still drawn
                ax.text(0.02, 0.02, f"map not drawn: {e}", transform=ax.transAxes, fontsize=7)
        for (kind, n), r in sorted(recs.items()):
            ex = np.asarray(r["executed"], float)
            label = {"fop": "FOP", "fiss": "FISS+", "sp": "SP"}[kind]
            ax.plot(ex[:, 1], ex[:, 2], "-", color=COLORS[label], lw=1.5, alpha=0.8,
                    label=f"{label}-{n} ({r.get('reason')})")
            for frac in (0.0, 0.5, 1.0):
                i = int(frac * (len(ex) - 1))
                ax.plot(ex[i, 1], ex[i, 2], "o", color=COLORS[label], ms=3)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(f"{sid} (obstacles at start, middle, end)")
        ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    return _save(fig, out, "qualitative", prefix)


def make_figures(run_dir, out=None, prefix=None, summary=None) -> list:
    """Draw every figure of a run folder into ``out`` (default ``<run_dir>/figures``); returns the
    written paths.  ``summary`` is the sweep's table (default: the run's ``table.json``)."""
    from warp_sp.results import load_manifest, load_run, load_table
    run_dir = Path(run_dir)
    out = Path(out) if out else run_dir / "figures"
    if prefix is None:  # inside the run folder no prefix; elsewhere (e.g. figures/) the run's name
        prefix = "" if out.resolve().is_relative_to(run_dir.resolve()) else f"{run_dir.name}_"
    run = load_run(run_dir)
    summary = summary if summary is not None else load_table(run_dir)
    manifest = load_manifest(run_dir)
    paths = []
    for fn in (lambda: cost_vs_runtime(summary, out, prefix), lambda: runtime_variability(run, out, prefix),
               lambda: fallback_failure(summary, out, prefix), lambda: qualitative(run, manifest, out, prefix)):
        try:
            paths += fn()
        except Exception as e:  # noqa: BLE001  one broken figure does not lose the others
            print(f"figure failed: {type(e).__name__}: {e}", file=sys.stderr)
    print("figures:", ", ".join(str(p) for p in paths if p.suffix == ".png"))
    return paths


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="figures of a sweep run folder")
    ap.add_argument("run_dir")
    ap.add_argument("--out", default=None, help="output folder (default figures/)")
    ap.add_argument("--prefix", default=None, help="file name prefix (default <run name>_)")
    args = ap.parse_args(argv)
    if not Path(args.run_dir).is_dir():
        ap.error(f"run_dir: {args.run_dir} is not a folder")
    make_figures(args.run_dir, args.out, args.prefix)
    return 0


if __name__ == "__main__":
    sys.exit(main())
