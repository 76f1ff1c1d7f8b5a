#!/usr/bin/env bash
# One device call for the closed loop on the GPU: the CUDA checks of the step kernels, the
# closed-loop benchmark (eval.loop_bench) against P with the kernels and the NumPy checks side by
# side, the peak GPU memory, and a profile of the largest P.
#
#   call:  carry .device and build/caches_tv.tar.gz (the test, val and bundled scene caches:
#          tar -czf build/caches_tv.tar.gz -C build/scene_cache test val bundled);
#          bash tools/remote/loop_bench_gpu.sh
#   env:   P_LIST (default 1024,256,64,16), CHECKS (default kernels,scene), PLANNER / N (fop / 1000),
#          CACHE (default build/scene_cache/test), DEVICE=cpu: a dry run on this machine (bundled cache, small P).
# Results in $OUT: loop_bench.json, loop_bench.log, checks.log, profile.log, gpu_mem.txt (MiB used, every 0.5 s).
set -uo pipefail
: "${OUT:?OUT must name the folder whose files come back}"
export PYTHONUNBUFFERED=1
DEVICE=${DEVICE:-cuda}
ROOT=$PWD
if [ "$DEVICE" != cpu ]; then
  [ -f /tmp/site/warp/__init__.py ] || { mkdir -p /tmp/site && tar -xJf .device/warp-1.5.1.tar.xz -C /tmp/site; }
  export PYTHONPATH=/tmp/site:$ROOT
  [ -d build/scene_cache/test ] || { mkdir -p build/scene_cache && tar -xzf build/caches_tv.tar.gz -C build/scene_cache; }
  CACHE=${CACHE:-build/scene_cache/test}; P_LIST=${P_LIST:-1024,256,64,16}
else
  export PYTHONPATH=$ROOT
  CACHE=${CACHE:-build/scene_cache/bundled}; P_LIST=${P_LIST:-4,1}
fi
export WARP_CACHE_PATH=${WARP_CACHE_PATH:-$ROOT/build/dev/warp_cache}
mkdir -p "$OUT" "$WARP_CACHE_PATH"
{
  echo "== loop_bench_gpu $(date -Is) device $DEVICE cache $CACHE P $P_LIST"
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || true
  python3 -c 'import numpy, torch, warp; print("numpy", numpy.__version__, "torch", torch.__version__, "warp", warp.config.version)'
} 2>&1 | tee "$OUT/loop_bench.log"
MON=
if command -v nvidia-smi >/dev/null; then
  ( while true; do nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits >> "$OUT/gpu_mem.txt"; sleep 0.5; done ) &
  MON=$!
fi
if [ "$DEVICE" != cpu ]; then
  timeout ${CHECKS_S:-180} python3 -m tests.test_cuda > "$OUT/checks.log" 2>&1
  grep -E "^(PASS|FAIL)|passed|step checks|kernel checks" "$OUT/checks.log" | tee -a "$OUT/loop_bench.log"
fi
timeout ${BENCH_S:-420} python3 -m eval.loop_bench --scene-cache "$CACHE" --planner "${PLANNER:-fop}" --n "${N:-1000}" \
  --p "$P_LIST" --checks "${CHECKS:-kernels,scene}" --device "$DEVICE" --threads 1 --out "$OUT/loop_bench.json" 2>&1 \
  | grep -E "^P |rror|wrote" | tee -a "$OUT/loop_bench.log"
timeout ${PROFILE_S:-90} python3 tools/loop_profile.py --scene-cache "$CACHE" --device "$DEVICE" --p "${P_LIST%%,*}" \
  > "$OUT/profile.log" 2>&1
[ -n "$MON" ] && kill "$MON" 2>/dev/null
[ -f "$OUT/gpu_mem.txt" ] && echo "peak GPU memory used: $(sort -n "$OUT/gpu_mem.txt" | tail -1) MiB" | tee -a "$OUT/loop_bench.log"
exit 0
