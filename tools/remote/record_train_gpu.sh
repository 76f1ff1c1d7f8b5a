#!/usr/bin/env bash
# One device call: record the dense-FOP expert from a carried scene cache (lockstep, CUDA), then
# train the CVAEs on it (tools/remote/train_gpu.sh), within one 10-minute command.  What the README's
# SP results were made with (one H100, 600 train/val scenes, five models side by side).
#
#   carry: .device/warp-1.5.1.tar.xz (../shared/device/make-warp-payload.sh .device) and the cache
#   OUT=$OUT [CACHE=.device/cache] [REC_S=200] [BUDGET=560] [EPOCHS=30] [MODELS="NAME:ABLATION:WIDTH[:ego] ..."]
#       [OVAL=256] [CONFIG=file.toml] [DEVICE=cuda] [NO_PAYLOAD=1] bash tools/remote/record_train_gpu.sh
#   (the cache: python tools/scene_cache.py build --files ... --out DIR, without its chunks/)
set -uo pipefail
T0=$(date +%s)
export PYTHONUNBUFFERED=1 WARP_CACHE_PATH=/tmp/warp_cache
[ -n "${NO_PAYLOAD:-}" ] || { mkdir -p /tmp/site && tar -xJf .device/warp-1.5.1.tar.xz -C /tmp/site; }
export PYTHONPATH=/tmp/site:$PWD WARP_SP_SCENARIOS=/nonexistent
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total --format=csv
RUNS=/tmp/sp_runs; mkdir -p $RUNS/dataset
echo "== record $(date -Is)"
timeout ${REC_S:-240} python -m training.record --splits ${SPLITS:-train,val} --lockstep ${LOCKSTEP:-128} --scene-cache ${CACHE:-.device/cache} \
  --device ${DEVICE:-cuda} --threads 4 --out /tmp/ds ${CONFIG:+--config $CONFIG} 2>&1 | tr '\r' '\n' | grep -v "^record: .*it/s\|scn/s" | tail -25 | tee $RUNS/dataset/record.log
[ -f /tmp/ds/samples.npz ] || python -m training.record --splits train,val --merge-only --out /tmp/ds --resume 2>&1 | tail -3
cp /tmp/ds/manifest.json $RUNS/dataset/config.json 2>/dev/null; cp /tmp/ds/stats.json $RUNS/dataset/summary.json 2>/dev/null
cp /tmp/ds/record.jsonl $RUNS/dataset/record.jsonl 2>/dev/null || true
[ -f /tmp/ds/samples.npz ] || { echo "no dataset recorded"; python -m tools.remote.device_io pack --runs $RUNS --out $OUT 2>/dev/null; exit 3; }
LEFT=$(( (${BUDGET:-570} - ($(date +%s) - T0)) ))
MIN=$(awk -v s=$LEFT 'BEGIN{printf "%.1f", s/60}')
echo "== train $(date -Is), $MIN min left"
bash tools/remote/train_gpu.sh --device ${DEVICE:-cuda} --data /tmp/ds --minutes $MIN --runs $RUNS --out $OUT --epochs ${EPOCHS:-16} \
  --models "${MODELS:-w25:full:0.25 no_gen:no_gen:0.25 std_prior:std_prior:0.25 ego:full:0.25:ego}" \
  --offline-val ${OVAL:-256} --extra "--offline-val-device ${DEVICE:-cuda}"
echo "== done $(date -Is), $(( $(date +%s) - T0 )) s"
ls -la $OUT
