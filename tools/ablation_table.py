"""The ablation table: goal rates, collisions, the safety margin, N_fail, p_B and J̄ over the
common goal set of several closed-loop runs (one planner and N each), from their records.

``python tools/ablation_table.py NAME=RUN/records/<planner>.jsonl [NAME=...]``

Each row is ``eval.sweep``'s table row (``_row``) of one run, with J̄ and J̄ plan over the
scenarios in which every given run reached the goal, so the rows are comparable (each run's own
table.md uses its own set).  The planner kind (and so whether p_B applies) comes from the
records' "planner" label (e.g. "SP-64").  Prints a Markdown table.  Collisions are given as
"all (at fault)" (``warp_sp.sim.closed_loop.classify_collision``; records without the classification
count as at fault).  The last column compares each run's J̄ with the first run's over the same
scenarios (``warp_sp.app.results.paired_ratio``): the ratio of the means with its paired-bootstrap
95 % interval, and in how many scenarios the run's J is lower / higher.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def load(path: str) -> list:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.1f} %"


def main(argv: list) -> int:
    if not argv or any("=" not in a for a in argv):
        print("usage: python tools/ablation_table.py NAME=records.jsonl [NAME=records.jsonl ...]", file=sys.stderr)
        return 2
    runs = {}
    for a in argv:
        name, path = a.split("=", 1)
        try:
            runs[name] = load(path)
        except OSError as e:
            print(f"ablation_table: {path}: {e.strerror}", file=sys.stderr)
            return 2
    from eval.sweep import _row, _specs
    from warp_sp.app.results import paired_ratio
    kind_of = {s.label: k for k, s in _specs().items()}
    common = set.intersection(*[{r["scenario_id"] for r in recs if r.get("reason") == "goal_reached"
                                 and r.get("J_total") is not None} for recs in runs.values()])
    if not common:
        print("ablation_table: no scenario in which every run reached the goal; nothing to compare", file=sys.stderr)
        return 2
    print(f"common goal set: {len(common)} scenarios in which every run reached the goal\n")
    print("| run | goal, reachable | goal | success | collisions (at fault) | gap < 0.5 m | emergency steps | N_fail "
          "| p_B | J̄ (common) | J̄ plan (common) | J̄ vs the first run (95 % CI; lower / higher) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    ids = sorted(common)
    first = None
    for name, recs in runs.items():
        by_id = {r["scenario_id"]: r["J_total"] for r in recs if r["scenario_id"] in common}
        js = [by_id[i] for i in ids]
        if first is None:
            first, cmp = js, "–"
        else:
            pr = paired_ratio(first, js)
            cmp = (f"{100 * pr['ratio']:+.1f} % ({100 * pr['ci95'][0]:+.1f} … {100 * pr['ci95'][1]:+.1f} %; "
                   f"{pr['lower']} / {pr['higher']})")
        label, _, n = str(recs[0].get("planner", "")).rpartition("-")
        row = _row(kind_of.get(label, label.lower()), int(n) if n.isdigit() else 0, recs, common)
        print(f"| {name} | {_pct(row['goal_rate_reachable'])} | {_pct(row['goal_rate'])} | {_pct(row['success_rate'])} | "
              f"{row['outcomes'].get('collision', 0)} ({row['collisions_at_fault']}) | {_pct(row['close_share'])} | "
              f"{row['layer_steps'].get('emergency', 0)} | {_pct(row['N_fail'])} | "
              f"{_pct(row['p_B'])} | {row['J_bar']:.1f} | {row['J_plan_bar']:.1f} | {cmp} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
