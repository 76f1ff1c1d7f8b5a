#!/usr/bin/env bash
# Train the Sparse Planner CVAEs in one device call: a smoke run first, then the models, resumable
# across calls.  The one device script for training (see the README's "Training on a GPU").
#
#   bash tools/remote/train_gpu.sh --data DIR [options]
#
#   --data DIR          dataset folder: manifest.json, samples.npz, scenes/ (problems/ only for
#                       --offline-val)                                                  [required]
#   --minutes M         wall budget of the whole call, smoke and packing included (default 9)
#   --models "SPECS"    space-separated NAME:ABLATION:WIDTH[:ego|egov|-[:FREE_NATS[:ARGS]]], trained in this order of
#                       priority (ego: --ego-state; egov: --ego-state --ego-v-target; FREE_NATS:
#                       --kl-free-nats of that model; ours, default 0, the paper's ELBO; ARGS: more
#                       training.train arguments of that model alone, comma-separated --key=value,
#                       e.g. --seed=1,--dropout=0.3; they come after --extra's)
#                       (default "full:full:1.0 no_gen:no_gen:1.0"; the second call of the paper's set:
#                       "std_prior:std_prior:1.0 ego:full:1.0:ego").  At width 1.0 a model's fp16
#                       weights are 22 MiB, so $OUT brings back two per call, and its resume state
#                       (last.pt, 132 MiB) never fits: full-width runs must finish within one call.
#                       Width 0.5: 6 MiB / 36 MiB, width 0.25: 2 MiB / 12 MiB (resumable).
#   --device D          cuda (default) or cpu (the CPU test of this script)
#   --epochs E          epochs per model (default 30); --batch B batch size (default 256)
#   --workers W         BEV workers per model (default: cores / models side by side - 1, at least 1)
#   --parallel P        auto | yes | no: models side by side on one GPU (auto: yes with >= 40 GiB)
#   --resume-from DIR   a previous call's $OUT files, carried in: those runs continue (--resume)
#   --runs DIR          working folder (default /tmp/sp_runs)
#   --out DIR           where the results go (default $OUT)
#   --bev-store FILE    pre-render every sample's BEV once into FILE (python -m training.bev_store, all
#                       cores; reused when FILE exists for this dataset) and train every model from it:
#                       the models then share one render instead of each rendering in its workers
#   --offline-val N     offline SP metrics on N val frames per epoch (needs Warp importable and
#                       DIR/problems/); selection of best.pt then uses them
#   --smoke-only        stop after the smoke run
#   --no-smoke          skip the smoke run (only for a second call on a machine known to work)
#   --extra "ARGS"      more training.train arguments for every model
#
# $OUT (re-packed every 45 s and at the end by tools/remote/device_io.py, within 8 files, 16 MiB each,
# 64 MiB in all, less OUT_RESERVE_FILES / OUT_RESERVE_MIB kept for other files of the call): summary.tgz (histories, summaries, configs, logs, pack.json) first, then each
# model's best_fp16.pt as NAME.best.tar, then each model's last.pt as NAME.last.tar, split into
# NAME.tar.00, .01, ... where larger than a file; pack.json names whatever did not fit.
# The smoke run must print a finished epoch within 240 s or nothing else runs (exit 3).
set -uo pipefail
export PYTHONUNBUFFERED=1
T0=$(date +%s)
DATA=""; MINUTES=9; MODELS="full:full:1.0 no_gen:no_gen:1.0"
DEVICE=cuda; EPOCHS=30; BATCH=256; WORKERS=""; PARALLEL=auto; RESUME_FROM=""; RUNS=/tmp/sp_runs
OUTDIR="${OUT:-}"; OVAL=0; SMOKE_ONLY=0; NO_SMOKE=0; EXTRA=""; BEV_STORE=""
die() { echo "train_gpu.sh: $*" >&2; exit 2; }
while [ $# -gt 0 ]; do
  case "$1" in
    --data) DATA="$2"; shift 2;;
    --minutes) MINUTES="$2"; shift 2;;
    --models) MODELS="$2"; shift 2;;
    --device) DEVICE="$2"; shift 2;;
    --epochs) EPOCHS="$2"; shift 2;;
    --batch) BATCH="$2"; shift 2;;
    --workers) WORKERS="$2"; shift 2;;
    --parallel) PARALLEL="$2"; shift 2;;
    --resume-from) RESUME_FROM="$2"; shift 2;;
    --runs) RUNS="$2"; shift 2;;
    --out) OUTDIR="$2"; shift 2;;
    --offline-val) OVAL="$2"; shift 2;;
    --bev-store) BEV_STORE="$2"; shift 2;;
    --smoke-only) SMOKE_ONLY=1; shift;;
    --no-smoke) NO_SMOKE=1; shift;;
    --extra) EXTRA="$2"; shift 2;;
    -h|--help) sed -n '2,35p' "$0"; exit 0;;
    *) die "unknown argument $1 (see --help)";;
  esac
