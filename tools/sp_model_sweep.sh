#!/usr/bin/env bash
# The closed loop of several SP checkpoints on the whole usable test split, lockstep from the scene
# cache, one run per (model, N, warm start), records under OUT/<model>/ (what the README's SP
# ablation and N tables are made from; tools/ablation_table.py turns them into one table).
#
#   bash tools/sp_model_sweep.sh OUT "NS" WARM NAME=CKPT [NAME=CKPT ...]
#       NS    SP sample counts, e.g. "64" or "1,8,16,64,125"
#       WARM  on (ours, the default) | off (the paper's SP)
#   env: CACHE (default build/scene_cache/test; python tools/scene_cache.py build --splits test
#        --out build/scene_cache/test), P (lockstep batch, default 64), THREADS (default 2),
#        TEMPERATURE (the prior's sampling temperature, --sp-temperature; default 1, the paper; a run
#        with another one goes to OUT/<model>_t<TEMPERATURE>[_nowarm]), SCENARIOS (default test),
#        RESUME (non-empty: --resume, continue runs that were cut short)
set -euo pipefail
out=${1:?usage: OUT NS WARM NAME=CKPT ...}; ns=${2:?NS}; warm=${3:?WARM on|off}; shift 3
[ $# -ge 1 ] || { echo "sp_model_sweep.sh: no NAME=CKPT given" >&2; exit 2; }
case "$warm" in on|off) ;; *) echo "sp_model_sweep.sh: WARM must be on or off, got '$warm'" >&2; exit 2;; esac
cache=${CACHE:-build/scene_cache/test}
[ -f "$cache/index.json" ] || { echo "sp_model_sweep.sh: $cache: no scene cache (build it first)" >&2; exit 2; }
for spec in "$@"; do
  name=${spec%%=*}; ckpt=${spec#*=}
  [ -f "$ckpt" ] || { echo "sp_model_sweep.sh: $ckpt: no such checkpoint" >&2; exit 2; }
  dir="$out/$name"
  tau=${TEMPERATURE:-1}
  [ "$tau" != 1 ] && dir="${dir}_t$tau"
  [ "$warm" = off ] && dir="${dir}_nowarm"
  echo "== $(date -Is) $name ($ckpt) N=$ns warm start $warm temperature $tau -> $dir"
  python3 -m eval.sweep --scenarios "${SCENARIOS:-test}" --scene-cache "$cache" --lockstep "${P:-64}" --threads "${THREADS:-2}" \
    --planners sp --n "sp=$ns" --checkpoint "$ckpt" --warm-start "$warm" --sp-temperature "$tau" --out "$dir" \
    ${RESUME:+--resume} --no-figures 2>&1 | tail -3
done
