#!/usr/bin/env bash
# The one device script: everything a GPU session measures, in one call.
#
#   1. the CUDA checks (python -m tests.test_cuda: oracle on CUDA, captured graph == eager);
#   2. the evaluator benchmark, eager and captured side by side (python -m eval.bench);
#   3. the Sparse Planner stage timing, eager and captured evaluator (python -m eval.sp_timing).
#
# Usage, from the checkout root (warp, torch, numpy, scipy importable; no commonroad or shapely needed):
#   OUT=results/gpu tools/remote/gpu_session.sh          # on the GPU machine
#   OUT=/tmp/gpu_dry tools/remote/gpu_session.sh --cpu   # dry run of the same steps on the CPU, tiny sizes
# Writes into $OUT (default results/gpu): gpu_session.log, test_cuda.log, bench_<dev>.json,
# sp_timing_<dev>.json.  Exit code: that of the CUDA checks (the benchmarks still run).
set -uo pipefail
mode=${1:-gpu}
out=${OUT:-results/gpu}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
export WARP_CACHE_PATH=${WARP_CACHE_PATH:-/tmp/warp_sp_cache}
problem=${PROBLEM:-build/sp_timing/DEU_Flensburg-15_1_T-1.npz}  # python -m eval.sp_timing --export data/scenarios/DEU_Flensburg-15_1_T-1.xml.gz build/sp_timing/DEU_Flensburg-15_1_T-1.npz
if [ "$mode" = "--cpu" ]; then
  dev=cpu
  bench_args=(--devices cpu --n 1,125 --obstacles 20 --modes grid,random --inputs numpy --repeats 5
              --no-peer --no-fiss --plan-n 125 --batch-n 125 --batch-p 1,2 --cpu-threads 1)
  sp_args=(--device cpu --n 8 --cycles 3 --warmup 1 --threads 1)
else
  dev=cuda
  bench_args=(--devices cuda --n 1,64,1000,19040 --obstacles 0,20 --modes grid,random --inputs torch,numpy
              --repeats 100 --max-case-s 10 --no-peer --no-fiss --plan-n 1000,19040 --lean-n 1,64
              --batch-p 1,16,256 --batch-repeats 20 --cpu-threads 1)
  sp_args=(--device cuda --n 1,64,125 --cycles 40 --warmup 5 --threads 1)
fi
status=0
{
  echo "== $(date -Is) gpu_session ($mode), commit ${WARP_SP_COMMIT:-$(git rev-parse HEAD 2>/dev/null || echo unknown)}"
  command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv
  python -c "import sys, numpy, torch, warp; print('python', sys.version.split()[0], 'numpy', numpy.__version__, \
'torch', torch.__version__, 'warp', warp.config.version, 'cuda', torch.cuda.is_available())"
  echo "== CUDA checks"
} 2>&1 | tee "$out/gpu_session.log"
python -m tests.test_cuda 2>&1 | tee "$out/test_cuda.log" | tee -a "$out/gpu_session.log"
status=${PIPESTATUS[0]}
{
  echo "== evaluator benchmark"
  python -m eval.bench "${bench_args[@]}" --out "$out/bench_$dev.json"
  echo "== SP stage timing"
  python -m eval.sp_timing --problem "$problem" "${sp_args[@]}" --out "$out/sp_timing_$dev.json"
  echo "== done $(date -Is), CUDA checks rc=$status"
} 2>&1 | tee -a "$out/gpu_session.log"
exit "$status"
