"""The learned-sampler table: SP against the uniform-random control RND and FOP, at N = 1, 16 and
64, with the warm start on (ours, the default) and off (the paper's SP), from a folder of sweep
runs (``tools/remote/sp_table_gpu.sh``: ``ROOT/<split>/<kind><N>_ws<on|off>/``, ``fop1000``,
``fop125``, ``fiss1000``).

    python tools/sp_table.py ROOT [--splits test,val] [--out FILE.md] [--json FILE.json]

Per split, one row per run: goal rate over the reachable goals, collisions (at fault), p_B, J̄
over the scenarios in which every run of the split reached the goal, and two paired comparisons
of J̄ (ratio of the means, paired-bootstrap 95 % interval, ``warp_sp.app.results.paired_ratio``),
each over the scenarios where both runs reached the goal: against FOP-1000, and SP against RND at
the same N and warm start.  Then the issue's targets, each with MET / missed and its numbers.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

NS = (1, 16, 64)


def _records(run_dir: Path) -> list:
    files = sorted((run_dir / "records").glob("*.jsonl"))
    if not files:
        return []
    with open(files[0]) as f:
        return [json.loads(line) for line in f if line.strip()]


def _goal(recs) -> dict:
    return {r["scenario_id"]: r["J_total"] for r in recs if r.get("reason") == "goal_reached"
            and r.get("J_total") is not None}


def _cmp(a: list, b: list):
    """b against a, over the scenarios where both reached the goal."""
    from warp_sp.app.results import paired_ratio
    ga, gb = _goal(a), _goal(b)
    ids = sorted(set(ga) & set(gb))
    if len(ids) < 2:
        return None
    return paired_ratio([ga[i] for i in ids], [gb[i] for i in ids])


def _fmt_cmp(pr) -> str:
    if pr is None:
        return "–"
    return f"{100 * pr['ratio']:+.1f} % ({100 * pr['ci95'][0]:+.1f} … {100 * pr['ci95'][1]:+.1f}; n {pr['n']})"


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.1f} %"


def split_table(root: Path, split: str) -> dict:
    from eval.sweep import _row
    runs = {}
    order = (["fop1000", "fop125", "fiss1000"] + [f"{k}{n}_ws{ws}" for ws in ("on", "off") for n in NS
                                                  for k in ("sp", "rnd")] + [f"sp{n}_wsoff_mix" for n in NS])
    for name in order:
        d = root / split / name
        recs = _records(d) if d.is_dir() else []
        if recs:
            runs[name] = recs
    if not runs:
        return {"split": split, "rows": [], "markdown": f"(no runs for {split})"}
    common = set.intersection(*[set(_goal(r)) for r in runs.values()])
    kind = {"fop": "fop", "fiss": "fiss", "sp": "sp", "rnd": "rnd"}
    rows = []
    lines = ["| run | goal, reachable | collisions (at fault) | emergency steps | p_B | J̄ (common) | J̄ vs FOP-1000 | "
             "SP vs RND, same N and warm start |", "|---|---|---|---|---|---|---|---|"]
    for name, recs in runs.items():
        label = str(recs[0].get("planner", name))
        k = "".join(ch for ch in name.split("_")[0] if ch.isalpha())
        n = int("".join(ch for ch in name.split("_")[0] if ch.isdigit()) or 0)
        row = _row(kind.get(k, k), n, recs, common)
        vs_fop = _cmp(runs["fop1000"], recs) if "fop1000" in runs and name != "fop1000" else None
        vs_rnd = None
        if k == "sp":
            other = name.replace("sp", "rnd", 1).replace("_mix", "")
            if other in runs:
                vs_rnd = _cmp(runs[other], recs)
        ws = name.split("_ws")[1][:3].rstrip("_") if "_ws" in name else None
        shown = label + ("" if ws is None else f", warm start {ws}") + (", uniform share 0.25"
                                                                         if name.endswith("_mix") else "")
        r = {"run": name, "label": label, "warm_start": ws, "n": n, "kind": k,
             "goal_rate_reachable": row["goal_rate_reachable"], "collisions": row["outcomes"].get("collision", 0),
             "collisions_at_fault": row["collisions_at_fault"], "emergency": row["layer_steps"].get("emergency", 0),
             "p_B": row["p_B"], "J_bar": row["J_bar"], "vs_fop1000": vs_fop, "vs_rnd": vs_rnd,
             "n_goal": len(_goal(recs)), "n_reachable": sum(1 for x in recs if x.get("goal_reachable"))}
        rows.append(r)
        lines.append(f"| {shown} | {_pct(r['goal_rate_reachable'])} | {r['collisions']} ({r['collisions_at_fault']}) | "
                     f"{r['emergency']} | {_pct(r['p_B'])} | {r['J_bar']:.1f} | {_fmt_cmp(vs_fop)} | "
                     f"{_fmt_cmp(vs_rnd) if k == 'sp' else ''} |")
    lines.append(f"\nJ̄ (common): over the {len(common)} scenarios in which every run above reached the goal.")
    sp16 = (_cmp(runs["rnd64_wson"], runs["sp16_wson"]) if "rnd64_wson" in runs and "sp16_wson" in runs
            else None)
    return {"split": split, "rows": rows, "n_common": len(common), "markdown": "\n".join(lines),
            "targets": targets(rows, sp16)}


def targets(rows: list, sp16_vs_rnd64=None) -> list:
    """The learned-sampler issue's targets, each (text, met: bool or None when a run is missing)."""
    by = {r["run"]: r for r in rows}

    def g(name, key):
        r = by.get(name)
        return None if r is None else r.get(key)

    out = []
    pb, pb_r = g("sp64_wsoff", "p_B"), g("rnd64_wsoff", "p_B")
    if pb is not None and pb_r is not None:
        out.append((f"warm start off: SP-64 p_B {100 * pb:.1f} % <= 5 % and <= half of RND-64's "
                    f"({100 * pb_r:.1f} %)", pb <= 0.05 and pb <= 0.5 * pb_r))
    pb1 = g("sp1_wsoff", "p_B")
    if pb1 is not None:
        out.append((f"warm start off: SP-1 p_B {100 * pb1:.1f} % <= 20 %", pb1 <= 0.20))
    v = g("sp64_wson", "vs_fop1000")
    if v is not None:
        out.append((f"default: SP-64 J̄ vs FOP-1000 {100 * v['ratio']:+.1f} % <= 0", v["ratio"] <= 0))
    v = g("sp64_wson", "vs_rnd")
    if v is not None:
        out.append((f"default: SP-64 J̄ vs RND-64 {100 * v['ratio']:+.1f} % (CI {100 * v['ci95'][0]:+.1f} … "
                    f"{100 * v['ci95'][1]:+.1f}) <= -3 % with the interval below 0",
                    v["ratio"] <= -0.03 and v["ci95"][1] < 0))
    if sp16_vs_rnd64 is not None:
        pr = sp16_vs_rnd64
        out.append((f"default: SP-16 J̄ vs RND-64 {_fmt_cmp(pr)} <= 0", pr["ratio"] <= 0))
    a, b = g("sp64_wson", "n_goal"), g("fop1000", "n_goal")
    if a is not None and b is not None:
        out.append((f"goals: SP-64 reaches {a} goals, FOP-1000 {b}", a >= b))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python tools/sp_table.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("root", help="folder of sweep runs: ROOT/<split>/<run>/records/*.jsonl")
    ap.add_argument("--splits", default="test,val")
    ap.add_argument("--out", default=None, metavar="FILE.md")
    ap.add_argument("--json", default=None, metavar="FILE.json")
    args = ap.parse_args(argv)
    root = Path(args.root)
    if not root.is_dir():
        print(f"sp_table: {root}: no such folder", file=sys.stderr)
        return 2
    parts, data = [], []
    for split in [s for s in args.splits.split(",") if s]:
        t = split_table(root, split)
        data.append({k: v for k, v in t.items() if k != "markdown"})
        parts.append(f"### {split}\n\n{t['markdown']}\n")
        for text, met in t.get("targets", []):
            parts.append(f"* {'MET' if met else 'missed'}: {text}")
        parts.append("")
    md = "\n".join(parts)
    print(md)
    if args.out:
        Path(args.out).write_text(md + "\n", encoding="utf-8")
    if args.json:
        Path(args.json).write_text(json.dumps(data, indent=2, default=str), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
