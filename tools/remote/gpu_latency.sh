#!/usr/bin/env bash
# One device call for the latency work (issue 13): this tree against a baseline tree, in the same run.
#
#   here:  rm -rf build/base && mkdir -p build/base && git archive <BASE> warp_sp kernels eval tests tools \
#              results/sp_timing | tar -x -C build/base
#   call:  carry .device, build/base, build/scene_cache/bundled;  BASE_COMMIT=<BASE> bash tools/remote/gpu_latency.sh [STAGES]
#          (BASE_COMMIT names the baseline in its JSON files, which git would otherwise give this tree's commit)
#
# STAGES (default "profile checks bench sp"), each bounded by its own timeout, results in $OUT as soon
# as each exists:
#   profile  tools/gpu_profile.py for this tree and the baseline -> profile_{new,base}.{json,log}
#   bounds   this tree's profile with other CUDA launch bounds (BOUNDS_VARIANTS) -> profile_bounds{1,2,..}.*
#   ncu      Nsight Compute sections of candidate_steps / _sums (where ncu exists) -> ncu.log
#   walk     tools/walk_ablation.py (parts of the walk kernel)   -> walk_ablation.{json,log}
#   checks   python -m tests.test_cuda (this tree)               -> test_cuda.log
#   bench    python -m eval.bench, this tree then the baseline   -> bench_{new,base}.json
#   sp       python -m eval.sp_timing, this tree (the default SP, then the paper's: no warm start, temperature 1,
#            as the baseline's sp_timing runs it, then an untrained full-width CVAE), then the baseline
#            -> sp_timing_{new,new_paper,new_w1,base}.json
# Everything but gpu_latency.log is appended to $OUT/latency.tar after each stage (a call brings back
# at most 8 files).
# PROFILE_ORDERS="natural lon": the profile stage also runs this tree in those thread orders;
# ALT_TREES="build/alt1 ...": the profile stage also runs these copies of the tree (with ALT_ARGS);
# PROFILE_ARGS: more arguments for this tree's first profile (e.g. --walk-block-dims 128; at most 256, the walk's launch bounds).
# DEVICE=cpu: a dry run of every stage on the CPU with tiny sizes (no payload needed).
set -uo pipefail
: "${OUT:?OUT must name the folder whose files come back}"
export PYTHONUNBUFFERED=1 WARP_SP_SCENARIOS=/nonexistent
DEVICE=${DEVICE:-cuda}
ROOT=$PWD
if [ "$DEVICE" != cpu ]; then
  [ -f /tmp/site/warp/__init__.py ] || { mkdir -p /tmp/site && tar -xJf .device/warp-1.5.1.tar.xz -C /tmp/site; }
  export PYTHONPATH=/tmp/site
fi
export WARP_CACHE_PATH=${WARP_CACHE_PATH:-$ROOT/build/dev/warp_cache}
mkdir -p "$OUT" "$WARP_CACHE_PATH"
{
  echo "== gpu_latency $(date -Is) commit ${WARP_SP_COMMIT:-?}"
  nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv,noheader 2>/dev/null || true
  python3 -c 'import numpy, torch, warp; print("numpy", numpy.__version__, "torch", torch.__version__, "warp", warp.config.version)'
} 2>&1 | tee "$OUT/gpu_latency.log"
if [ "$DEVICE" = cpu ]; then
  PROF=(--device cpu --n 1,1000 --random-n 64 --repeats 5 --batch-p 2)
  BENCH=(--devices cpu --n 1,1000 --obstacles 20 --modes grid --inputs numpy --repeats 5 --no-peer --no-fiss
         --plan-n 1000 --batch-p 1,2 --batch-n 125 --cpu-threads 1)
  SP=(--device cpu --n 64 --cycles 3 --warmup 1 --threads 1)
else
  PROF=(--n 1,1000,19040 --random-n 64 --repeats 300 --batch-p 256)
  BENCH=(--devices cuda --n 1,1000,19040 --obstacles 20 --modes grid --inputs torch --repeats 200 --no-peer
         --no-fiss --plan-n 1000,19040 --batch-p 1,256 --batch-repeats 20 --cpu-threads 1)
  SP=(--device cuda --n 64 --cycles 100 --warmup 10 --threads 1 --exec eager,graph)
