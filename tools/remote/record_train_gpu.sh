#!/usr/bin/env bash
# One device call: record the dense-FOP expert (with its label sets) from a carried scene cache
# (lockstep, CUDA), render the BEV store once, then train the CVAEs side by side on it
# (tools/remote/train_gpu.sh), within one 10-minute command.
#
#   carry: .device/warp-1.5.1.tar.xz (../shared/device/make-warp-payload.sh .device) and the cache
#   OUT=$OUT [CACHE=build/scene_cache/train] [SPLITS=train] [REC_MIN=3] [BUDGET=570] [EPOCHS=6]
#       [MODELS="NAME:ABLATION:WIDTH[:ego|egov|-[:FREE_NATS[:ARGS]]] ..."] [TRAIN_EXTRA="..."]
#       [LABELS=16] [DEVICE=cuda] [NO_PAYLOAD=1] bash tools/remote/record_train_gpu.sh
# The recording starts no scenario after REC_MIN minutes (training.record --start-minutes, with
# --order hashed: a cut recording is a spread sample of the split); the dataset folder's parts,
# manifest and records come back in $OUT/dataset.tgz (merge them here with
# `training.record --merge-only --problems-from CACHE`), the runs as tools/remote/device_io.py packs them.
# DEVICE=cpu NO_PAYLOAD=1 runs every step on the CPU (LIMIT=K scenarios, tiny models: a dry run).
set -uo pipefail
T0=$(date +%s)
export PYTHONUNBUFFERED=1 WARP_SP_SCENARIOS=/nonexistent
export WARP_CACHE_PATH="${WARP_CACHE_PATH:-/tmp/warp_cache}"
if [ -z "${NO_PAYLOAD:-}" ]; then
  mkdir -p /tmp/site && tar -xJf .device/warp-1.5.1.tar.xz -C /tmp/site
  export PYTHONPATH="/tmp/site:$PWD"
fi
DEVICE=${DEVICE:-cuda}
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
RUNS=${RUNS:-/tmp/sp_runs}; DS=${DS:-/tmp/ds}; mkdir -p "$RUNS/dataset" "$OUT"
echo "== record $(date -Is)"
python3 -m training.record --splits "${SPLITS:-train}" --lockstep "${LOCKSTEP:-256}" --scene-cache "${CACHE:-build/scene_cache/train}" \
  --device "$DEVICE" --threads 4 --out "$DS" --labels "${LABELS:-16}" --order hashed --start-minutes "${REC_MIN:-3}" \
  ${LIMIT:+--limit $LIMIT} ${CONFIG:+--config $CONFIG} 2>&1 | tr '\r' '\n' | grep -v "it/s\|scn/s" | tail -4 | tee "$RUNS/dataset/record.log"
[ -f "$DS/samples.npz" ] || { echo "no dataset recorded"; exit 3; }
(cd "$DS" && tar czf "$OUT/dataset.tgz" manifest.json stats.json record.jsonl parts 2>/dev/null)
cp "$DS/manifest.json" "$RUNS/dataset/config.json"; cp "$DS/stats.json" "$RUNS/dataset/summary.json" 2>/dev/null
echo "== recorded in $(( $(date +%s) - T0 )) s: $(python3 -c "import numpy as np; z=np.load('$DS/samples.npz'); print(len(z['label']), 'samples of', len(z['scenario_ids']), 'scenarios')")"
LEFT=$(( ${BUDGET:-570} - ($(date +%s) - T0) ))
MIN=$(awk -v s="$LEFT" 'BEGIN { printf "%.2f", s / 60 }')
DSIZE=$(( ($(stat -c %s "$OUT/dataset.tgz") + 1048575) / 1048576 ))
echo "== train $(date -Is), $MIN min left"
SMALL=(); [ "$DEVICE" = cpu ] && SMALL=(--batch 8)
EXTRA="--keep-epochs --val-best-of 64 --lr-horizon budget ${TRAIN_EXTRA:-}"
[ "$DEVICE" = cpu ] && EXTRA="$EXTRA --max-train-batches 3 --max-val-batches 2"
OUT_RESERVE_FILES=1 OUT_RESERVE_MIB=$DSIZE bash tools/remote/train_gpu.sh --device "$DEVICE" --data "$DS" --minutes "$MIN" \
  --runs "$RUNS" --out "$OUT" --epochs "${EPOCHS:-6}" --bev-store /tmp/bev.npy --no-smoke "${SMALL[@]}" \
  --models "${MODELS:-ml:full:0.25:egov:3:--labels-per-scene=4,--gen-samples=8 base:full:0.25:egov:3}" \
  --extra "$EXTRA"
echo "== done $(date -Is), $(( $(date +%s) - T0 )) s"
ls -la "$OUT"
