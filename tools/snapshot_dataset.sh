#!/usr/bin/env bash
# A consistent snapshot of a dataset that a recorder is still writing (parts are written atomically,
# one per finished scenario): copies parts/, record.jsonl and manifest.json into SNAP and merges
# samples.npz and stats.json there (python -m training.record --merge-only).  What a training call
# carries: SNAP/samples.npz + manifest.json (+ the scene-cache chunks for the BEV scenes).
#   bash tools/snapshot_dataset.sh DATASET SNAP
set -euo pipefail
src=${1:?usage: DATASET SNAP}; snap=${2:?usage: DATASET SNAP}
[ -f "$src/manifest.json" ] || { echo "snapshot_dataset.sh: $src: no manifest.json (not a dataset)" >&2; exit 2; }
rm -rf "$snap"; mkdir -p "$snap/parts"
cp "$src/manifest.json" "$snap/"
# only parts whose scenario has a record line (finished)
python3 - "$src" "$snap" <<'PY'
import json, shutil, sys
from pathlib import Path
src, snap = Path(sys.argv[1]), Path(sys.argv[2])
lines = [l for l in (src / "record.jsonl").read_text().splitlines() if l.strip().endswith("}")]
ids = {json.loads(l)["scenario_id"] for l in lines}
(snap / "record.jsonl").write_text("\n".join(lines) + "\n")
n = 0
for sid in ids:
    p = src / "parts" / f"{sid}.npz"
    if p.is_file():
        shutil.copy2(p, snap / "parts" / p.name)
        n += 1
print(f"snapshot: {len(ids)} records, {n} parts")
PY
python3 -m training.record --merge-only --out "$snap" | python3 -c "import json,sys; d=json.loads(sys.stdin.read().strip().splitlines()[-1]); print('samples', d['stats']['n_samples'], 'scenarios', d['stats']['n_scenarios'], d['stats']['per_split'])"
