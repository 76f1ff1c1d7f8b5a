#!/usr/bin/env bash
# Record the dense-FOP expert (19040 grid) from one scene-cache chunk, lockstep, on the GPU machine.
#
#   bash tools/remote/record_gpu.sh record CHUNK_DIR [P] [DEVICE] [RECORDER ARGS...]
#       CHUNK_DIR  a scene-cache chunk folder carried with the call (build/scene_cache/.../chunk-NN)
#       P          scenarios per evaluator call (default 256)
#       DEVICE     cuda (default) or cpu (a CPU test of this script)
#       RECORDER ARGS  passed on to python -m training.record (default selection: --splits train,val,
#                  i.e. the usable train/val scenarios that the chunk holds)
#     Writes $OUT/<chunk>.tar (parts/*.npz, record.jsonl, manifest.json, stats.json; problems/ is
#     rebuilt at the merge from the scene cache: it is 30-130 KiB per scene) and
#     $OUT/<chunk>.log; with KEEP_DIR set, also a copy of the tar there (for a merge on the same machine).
#     Warp comes from the payload .device/warp-1.5.1.tar.xz where the tree has it (the GPU machine),
#     else from the installed package.  Needs numpy, scipy, torch, opencv, tqdm; no CommonRoad, no shapely.
#
#   bash tools/remote/record_gpu.sh merge DATASET_DIR SCENES TAR...
#     After the device calls (here, or on the GPU machine itself): unpacks every chunk's tar into
#     DATASET_DIR (parts/, one record.jsonl, manifests/<chunk>.json), writes scenes/<id>.npz (the
#     BevScene arrays) and, from a cache, problems/<id>.npz from SCENES, then merges samples.npz and the statistics
#     (python -m training.record --merge-only).  SCENES is the full scene cache (a folder with
#     index.json: export-bev runs here) or a folder of BevScene .npz files written earlier with
#     python tools/scene_cache.py export-bev CACHE --out FOLDER (what a GPU call carries: ~4 MiB).
set -euo pipefail

mode="${1:-}"
shift || true

case "$mode" in
record)
    chunk="${1:?usage: record CHUNK_DIR [P] [DEVICE] [RECORDER ARGS...]}"
    P="${2:-256}"
    device="${3:-cuda}"
    shift $(( $# < 3 ? $# : 3 ))
    : "${OUT:?OUT must name the folder whose files come back}"
    [ -f "$chunk/index.json" ] || { echo "error: $chunk: no index.json (not a scene-cache chunk)" >&2; exit 2; }
    name="$(basename "$chunk")"
    if [ "$device" != cpu ] && [ -f .device/warp-1.5.1.tar.xz ]; then
        # unpacked once per machine: another process of the same call may be importing it already
        [ -f /tmp/site/warp/__init__.py ] || { mkdir -p /tmp/site && tar -xJf .device/warp-1.5.1.tar.xz -C /tmp/site; }
        export PYTHONPATH="/tmp/site${PYTHONPATH:+:$PYTHONPATH}"
    fi
    export WARP_CACHE_PATH="${WARP_CACHE_PATH:-$PWD/.warp_cache}" PYTHONUNBUFFERED=1
    work="$(mktemp -d)"
    log="$OUT/$name.log"
    {
        echo "chunk $chunk P=$P device=$device commit=${WARP_SP_COMMIT:-?} $(date -u +%FT%TZ)"
        nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || true
        python3 -c 'import numpy, scipy, torch, cv2, warp; print("numpy", numpy.__version__, "scipy", scipy.__version__, "torch", torch.__version__, "warp", warp.__version__)'
    } >"$log" 2>&1
    t0=$(date +%s)
    set +e
    python3 -m training.record --lockstep "$P" --device "$device" --scene-cache "$chunk" \
        --out "$work/rec" "$@" >>"$log" 2>&1
    rc=$?
    set -e
    echo "exit $rc after $(( $(date +%s) - t0 )) s" >>"$log"
    files=()
    for f in parts record.jsonl manifest.json stats.json; do
        [ -e "$work/rec/$f" ] && files+=("$f")
    done
    if [ ${#files[@]} -gt 0 ]; then
        tar -cf "$OUT/$name.tar" -C "$work/rec" "${files[@]}"
        echo "tar $(du -b "$OUT/$name.tar" | cut -f1) bytes" >>"$log"
        if [ -n "${KEEP_DIR:-}" ]; then mkdir -p "$KEEP_DIR" && cp "$OUT/$name.tar" "$KEEP_DIR/"; fi
    fi
    rm -rf "$work"
    tail -n 3 "$log"
    exit "$rc"
    ;;
merge)
    dataset="${1:?usage: merge DATASET_DIR SCENES TAR...}"
    cache="${2:?usage: merge DATASET_DIR SCENES TAR...}"
    shift 2
    [ $# -ge 1 ] || { echo "error: merge: no tar files given" >&2; exit 2; }
    mkdir -p "$dataset/parts" "$dataset/scenes" "$dataset/manifests"
    for t in "$@"; do
        [ -f "$t" ] || { echo "error: $t: no such file" >&2; exit 2; }
        tmp="$(mktemp -d)"
        tar -xf "$t" -C "$tmp"
        name="$(basename "$t" .tar)"
        cp "$tmp"/parts/*.npz "$dataset/parts/" 2>/dev/null || true
        cat "$tmp/record.jsonl" >>"$dataset/record.jsonl"
        cp "$tmp/manifest.json" "$dataset/manifests/$name.json"
        rm -rf "$tmp"
    done
    if [ -f "$cache/index.json" ]; then
        python3 tools/scene_cache.py export-bev "$cache" --out "$dataset/scenes"
    elif [ -d "$cache" ]; then
        cp "$cache"/*.npz "$dataset/scenes/"
    else
        echo "error: $cache: neither a scene cache (index.json) nor a folder of exported BEV scenes" >&2; exit 2
    fi
    if [ -f "$cache/index.json" ]; then  # problems/ (offline validation) from the cache, as the recorder writes them
        python3 -m training.record --merge-only --out "$dataset" --problems-from "$cache"
    else
        python3 -m training.record --merge-only --out "$dataset"
    fi
    python3 - "$dataset" <<'EOF'
import json, sys
from pathlib import Path
d = Path(sys.argv[1])
chunks = {p.stem: json.loads(p.read_text()) for p in sorted((d / "manifests").glob("*.json"))}
first = next(iter(chunks.values()))
keep = {k: v for k, v in first.items() if k not in ("counts", "lockstep", "wall_s_this_run", "cycles_this_run",
                                                     "cycles_per_s_this_run", "scene_cache")}
keep["chunks"] = {k: {f: m.get(f) for f in ("scene_cache", "wall_s_this_run", "cycles_this_run",
                                            "cycles_per_s_this_run", "lockstep", "device", "code_commit")}
                  for k, m in chunks.items()}
keep["counts"] = json.loads((d / "stats.json").read_text())
(d / "manifest.json").write_text(json.dumps(keep, indent=2))
print(json.dumps({"chunks": list(chunks), "samples": keep["counts"].get("n_samples")}))
EOF
    ;;
*)
    echo "usage: bash tools/remote/record_gpu.sh record CHUNK_DIR [P] [DEVICE] | merge DATASET_DIR SCENES TAR..." >&2
    exit 2
    ;;
esac
