#!/usr/bin/env bash
# The learned-sampler table in one device call: FOP, FISS+, RND and SP closed loops of whole
# splits, from their scene caches, as parallel processes (one CPU core each, one GPU shared).
#
#   OUT=DIR [CKPT=FILE.pt] [SPLITS="test val"] [NS="1,16,64"] [MIX_NS="16,64"] [MIX_SHARE=0.25] [ONLY=REGEX]
#   [JOBS=14] [P=64] [DEVICE=cuda]
#   [BENCH=1] [CHECKS=1] bash tools/remote/sp_table_gpu.sh
#
# Runs per split: fop=1000, fop=125, fiss=1000 (per scenario: FISS+ has no lockstep), and for
# rnd and sp every N of NS with the warm start on (ours, the default) and off (the paper's SP),
# each its own `python -m eval.sweep` process (lockstep P), longest first; and SP at every N of
# MIX_NS with the warm start off and the uniform share MIX_SHARE (--sp-uniform-share: SP's
# defensive mixture).  ONLY: run just the runs whose name (split/run) matches this regex.
# The finished runs are packed into $OUT every 60 s, so a call cut short still brings them back.  With BENCH=1 the
# evaluator batch benchmark (eval.bench, numpy and torch inputs) runs first, alone on the machine;
# with CHECKS=1 the CUDA checks (python -m tests.test_cuda, bundled cache) run beside the sweeps.
# Comes back in $OUT: table.tgz (every run folder: manifest, table, records; split into
# table.tgz.NN where larger than 15 MiB), sweeps.log, and bench/checks logs.
# DEVICE=cpu JOBS=2 NS=1 SPLITS=test LIMIT=3 runs every step on the CPU with tiny sizes.
set -uo pipefail
: "${OUT:?OUT must name the folder whose files come back}"
export PYTHONUNBUFFERED=1 WARP_SP_SCENARIOS=/nonexistent
export WARP_CACHE_PATH="${WARP_CACHE_PATH:-$PWD/.warp_cache}"
if [ -f .device/warp-1.5.1.tar.xz ] && ! python3 -c "import warp" 2>/dev/null; then
  mkdir -p /tmp/site && tar -xJf .device/warp-1.5.1.tar.xz -C /tmp/site
  export PYTHONPATH="/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH}"
fi
DEVICE=${DEVICE:-cuda}; JOBS=${JOBS:-14}; P=${P:-64}; NS=${NS:-1,16,64}; SPLITS=${SPLITS:-test val}
MIX_NS=${MIX_NS:-16,64}; MIX_SHARE=${MIX_SHARE:-0.25}
RUNS=${RUNS:-/tmp/sp_table}; mkdir -p "$RUNS" "$OUT"
CK=${CKPT:+--checkpoint $CKPT}
LIM=${LIMIT:+--limit $LIMIT}
T0=$(date +%s)
{
  echo "== sp_table_gpu $(date -Is) device $DEVICE, $(nproc) cores, jobs $JOBS, P $P, checkpoint ${CKPT:-bundled}"
  command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
  python3 -c 'import numpy, torch, warp; print("numpy", numpy.__version__, "torch", torch.__version__, "warp", warp.__version__)'
} 2>&1 | tee "$OUT/sweeps.log"

if [ "${BENCH:-0}" = 1 ]; then  # alone on the machine: nothing else runs during it
  timeout 200 python3 -m eval.bench --devices "$DEVICE" --n 19040 --obstacles 20 --modes grid,random --inputs numpy,torch \
    --repeats 50 --no-peer --no-plan --no-fiss --lean-n 1 --no-cycle --batch-n 19040 --batch-p 1,16,256 \
    --batch-repeats 30 --out "$OUT/bench_batch.json" > "$OUT/bench.log" 2>&1
  echo "== bench rc=$? $(( $(date +%s) - T0 )) s" | tee -a "$OUT/sweeps.log"
fi

# the kernels compiled once, before the parallel processes start
python3 - "$DEVICE" <<'EOF' 2>&1 | tail -2 | tee -a "$OUT/sweeps.log"
import sys
from warp_sp.app.cli import init_warp_quietly
from warp_sp.core.evaluator import prepare_kernels
init_warp_quietly()
prepare_kernels(sys.argv[1])
print("kernels ready on", sys.argv[1])
EOF

