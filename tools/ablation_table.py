"""The ablation table: goal rates, collisions, N_fail, p_B and J̄ over the common-success set of
several closed-loop runs (one planner and N each), from their records.

``python tools/ablation_table.py NAME=RUN/records/<planner>.jsonl [NAME=...]``

J̄ and J̄ plan are over the scenarios that every given run completes successfully, so the rows
are comparable (each run's own table.md uses its own set).  p_B is reported for names that
start with "SP".  Prints a Markdown table.
"""
from __future__ import annotations

import json
import sys

import numpy as np


def load(path: str) -> dict:
    with open(path) as f:
        return {r["scenario_id"]: r for r in (json.loads(line) for line in f if line.strip())}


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
    common = set.intersection(*[{s for s, r in v.items() if r["success"] and r.get("J_total") is not None}
                                for v in runs.values()])
    print(f"common-success set: {len(common)} scenarios\n")
    print("| run | goal | goal, reachable | collisions | N_fail | p_B | J̄ (common) | J̄ plan (common) |")
    print("|---|---|---|---|---|---|---|---|")
    for name, v in runs.items():
        r = list(v.values())
        reach = [x for x in r if x.get("goal_reachable")]
        cyc = sum(int(x.get("n_cycles", 0)) for x in r)
        fb = sum(int(x.get("n_fallback", 0) or 0) for x in r)
        pb = f"{100 * fb / cyc:.1f} %" if name.startswith("SP") and cyc else "–"
        J = np.mean([v[s]["J_total"] for s in common]) if common else float("nan")
        Jp = np.mean([v[s]["mean_plan_cost"] for s in common]) if common else float("nan")
        print(f"| {name} | {100 * sum(x['goal_reached'] for x in r) / len(r):.1f} % | "
              f"{100 * sum(x['goal_reached'] for x in reach) / max(1, len(reach)):.1f} % | "
              f"{sum(x['reason'] == 'collision' for x in r)} | "
              f"{100 * sum(bool(x.get('planner_failed')) for x in r) / len(r):.1f} % | {pb} | {J:.1f} | {Jp:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
