#!/usr/bin/env bash
# One device call: GPU evaluator checks + benchmark (alone on the GPU), then the CVAE and its two
# ablations trained in parallel, then the SP stage timing with the new checkpoint.  Outputs in $OUT.
# Usage (device machine, repo root): bash training/gpu_session.sh DATA_DIR TRAIN_MINUTES COMMIT
set -uo pipefail
DATA=${1:-.devdata}; MIN=${2:-5}; COMMIT=${3:-unknown}
mkdir -p /tmp/site && tar -xJf .device/warp-1.5.1.tar.xz -C /tmp/site
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1 WARP_SP_COMMIT=$COMMIT WARP_CACHE_PATH=/tmp/wcache
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
W="--width-mult 0.5 --batch-size 256 --epochs ${EPOCHS:-20} --amp --workers 3 --device cuda --max-minutes $MIN --no-progress --seed 0"
python eval/gpu_check.py cuda:0 > /tmp/gpu_check.log 2>&1; tail -3 /tmp/gpu_check.log
python -m eval.bench --devices cuda --no-peer --no-fiss --repeats 30 --out /tmp/bench_cuda.json > /tmp/bench.log 2>&1
tail -45 /tmp/bench.log
# the GPU is idle again: train the three variants concurrently (the bench above ran alone)
for ab in full no_gen std_prior; do
  python -m training.train --data "$DATA" --out /tmp/train_$ab --ablation $ab $W > /tmp/train_$ab.log 2>&1 &
done
python -m training.train --data "$DATA" --out /tmp/train_ego --ablation full --ego-state $W > /tmp/train_ego.log 2>&1 &
wait
for ab in full no_gen std_prior ego; do echo "== $ab"; tail -4 /tmp/train_$ab.log; done
python -m eval.sp_timing --problem results/sp_timing/DEU_Flensburg-15_1_T-1.npz --checkpoint /tmp/train_full/best_fp16.pt \
  --device cuda:0 --n 1,8,16,64,125,216,512,1000 --cycles 100 --out /tmp/sp_timing_cuda.json 2>&1 | tail -10
mkdir -p /tmp/pack && cp /tmp/*.log /tmp/bench_cuda.json /tmp/sp_timing_cuda.json /tmp/pack/ 2>/dev/null
for ab in full no_gen std_prior ego; do cp /tmp/train_$ab/history.jsonl /tmp/pack/history_$ab.jsonl 2>/dev/null; done
tar -czf $OUT/gpu_results.tgz -C /tmp/pack .
cp /tmp/train_full/best_fp16.pt $OUT/full_best_fp16.pt 2>/dev/null
cp /tmp/train_ego/best_fp16.pt $OUT/ego_best_fp16.pt 2>/dev/null
ls -la $OUT