if [ "${CHECKS:-0}" = 1 ]; then
  (WARP_SP_BUNDLED_CACHE=build/scene_cache/bundled timeout 400 python3 -m tests.test_cuda > "$OUT/test_cuda.log" 2>&1;
   echo "== CUDA checks rc=$?" >> "$OUT/test_cuda.log") &
  CHECK_PID=$!
fi

jobs_file="$RUNS/jobs.txt"; : > "$jobs_file"
rev_ns=$(echo ${NS//,/ } | tr ' ' '\n' | sort -n -r | tr '\n' ' ')
for split in $SPLITS; do  # in order: a call cut short has the first split whole; large N first
  cache=build/scene_cache/$split
  [ -f "$cache/index.json" ] || { echo "sp_table_gpu.sh: $cache: no scene cache" | tee -a "$OUT/sweeps.log"; exit 2; }
  common="--scenarios $split --scene-cache $cache --device $DEVICE --threads 1 --no-figures $LIM"
  echo "$split/fiss1000 $common --planners fiss --n fiss=1000 --workers 1" >> "$jobs_file"
  for n in $rev_ns; do
    for kind in sp rnd; do
      for ws in on off; do
        echo "$split/${kind}${n}_ws$ws $common --lockstep $P --planners $kind --n $kind=$n --warm-start $ws $CK" >> "$jobs_file"
      done
    done
  done
  for n in ${MIX_NS//,/ }; do  # SP with a uniform share (its defensive mixture), warm start off
    echo "$split/sp${n}_wsoff_mix $common --lockstep $P --planners sp --n sp=$n --warm-start off --sp-uniform-share $MIX_SHARE $CK" >> "$jobs_file"
  done
  echo "$split/fop1000 $common --lockstep $P --planners fop --n fop=1000" >> "$jobs_file"
  echo "$split/fop125 $common --lockstep $P --planners fop --n fop=125" >> "$jobs_file"
done
sed -i 's/[[:space:]]*$//' "$jobs_file"  # no trailing blanks: xargs -L would join such a line to the next
if [ -n "${ONLY:-}" ]; then grep -E "^(${ONLY})" "$jobs_file" > "$jobs_file.only"; mv "$jobs_file.only" "$jobs_file"; fi
echo "== $(wc -l < "$jobs_file") runs" | tee -a "$OUT/sweeps.log"
run_one() {
  name=$1; shift
  mkdir -p "$RUNS/$(dirname "$name")"
  t0=$(date +%s.%N)
  python3 -m eval.sweep "$@" --out "$RUNS/$name" > "$RUNS/$name.log" 2>&1
  rc=$?
  echo "$name rc=$rc wall $(awk -v a="$t0" -v b="$(date +%s.%N)" 'BEGIN { printf "%.1f", b - a }') s"
}
export -f run_one
export RUNS
pack() {  # the finished runs (those with a table.json) into $OUT/table.tgz, atomically
  local done_runs
  done_runs=$(cd "$RUNS" && ls -d */*/table.json 2>/dev/null | xargs -r -n1 dirname)
  [ -n "$done_runs" ] || return 0
  (cd "$RUNS" && tar czf "$OUT/.table.tgz.tmp" --exclude='*.log' $done_runs) && mv "$OUT/.table.tgz.tmp" "$OUT/table.tgz"
}
( while sleep 60; do pack; done ) &
PACKER=$!
xargs -P "$JOBS" -L 1 bash -c 'run_one "$@"' _ < "$jobs_file" 2>&1 | tee -a "$OUT/sweeps.log"
kill "$PACKER" 2>/dev/null; wait "$PACKER" 2>/dev/null
[ -n "${CHECK_PID:-}" ] && wait "$CHECK_PID"
tail -3 "$OUT/test_cuda.log" 2>/dev/null | tee -a "$OUT/sweeps.log"
for f in "$RUNS"/*/*.log; do  # the last lines of each run's log
  echo "-- $f"; grep -v "scn/s\|it/s" "$f" | tail -3
done >> "$OUT/sweeps.log" 2>&1
pack
size=$(stat -c %s "$OUT/table.tgz")
if [ "$size" -gt $((15 * 1024 * 1024)) ]; then
  split -b 15M -d "$OUT/table.tgz" "$OUT/table.tgz." && rm "$OUT/table.tgz"
fi
echo "== done $(( $(date +%s) - T0 )) s, table $((size / 1024)) KiB" | tee -a "$OUT/sweeps.log"
