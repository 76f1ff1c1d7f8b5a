"""``python -m eval.figures RUN_DIR``: the sweep's figures from saved results (never re-runs a planner).

Writes PNG and PDF into ``<RUN_DIR>/figures/`` (or ``--out``; the repository's committed
figures are made with ``--out figures``, which prefixes the run's name):
  cost_vs_runtime     J_bar against t_bar per planner, one point per N (paper Fig. 3)
  runtime_variability per-scenario mean vs std of the cycle time, one colour per planner (Fig. 4)
  qualitative         two scenarios x one panel per planner: road, obstacles with their motion,
                      start, goal and the executed path of every N (Fig. 2), one shared legend
  fallback_failure    SP fallback rate (axis from 0) and every planner's failure rate against N
  outcomes            how the runs ended (goal, collision, off road, ...) and the safety layer's share

The planners are taken from the run's table (``table.json``), so a planner added to the sweep
appears in every figure.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
COLORS = {"FOP": "tab:blue", "FISS+": "tab:orange", "SP": "tab:green"}
_EXTRA = ("tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def planner_labels(summary: dict) -> dict:
    """{kind: label} in table order (e.g. {"fop": "FOP", "fiss": "FISS+", "sp": "SP"})."""
    out = {}
    for r in summary.get("rows", []):
        out.setdefault(r["kind"], r["planner"])
    return out


def color_of(label: str) -> str:
    if label in COLORS:
        return COLORS[label]
    return _EXTRA[sum(map(ord, label)) % len(_EXTRA)]


def _shades(label: str, k: int) -> list:
    """k shades of the planner's colour, light (small N) to dark (large N)."""
    import matplotlib.colors as mc
    base = np.array(mc.to_rgb(color_of(label)))
    if k <= 1:
        return [tuple(base)]
    out = []
    for f in np.linspace(0.55, -0.35, k):  # > 0 towards white, < 0 towards black
        c = base + (1 - base) * f if f > 0 else base * (1 + f)
        out.append(tuple(np.clip(c, 0, 1)))
    return out


def _log_axis(axis, values=None) -> None:
    """A log axis with plain numbers and no overlapping minor labels; with ``values`` the ticks
    are exactly those values (e.g. the N of the run)."""
    from matplotlib.ticker import FixedLocator, LogLocator, NullFormatter, NullLocator, ScalarFormatter
    if values is not None:
        axis.set_major_locator(FixedLocator(sorted(set(values))))
        axis.set_minor_locator(NullLocator())
    else:
        axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
        axis.set_minor_formatter(NullFormatter())
    fmt = ScalarFormatter()
    fmt.set_scientific(False)
    axis.set_major_formatter(fmt)


#: the line every figure carries: the cost preset it was priced with and the machine (set by make_figures)
_NOTE: list = [""]


def _save(fig, out: Path, name: str, prefix: str) -> list:
    out.mkdir(parents=True, exist_ok=True)
    if _NOTE[0]:
        fig.text(0.995, 0.002, _NOTE[0], ha="right", va="bottom", fontsize=6, color="0.4")
    paths = []
    for ext in ("png", "pdf"):
        p = out / f"{prefix}{name}.{ext}"
        fig.savefig(p, dpi=140, bbox_inches="tight")
        paths.append(p)
    _plt().close(fig)
    return paths


def cost_vs_runtime(summary: dict, out: Path, prefix: str):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    drawn = False
    for kind, p in planner_labels(summary).items():
        rows = sorted([r for r in summary["rows"] if r["kind"] == kind and r["J_bar"] is not None
                       and r["t_mean_ms"] is not None], key=lambda r: r["N"])
        if not rows:
            continue
        drawn = True
        ax.plot([r["t_mean_ms"] for r in rows], [r["J_bar"] for r in rows], "o-", color=color_of(p), label=p)
        for r in rows:
            ax.annotate(str(r["N"]), (r["t_mean_ms"], r["J_bar"]), textcoords="offset points", xytext=(4, 4),
                        fontsize=8)
    ax.set_xscale("log")
    _log_axis(ax.xaxis)
    ax.set_xlabel("mean planning time per cycle t̄ [ms] (log)")
    ax.set_ylabel("mean executed cost J̄ (common-success scenarios)")
    ax.set_title("Cost vs runtime (labels: N)")
    ax.grid(True, alpha=0.3)
    if drawn:
        ax.legend()
    return _save(fig, out, "cost_vs_runtime", prefix)


