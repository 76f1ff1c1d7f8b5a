#!/usr/bin/env bash
# Short device call (what was left of the session's device budget): GPU checks, a reduced
# evaluator benchmark, the paper CVAE and the ego-state variant trained side by side, SP timing.
set -uo pipefail
DATA=${1:-.devdata}; MIN=${2:-3}; COMMIT=${3:-unknown}
mkdir -p /tmp/site && tar -xJf .device/warp-1.5.1.tar.xz -C /tmp/site
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 WARP_SP_COMMIT=$COMMIT WARP_CACHE_PATH=/tmp/wcache
nvidia-smi --query-gpu=name --format=csv,noheader
W="--width-mult 0.5 --batch-size 256 --epochs ${EPOCHS:-10} --amp --workers 7 --device cuda --max-minutes $MIN --no-progress --seed 0"
python -m eval.bench --devices cuda --n 1,64,1000,19040 --obstacles 0,20 --modes grid,random --inputs torch \
  --no-peer --no-fiss --repeats 20 --batch-p 1,16,256 --out /tmp/bench_cuda.json > /tmp/bench.log 2>&1; tail -30 /tmp/bench.log; cp /tmp/bench_cuda.json $OUT/
# the benchmark ran alone on the GPU; now train (and check correctness meanwhile)
python -m training.train --data "$DATA" --out /tmp/train_full --ablation full $W > /tmp/train_full.log 2>&1 &
python -m training.train --data "$DATA" --out /tmp/train_ego --ablation full --ego-state $W > /tmp/train_ego.log 2>&1 &
python eval/gpu_check.py cuda:0 > /tmp/gpu_check.log 2>&1; tail -2 /tmp/gpu_check.log; cp /tmp/gpu_check.log $OUT/
wait
for ab in full ego; do echo "== $ab"; tail -3 /tmp/train_$ab.log | cut -c1-300; cp /tmp/train_$ab/best_fp16.pt $OUT/${ab}_best_fp16.pt; cp /tmp/train_$ab/history.jsonl $OUT/history_$ab.jsonl; done
python -m eval.sp_timing --problem results/sp_timing/DEU_Flensburg-15_1_T-1.npz --checkpoint /tmp/train_full/best_fp16.pt \
  --device cuda:0 --n 1,8,16,64,125 --cycles 60 --out /tmp/sp_timing_cuda.json 2>&1 | tail -6
cp /tmp/sp_timing_cuda.json $OUT/ 2>/dev/null; tar -czf $OUT/logs.tgz /tmp/*.log 2>/dev/null
