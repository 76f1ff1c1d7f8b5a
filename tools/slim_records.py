"""Slim copies of closed-loop records for the repository: the outcome fields only (no executed
poses, plans or per-cycle times), one JSON line per run.

``python tools/slim_records.py IN.jsonl OUT.slim.jsonl``
"""
from __future__ import annotations

import json
import sys

KEYS = ("scenario_id", "planner", "success", "reason", "goal_reached", "goal_reachable", "planner_failed",
        "first_fail_cycle", "n_cycles", "final_step", "n_fallback", "J_total", "mean_plan_cost", "v_target", "goal",
        "goal_timing", "path_end_reached", "start_off_road", "n_layers", "collision", "min_obstacle_distance",
        "min_ttc_s")
#: kept where a run was validated (eval.sweep --validate commonroad)
OPTIONAL_KEYS = ("cr_valid", "cr_collision_free", "cr_feasible", "cr_reason")


def main(argv: list) -> int:
    if len(argv) != 2:
        print("usage: python tools/slim_records.py IN.jsonl OUT.slim.jsonl", file=sys.stderr)
        return 2
    try:
        with open(argv[0]) as f, open(argv[1], "w") as out:
            for line in f:
                if line.strip():
                    r = json.loads(line)
                    out.write(json.dumps({**{k: r.get(k) for k in KEYS},
                                          **{k: r[k] for k in OPTIONAL_KEYS if k in r}}) + "\n")
    except (OSError, json.JSONDecodeError) as e:
        print(f"slim_records: {argv[0]}: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