fi
PROBLEM=${PROBLEM:-build/sp_timing/DEU_Flensburg-15_1_T-1.npz}  # python -m eval.sp_timing --export data/scenarios/DEU_Flensburg-15_1_T-1.xml.gz build/sp_timing/DEU_Flensburg-15_1_T-1.npz
# the baseline tree lies inside this checkout: without this its JSON would name this tree's commit
BASE_ENV=(env GIT_DIR=/nonexistent WARP_SP_COMMIT="${BASE_COMMIT:-baseline (build/base)}")
run() {  # run NAME TIMEOUT_S DIR CMD...: one step, its log in $OUT
  local name=$1 lim=$2 dir=$3; shift 3
  local t0; t0=$(date +%s)
  (cd "$dir" && timeout "$lim" "$@") > "$OUT/$name.log" 2>&1
  local rc=$?
  echo "== $name rc=$rc $(( $(date +%s) - t0 )) s" | tee -a "$OUT/gpu_latency.log"
  grep -v "^Module \|^Warp \|^   " "$OUT/$name.log" | tail -${TAIL:-25}
}
for stage in ${1:-profile checks bench sp}; do
  case "$stage" in
  profile)
    run profile_new 150 "$ROOT" python3 tools/gpu_profile.py "${PROF[@]}" ${PROFILE_ARGS:-} --label new \
      --out "$OUT/profile_new.json"
    for o in ${PROFILE_ORDERS:-}; do  # this tree again in other thread orders (BatchEvaluator order=...)
      run "profile_new_$o" 150 "$ROOT" python3 tools/gpu_profile.py "${PROF[@]}" --order "$o" --label "new/$o" \
        --out "$OUT/profile_new_$o.json"
    done
    run profile_base 150 "$ROOT/build/base" "${BASE_ENV[@]}" python3 "$ROOT/tools/gpu_profile.py" "${PROF[@]}" --label base \
      --out "$OUT/profile_base.json"
    for t in ${ALT_TREES:-}; do  # other variants of this tree, unpacked under build/ (ALT_ARGS: more profile arguments)
      run "profile_$(basename "$t")" 150 "$ROOT/$t" env GIT_DIR=/nonexistent python3 "$ROOT/tools/gpu_profile.py" \
        "${PROF[@]}" ${ALT_ARGS:-} --label "$t ${ALT_ARGS:-}" --out "$OUT/profile_$(basename "$t").json"
    done
    ;;
  bounds)  # this tree's profile again with other launch bounds: BOUNDS_VARIANTS="k=t,b;k=t,b|..." (t = 0: none)
    IFS='|' read -ra VARS <<< "${BOUNDS_VARIANTS:-candidate_steps_bounded=0,0;candidate_walk=0,0}"
    i=0
    for v in "${VARS[@]}"; do
      i=$((i + 1))
      run "profile_bounds$i" 150 "$ROOT" python3 tools/gpu_profile.py "${PROF[@]}" --launch-bounds "$v" \
        --label "new, bounds $v" --out "$OUT/profile_bounds$i.json"
    done
    ;;
  ncu)  # Nsight Compute's occupancy and stall sections of the first three launches of candidate_steps(_bounded) /
        # candidate_sums at N = 19040 (the walk kernel is not reached within them), where the machine has ncu
    [ "$DEVICE" = cpu ] && { echo "== ncu: CUDA only, skipped"; continue; }
    NCU=$(command -v ncu || echo /usr/local/cuda/bin/ncu)
    run ncu "${NCU_S:-180}" "$ROOT" "$NCU" --kernel-name "regex:candidate_(steps|sums)" --launch-count 3 \
      --section LaunchStats --section Occupancy --section WarpStateStats --section SchedulerStats \
      --section ComputeWorkloadAnalysis --section MemoryWorkloadAnalysis \
      python3 tools/gpu_profile.py --n 19040 --random-n "" --repeats 3 --batch-p 256
    ;;
  walk)
    [ "$DEVICE" = cpu ] && { echo "== walk: CUDA only, skipped"; continue; }
    run walk_ablation 150 "$ROOT" python3 tools/walk_ablation.py --out "$OUT/walk_ablation.json"
    ;;
  checks)
    [ "$DEVICE" = cpu ] && { echo "== checks: CUDA only, skipped"; continue; }
    WARP_SP_BUNDLED_CACHE=$ROOT/build/scene_cache/bundled run test_cuda "${CHECK_S:-240}" "$ROOT" python3 -m tests.test_cuda
    ;;
  bench)
    run bench_new 150 "$ROOT" python3 -m eval.bench "${BENCH[@]}" --out "$OUT/bench_new.json"
    run bench_base 150 "$ROOT/build/base" "${BASE_ENV[@]}" python3 -m eval.bench "${BENCH[@]}" --out "$OUT/bench_base.json"
    ;;
  sp)
    run sp_new 120 "$ROOT" python3 -m eval.sp_timing --problem "$PROBLEM" "${SP[@]}" --out "$OUT/sp_timing_new.json"
    run sp_new_paper 120 "$ROOT" python3 -m eval.sp_timing --problem "$PROBLEM" "${SP[@]}" --no-warm-start \
      --temperature 1 --out "$OUT/sp_timing_new_paper.json"
    run sp_new_w1 120 "$ROOT" python3 -m eval.sp_timing --problem "$PROBLEM" "${SP[@]}" --width-mult 1.0 \
      --out "$OUT/sp_timing_new_w1.json"
    run sp_base 120 "$ROOT/build/base" "${BASE_ENV[@]}" python3 -m eval.sp_timing --problem "$PROBLEM" "${SP[@]}" \
      --out "$OUT/sp_timing_base.json"
    ;;
  *) echo "gpu_latency.sh: unknown stage $stage" >&2; exit 2;;
  esac
  # a call brings back at most 8 files: everything but the main log travels in one archive
  (cd "$OUT" && find . -maxdepth 1 -type f ! -name gpu_latency.log ! -name latency.tar -printf '%P\n' \
    | tar -rf latency.tar -T - --remove-files 2>/dev/null)
done
