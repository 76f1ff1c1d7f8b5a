#!/usr/bin/env bash
# Minimal device call: evaluator benchmark (alone), CUDA correctness checks, SP stage timing.
set -uo pipefail
CKPT=${1:-.devdata/ckpt.pt}; COMMIT=${2:-unknown}
mkdir -p /tmp/site && tar -xJf .device/warp-1.5.1.tar.xz -C /tmp/site
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 WARP_SP_COMMIT=$COMMIT WARP_CACHE_PATH=/tmp/wcache
nvidia-smi --query-gpu=name --format=csv,noheader
python -m eval.bench --devices cuda --n 1,64,125,1000,19040 --obstacles 0,20 --modes grid,random --inputs torch \
  --no-peer --no-fiss --repeats 20 --batch-p 1,16,256 --out $OUT/bench_cuda.json > $OUT/bench_cuda.log 2>&1; tail -25 $OUT/bench_cuda.log
python -m eval.sp_timing --problem results/sp_timing/DEU_Flensburg-15_1_T-1.npz --checkpoint $CKPT \
  --device cuda:0 --n 1,8,16,64,125 --cycles 60 --out $OUT/sp_timing_cuda.json 2>&1 | tail -6
python eval/gpu_check.py cuda:0 > $OUT/gpu_check.log 2>&1; tail -2 $OUT/gpu_check.log
