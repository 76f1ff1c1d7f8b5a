#!/usr/bin/env bash
# A consistent snapshot of one or more datasets that recorders are still writing (parts are written
# atomically, one per finished scenario): copies the finished scenarios' parts/ and record lines into
# SNAP and merges samples.npz and stats.json there (python -m training.record --merge-only).  Several
# DATASETs (e.g. one recorder per split, running side by side) must hold the same expert: their
# manifests must agree on everything but the counts; a scenario recorded in two of them is taken once
# (from the first).  What a training call carries: SNAP/samples.npz + manifest.json (+ the
# scene-cache chunks for the BEV scenes).
#   bash tools/remote/snapshot_dataset.sh DATASET [DATASET ...] SNAP
set -euo pipefail
[ $# -ge 2 ] || { echo "usage: bash tools/remote/snapshot_dataset.sh DATASET [DATASET ...] SNAP" >&2; exit 2; }
snap=${!#}
srcs=("${@:1:$#-1}")
for src in "${srcs[@]}"; do
  [ -f "$src/manifest.json" ] || { echo "snapshot_dataset.sh: $src: no manifest.json (not a dataset)" >&2; exit 2; }
done
rm -rf "$snap"; mkdir -p "$snap/parts"
python3 - "$snap" "${srcs[@]}" <<'PY'
import json, shutil, sys
from pathlib import Path
snap, srcs = Path(sys.argv[1]), [Path(s) for s in sys.argv[2:]]
VARYING = {"counts", "splits", "lockstep", "wall_s_this_run", "cycles_this_run", "cycles_per_s_this_run",
           "scene_cache", "n_files", "workers", "order", "code_commit", "created", "command", "threads", "runner", "stats", "selection", "limit"}
def expert(m):
    return {k: v for k, v in m.items() if k not in VARYING}
manifests = [json.loads((s / "manifest.json").read_text()) for s in srcs]
for s, m in zip(srcs[1:], manifests[1:]):
    a, b = expert(manifests[0]), expert(m)
    diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    if diff:
        sys.exit(f"snapshot_dataset.sh: {s}: another expert than {srcs[0]} (manifest differs in {', '.join(diff)})")
shutil.copy2(srcs[0] / "manifest.json", snap / "manifest.json")
seen, lines, n = set(), [], 0
for src in srcs:
    rec = src / "record.jsonl"
    for l in (rec.read_text().splitlines() if rec.is_file() else []):
        if not l.strip().endswith("}"):
            continue  # a line being written
        sid = json.loads(l)["scenario_id"]
        if sid in seen:
            continue
        seen.add(sid)
        lines.append(l)
        p = src / "parts" / f"{sid}.npz"
        if p.is_file():
            shutil.copy2(p, snap / "parts" / p.name)
            n += 1
(snap / "record.jsonl").write_text("\n".join(lines) + ("\n" if lines else ""))
print(f"snapshot: {len(lines)} records, {n} parts from {len(srcs)} dataset(s)")
PY
python3 -m training.record --merge-only --out "$snap" | python3 -c "import json,sys; d=json.loads(sys.stdin.read().strip().splitlines()[-1]); print('samples', d['stats']['n_samples'], 'scenarios', d['stats']['n_scenarios'], d['stats']['per_split'])"