def runtime_variability(run: dict, summary: dict, out: Path, prefix: str):
    """One point per scenario (mean vs std of its cycle times) for each planner at its reference N
    (FISS+ 1000, SP 64 when they ran, else the largest N)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    prefer = {"fiss": 1000, "sp": 64, "fop": 1000}
    drawn = False
    for kind, label in planner_labels(summary).items():
        keys = sorted(k for k in run if k[0] == kind)
        if not keys:
            continue
        key = max(keys, key=lambda k: (k[1] == prefer.get(kind), k[1]))
        pts = [(np.mean(r["cycle_times_ms"]), np.std(r["cycle_times_ms"])) for r in run[key]
               if not r.get("skipped") and r.get("cycle_times_ms")]
        if pts:
            a = np.asarray(pts)
            ax.scatter(a[:, 0], a[:, 1], s=18, alpha=0.7, color=color_of(label), label=f"{label} (N={key[1]})")
            drawn = True
    ax.set_xlabel("mean cycle time per scenario [ms]")
    ax.set_ylabel("std of cycle time per scenario [ms]")
    ax.set_title("Runtime variability (one point per scenario)")
    ax.grid(True, alpha=0.3)
    if drawn:
        ax.legend()
    return _save(fig, out, "runtime_variability", prefix)


def fallback_failure(summary: dict, out: Path, prefix: str):
    plt = _plt()
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.8))
    all_n = [r["N"] for r in summary["rows"]]
    sp = sorted([r for r in summary["rows"] if r["p_B"] is not None], key=lambda r: r["N"])
    if sp:
        pb = [100 * r["p_B"] for r in sp]
        axs[0].plot([r["N"] for r in sp], pb, "o-", color=color_of("SP"))
        for r, v in zip(sp, pb):
            axs[0].annotate(f"{v:.1f}", (r["N"], v), textcoords="offset points", xytext=(0, 6), ha="center",
                            fontsize=8)
        axs[0].set_ylim(0, max(10.0, 1.25 * max(pb)))  # from 0: a small change looks small
        axs[0].set_xscale("log")
        _log_axis(axs[0].xaxis, [r["N"] for r in sp])
    axs[0].set_xlabel("samples N (log)")
    axs[0].set_ylabel("SP fallback rate p_B [%]")
    axs[0].set_title("Fallback rate (share of cycles)")
    axs[0].grid(True, alpha=0.3)
    drawn = False
    for kind, p in planner_labels(summary).items():
        rows = sorted([r for r in summary["rows"] if r["kind"] == kind and r["N_fail"] is not None],
                      key=lambda r: r["N"])
        if rows:
            axs[1].plot([r["N"] for r in rows], [100 * r["N_fail"] for r in rows], "o-", color=color_of(p), label=p)
            drawn = True
    if all_n:
        axs[1].set_xscale("log")
        _log_axis(axs[1].xaxis, all_n)
    nf = [100 * r["N_fail"] for r in summary["rows"] if r["N_fail"] is not None]
    axs[1].set_ylim(0, max(10.0, 1.15 * max(nf)) if nf else 10.0)
    axs[1].set_xlabel("samples N (log)")
    axs[1].set_ylabel("failed scenarios N_fail [%]")
    axs[1].set_title("Failure rate")
    axs[1].grid(True, alpha=0.3)
    if drawn:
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


def _scenario_source(sid: str, manifest: dict, scenario_dir: Path | None) -> Path | None:
    from warp_sp.app.cli import BUNDLED_SCENARIOS, scenario_root
    names = {Path(f).name.split(".xml")[0]: f for f in manifest.get("scenarios", [])}
    src = manifest.get("scenario_source")
    roots = [scenario_dir, Path(src) if src and Path(src).is_dir() else None,
             Path(src).parent if src and Path(src).is_file() else None, BUNDLED_SCENARIOS, scenario_root()]
    stem = names.get(sid, sid + ".xml.gz").split(".xml")[0]
    for root in roots:
        if root is None:
            continue
        for ext in (".xml.gz", ".xml"):
            cand = Path(root) / (stem + ext)
            if cand.is_file():
                return cand
    return None


def _draw_goal(ax, scene) -> None:
    """Outline of every goal position of the planning problem (where it has a shape)."""
    for st in scene.planning_problem.goal.state_list:
        pos = getattr(st, "position", None)
        shapes = getattr(pos, "shapes", None) or ([pos] if pos is not None else [])
        for sh in shapes:
            geom = getattr(sh, "shapely_object", None)
            if geom is None or geom.is_empty:
                continue
            x, y = geom.exterior.xy if hasattr(geom, "exterior") else geom.xy
            ax.fill(x, y, fc="gold", ec="darkgoldenrod", alpha=0.35, lw=1.0, zorder=1)


def qualitative(run: dict, manifest: dict, summary: dict, out: Path, prefix: str,
                scenario_dir: Path | None = None):
    """Rows: the two scenarios; columns: one planner each, every N of it in its own shade."""
    plt = _plt()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    from warp_sp.app.viz import OBSTACLE_COLOR, draw_obstacles, draw_road
    ids = _pick_qualitative(run, manifest)
    labels = planner_labels(summary)
    kinds = [k for k in labels if any(k == kk for kk, _ in run)]
    if not ids or not kinds:
        return []
    fig, axs = plt.subplots(len(ids), len(kinds), figsize=(4.6 * len(kinds), 4.2 * len(ids)), squeeze=False)
    handles: dict = {}
    for row, sid in enumerate(ids):
        src = _scenario_source(sid, manifest, scenario_dir)
        recs = {k: r for k, recs in run.items() for r in recs if r.get("scenario_id") == sid and r.get("executed")}
        pts = np.concatenate([np.asarray(r["executed"], float)[:, 1:3] for r in recs.values()])
        lo, hi = pts.min(0) - 20, pts.max(0) + 20
        scene = None
        if src is not None:
            try:
                from warp_sp.scenes.scenario import build_scene
                scene = build_scene(src)
            except Exception as e:  # noqa: BLE001  the paths are still drawn
                print(f"qualitative: {sid}: map not drawn ({type(e).__name__}: {e})", file=sys.stderr)
        n_exec = max(len(r["executed"]) for r in recs.values())
        for col, kind in enumerate(kinds):
            ax = axs[row][col]
            label = labels[kind]
            if scene is not None:
                draw_road(ax, scene, lo, hi)
                _draw_goal(ax, scene)
                draw_obstacles(ax, scene, scene.t_start, scene.t_start + n_exec - 1)
            mine = sorted((k, r) for k, r in recs.items() if k[0] == kind)
            for (k, r), shade in zip(mine, _shades(label, len(mine))):
                ex = np.asarray(r["executed"], float)
                name = f"{label}-{k[1]}"
                ok = "" if r.get("success") else f" ({r.get('reason')})"
                (h,) = ax.plot(ex[:, 1], ex[:, 2], "-", color=shade, lw=1.8, label=name + ok)
                ax.plot(ex[-1, 1], ex[-1, 2], "o", color=shade, ms=4)
                handles.setdefault(name, Line2D([], [], color=shade, lw=1.8, label=name))
            if mine:
                ex0 = np.asarray(mine[0][1]["executed"], float)
                ax.plot(ex0[0, 1], ex0[0, 2], "s", color="black", ms=6, zorder=9)
            failed = [f"{labels[kind]}-{k[1]}: {r.get('reason')}" for k, r in mine if not r.get("success")]
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
            ax.set_aspect("equal")
            ax.set_title(f"{label}: {sid}" + (f"\n{'; '.join(failed)}" if failed else ""), fontsize=9)
            ax.tick_params(labelsize=7)
            if row == len(ids) - 1:
                ax.set_xlabel("x [m]")
            if col == 0:
                ax.set_ylabel("y [m]")
    common = [Line2D([], [], marker="s", color="black", ls="none", label="start"),
              Line2D([], [], marker="o", color="0.3", ls="none", ms=4, label="end of run"),
              Patch(fc="gold", ec="darkgoldenrod", alpha=0.5, label="goal"),
              Patch(fc=OBSTACLE_COLOR, ec="black", label="obstacle at start"),
              Line2D([], [], color=OBSTACLE_COLOR, alpha=0.6, label="obstacle motion (boxes every 1 s)")]
    fig.legend(handles=common + list(handles.values()), loc="lower center", ncol=min(6, len(common) + len(handles)),
               fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.07 + 0.02 * (len(handles) // 6), 1, 1))
    return _save(fig, out, "qualitative", prefix)


def outcomes(summary: dict, out: Path, prefix: str):
    """How each run ended (stacked bars per planner and N) and the safety layer's share of the
    executed steps (paper-style failure reasons plus ours)."""
    from warp_sp.app.results import OUTCOMES
    plt = _plt()
    rows = summary["rows"]
    if not rows:
        return []
    colors = {"goal_reached": "tab:green", "path_end": "yellowgreen", "window_end": "khaki", "collision": "tab:red",
              "off_road": "tab:brown", "timeout": "tab:gray", "no_feasible_trajectory": "tab:purple",
              "planner_error": "black"}
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 4), gridspec_kw={"width_ratios": [3, 2]})
    labels = [f"{r['planner']}-{r['N']}" for r in rows]
    x = np.arange(len(rows))
    bottom = np.zeros(len(rows))
    for k in OUTCOMES:
        v = np.array([100.0 * (r.get("outcomes") or {}).get(k, 0) / max(r["n_scenarios"], 1) for r in rows])
        if v.any():
            ax.bar(x, v, bottom=bottom, color=colors[k], label=k.replace("_", " "))
            bottom += v
    ax.set_xticks(x, labels, rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("runs [%]")
    ax.set_ylim(0, 100)
    ax.set_title("How the runs ended")
    ax.legend(fontsize=7, loc="lower left", framealpha=0.9)
    share = [100.0 * (r.get("safety_share") or 0.0) for r in rows]
    nfail = [100.0 * (r.get("N_fail") or 0.0) for r in rows]
    ax2.bar(x - 0.2, nfail, 0.4, color="tab:purple", label="N_fail: planner found nothing in some cycle")
    ax2.bar(x + 0.2, share, 0.4, color="tab:cyan", label="executed steps planned by the safety layer")
    ax2.set_xticks(x, labels, rotation=45, ha="right", fontsize=8)
    ax2.set_ylabel("[%]")
    ax2.set_ylim(0, max(max(nfail + share, default=0) * 1.25, 5))
    ax2.set_title("Planner failures and safety layer")
    ax2.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, out, "outcomes", prefix)


def make_figures(run_dir, out=None, prefix=None, summary=None) -> list:
    """Draw every figure of a run folder into ``out`` (default ``<run_dir>/figures``); returns the
    written paths.  ``summary`` is the sweep's table (default: the run's ``table.json``)."""
    from warp_sp.app.results import load_manifest, load_run, load_table
    run_dir = Path(run_dir)
    out = Path(out) if out else run_dir / "figures"
    if prefix is None:  # inside the run folder no prefix; elsewhere (e.g. figures/) the run's name
        prefix = "" if out.resolve().is_relative_to(run_dir.resolve()) else f"{run_dir.name}_"
    run = load_run(run_dir)
    summary = summary if summary is not None else load_table(run_dir)
    manifest = load_manifest(run_dir)
    from eval.sweep import run_context
    ctx = summary.get("context") or run_context(manifest)
    _NOTE[0] = "; ".join(x for x in (f"cost preset: {ctx.get('cost')}" if ctx.get("cost") else "",
                                     ctx.get("device_name") or "") if x)
    paths = []
    for fn in (lambda: cost_vs_runtime(summary, out, prefix), lambda: runtime_variability(run, summary, out, prefix),
               lambda: fallback_failure(summary, out, prefix),
               lambda: qualitative(run, manifest, summary, out, prefix), lambda: outcomes(summary, out, prefix)):
        try:
            paths += fn()
        except Exception as e:  # noqa: BLE001  one broken figure does not lose the others
            print(f"figure failed: {type(e).__name__}: {e}", file=sys.stderr)
    print("figures:", ", ".join(str(p) for p in paths if p.suffix == ".png"))
    return paths


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="eval.figures", description="Draw the figures of a sweep run folder "
                                 "(from its records and table.json; no planner is run).")
    ap.add_argument("run_dir", help="the sweep's run folder (holds manifest.json, table.json, records/)")
    ap.add_argument("--out", default=None, metavar="DIR",
                    help="output folder (default: <run_dir>/figures; e.g. figures/ for the committed ones)")
    ap.add_argument("--prefix", default=None,
                    help="file name prefix (default: none inside the run folder, else '<run name>_')")
    return ap


def main(argv=None) -> int:
    from warp_sp.app.cli import run_main
    return run_main(_main, argv, prog="eval.figures")


def _main(argv=None) -> int:
    from warp_sp.app.cli import CliError
    args = build_parser().parse_args(argv)
    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise CliError(f"run_dir: no such folder: {run_dir}")
    if not (run_dir / "table.json").exists():
        raise CliError(f"run_dir: {run_dir} has no table.json (not a finished sweep run; "
                       f"`python -m eval.sweep --out {run_dir} --resume` writes it)")
    make_figures(run_dir, args.out, args.prefix)
    return 0


if __name__ == "__main__":
    sys.exit(main())