done
[ -n "$DATA" ] || die "--data DIR is required"
[ -f "$DATA/samples.npz" ] || die "--data $DATA: no samples.npz there"
[ -n "$OUTDIR" ] || die "no --out and \$OUT is unset"
mkdir -p "$RUNS" "$OUTDIR" || die "cannot create $RUNS or $OUTDIR"
DEADLINE=$(awk -v t="$T0" -v m="$MINUTES" 'BEGIN { if (m + 0 <= 0) exit 1; printf "%d", t + m * 60 }') \
  || die "--minutes must be a number > 0, got '$MINUTES'"
left_s() { echo $(( DEADLINE - $(date +%s) )); }
# files that another step of the same call keeps in $OUT (OUT_RESERVE_FILES, OUT_RESERVE_MIB) are
# taken off the pack's share of the $OUT limits (8 files, 64 MiB)
PACK_LIMITS="--max-files $(( 8 - ${OUT_RESERVE_FILES:-0} )) --max-total-mib $(( 64 - ${OUT_RESERVE_MIB:-0} ))"
PY=${PYTHON:-python}
NAMES=""
for spec in $MODELS; do
  IFS=: read -r name ab width ego fn margs <<<"$spec"
  [ -n "$name" ] && [ -n "$ab" ] && [ -n "$width" ] || die "--models: bad spec '$spec' (NAME:ABLATION:WIDTH[:ego|-[:FREE_NATS[:ARGS]]])"
  case "${ego:-}" in ""|ego|egov|-) ;; *) die "--models: '$spec': the 4th field is 'ego', 'egov' or '-', got '$ego'";; esac
  awk -v f="${fn:-0}" 'BEGIN { exit !(f ~ /^[0-9]+(\.[0-9]+)?$/) }' || die "--models: '$spec': FREE_NATS must be a number >= 0, got '$fn'"
  for a in ${margs//,/ }; do
    [[ "$a" =~ ^--[a-z][a-z0-9-]*=[^=]+$ ]] || die "--models: '$spec': ARGS are comma-separated --key=value, got '$a'"
  done
  NAMES="${NAMES:+$NAMES,}$name"
done

# -- the machine ---------------------------------------------------------------------------------
echo "== machine: $(nproc) cores, device $DEVICE"
$PY - "$DEVICE" <<'EOF' || die "python / torch / OpenCV check failed"
import sys, torch, numpy, cv2
dev = sys.argv[1]
print(f"torch {torch.__version__}, numpy {numpy.__version__}, opencv {cv2.__version__}, python {sys.version.split()[0]}")
if dev.startswith("cuda"):
    if not torch.cuda.is_available():
        sys.exit("CUDA is not available")
    p = torch.cuda.get_device_properties(0)
    print(f"GPU {p.name}, {p.total_memory / 2**30:.0f} GiB")
EOF
if [ "$OVAL" != "0" ]; then
  $PY -c "import warp" 2>/dev/null || { echo "== --offline-val $OVAL: Warp is not importable here, offline metrics off"; OVAL=0; }
fi
N_MODELS=$(echo $MODELS | wc -w)
if [ "$PARALLEL" = auto ]; then
  PARALLEL=no
  if [ "$DEVICE" != cpu ]; then
    GIB=$($PY -c "import torch; print(int(torch.cuda.get_device_properties(0).total_memory / 2**30))")
    [ "$GIB" -ge 40 ] && PARALLEL=yes
  fi
fi
SIDE=1; [ "$PARALLEL" = yes ] && SIDE=$N_MODELS
if [ -z "$WORKERS" ] && [ -n "$BEV_STORE" ]; then WORKERS=2; fi   # reading stored rows needs few workers
if [ -z "$WORKERS" ]; then WORKERS=$(( $(nproc) / SIDE - 1 )); [ "$WORKERS" -ge 1 ] || WORKERS=1; fi
[ "$DEVICE" = cpu ] && AMP="" || AMP="--amp"
echo "== $N_MODELS models ($NAMES), side by side: $PARALLEL, $WORKERS workers each, budget $MINUTES min"

# what can come back: fp16 weights (2 B/param) first, then the resume states (12 B/param: fp32
# weights and two Adam moments), within the $OUT limits
$PY - "$MODELS" <<'EOF' || die "--models: cannot build the models"
import sys
from tools.remote.device_io import fit
from warp_sp.planners.cvae import CVAE, CVAEConfig, count_parameters
specs = [s.split(":") for s in sys.argv[1].split()]
n = {name: count_parameters(CVAE(CVAEConfig(width_mult=float(w), ego_state=len(r) > 0 and r[0] == "ego")))
     for name, ab, w, *r in specs}
cands = [(f"{m}.{k}.tar", m, f, b * n[m]) for k, f, b in (("best", "best_fp16.pt", 2), ("last", "last.pt", 12))
         for m in n]
items, left, _ = fit(cands)
for m in n:
    print(f"   {m}: {n[m] / 1e6:.2f} M params, best_fp16.pt {2 * n[m] / 2**20:.1f} MiB, last.pt {12 * n[m] / 2**20:.0f} MiB")
print("   $OUT will hold: summary.tgz", " ".join(i["name"] for i in items),
      "| left out:", " ".join(x["name"] for x in left) or "-")
EOF

# -- restore a previous call ---------------------------------------------------------------------
if [ -n "$RESUME_FROM" ]; then
  $PY -m tools.remote.device_io restore --src "$RESUME_FROM" --runs "$RUNS" || die "restore from $RESUME_FROM failed"
fi

# -- the BEV store: every sample rendered once, shared by all models ----------------------------
STORE_ARG=""
if [ -n "$BEV_STORE" ]; then
  if $PY -c "import sys; from training.bev_store import BevStore; BevStore(sys.argv[1], sys.argv[2])" "$BEV_STORE" "$DATA" 2>/dev/null; then
    echo "== BEV store $BEV_STORE: already rendered for this dataset"
  else
    echo "== BEV store $BEV_STORE: rendering with $(( $(nproc) > 1 ? $(nproc) - 1 : 1 )) workers"
    $PY -m training.bev_store --data "$DATA" --out "$BEV_STORE" --workers "$(( $(nproc) > 1 ? $(nproc) - 1 : 1 ))" \
      || die "rendering the BEV store failed"
  fi
  mkdir -p "$RUNS/bev_store" && cp "$BEV_STORE.json" "$RUNS/bev_store/config.json"
  STORE_ARG="--bev-store $BEV_STORE"
fi

# -- smoke run: the real data path (workers, device, amp) on a tiny model; must finish an epoch ---
if [ "$NO_SMOKE" = 0 ]; then
  echo "== smoke run"
  SMOKE_LOG="$RUNS/smoke.log"
  SMOKE_OUT=$(mktemp -d)
  timeout 240 $PY -m training.train --data "$DATA" --out "$SMOKE_OUT" --smoke --epochs 1 --batch-size 16 \
    --max-train-batches 4 --max-val-batches 2 --device "$DEVICE" $AMP --workers "$(( WORKERS < 2 ? WORKERS : 2 ))" $STORE_ARG \
    --no-progress --seed 0 > "$SMOKE_LOG" 2>&1
  RC=$?
  cat "$SMOKE_LOG"
  mkdir -p "$RUNS/smoke" && mv "$SMOKE_LOG" "$RUNS/smoke/smoke.log" && rm -rf "$SMOKE_OUT"
  if [ $RC -ne 0 ] || ! grep -q "^epoch 1/1 " "$RUNS/smoke/smoke.log"; then
    echo "train_gpu.sh: the smoke run did not finish an epoch (status $RC): nothing else is run" >&2
    $PY -m tools.remote.device_io pack --runs "$RUNS" --out "$OUTDIR" --order "$NAMES" $PACK_LIMITS
    exit 3
  fi
  echo "== smoke run finished an epoch after $(( $(date +%s) - T0 )) s"
fi
[ "$SMOKE_ONLY" = 1 ] && { $PY -m tools.remote.device_io pack --runs "$RUNS" --out "$OUTDIR" --order "$NAMES" $PACK_LIMITS; exit 0; }

# -- the models ----------------------------------------------------------------------------------
( while sleep 45; do $PY -m tools.remote.device_io pack --runs "$RUNS" --out "$OUTDIR" --order "$NAMES" $PACK_LIMITS --quiet; done ) &
PACKER=$!
RESERVE_S=${RESERVE_S:-40}   # seconds kept for the final pack and a margin before the call's limit
train_one() {  # name ablation width ego free_nats minutes model_args
  local name=$1 ab=$2 width=$3 ego=$4 fn=$5 minutes=$6 margs=${7:-} egoflag="" ov=""
  [ "$ego" = ego ] && egoflag=" --ego-state"
  [ "$ego" = egov ] && egoflag=" --ego-state --ego-v-target"
  [ -n "$fn" ] && egoflag="$egoflag --kl-free-nats $fn"
  [ "$OVAL" != "0" ] && ov="--offline-val $OVAL"
  mkdir -p "$RUNS/$name"
  echo "== $name: --ablation $ab --width-mult $width$egoflag for at most $minutes min"
  $PY -m training.train --data "$DATA" --out "$RUNS/$name" --ablation "$ab" --width-mult "$width" $egoflag \
    --epochs "$EPOCHS" --batch-size "$BATCH" --device "$DEVICE" $AMP --workers "$WORKERS" --max-minutes "$minutes" \
    --resume --no-progress --log-every-s 30 --save-every-min 2 --seed 0 $ov $STORE_ARG $EXTRA ${margs//,/ } 2>&1 \
    | tee -a "$RUNS/$name/train.log" | sed -u "s/^/[$name] /"
}
PIDS=""
i=0
for spec in $MODELS; do
  IFS=: read -r name ab width ego fn margs <<<"$spec"
  LEFT=$(( $(left_s) - RESERVE_S ))
  if [ "$PARALLEL" = yes ]; then SHARE=$LEFT; else SHARE=$(( LEFT / (N_MODELS - i) )); fi
  if [ "$SHARE" -lt 20 ]; then echo "== $name: no time left (${SHARE} s), skipped"; i=$((i + 1)); continue; fi
  MIN=$($PY -c "print(round($SHARE / 60, 2))")
  if [ "$PARALLEL" = yes ]; then
    train_one "$name" "$ab" "$width" "$ego" "$fn" "$MIN" "$margs" & PIDS="$PIDS $!"
    sleep 2
  else
    train_one "$name" "$ab" "$width" "$ego" "$fn" "$MIN" "$margs"
  fi
  i=$((i + 1))
done
for p in $PIDS; do wait "$p"; done
kill "$PACKER" 2>/dev/null; wait "$PACKER" 2>/dev/null
# a pack the loop had started still runs: let it finish, so that it does not race the last one
while pgrep -f "device_io pack --runs $RUNS " >/dev/null 2>&1; do sleep 0.5; done
$PY -m tools.remote.device_io pack --runs "$RUNS" --out "$OUTDIR" --order "$NAMES" $PACK_LIMITS
echo "== done after $(( $(date +%s) - T0 )) s"
for name in ${NAMES//,/ }; do
  f="$RUNS/$name/summary.json"
  [ -f "$f" ] && echo "$name: $(tr -d '\n ' < "$f" | cut -c1-220)" || echo "$name: no summary"
done
