#!/usr/bin/env bash
# Turn a trained checkpoint into a candidate set of model files and measure it, the way the shipped files were:
#
#   bash models/candidate.sh WEIGHTS.pt OUTDIR [DATA]
#
# 1. export at 320 and 640, FP32 and INT8 (OUTDIR/msyolo-{320,640}{,-int8}.onnx);
# 2. mask/box mAP on DATA's validation split (unseen buildings), FP32 and INT8, with --by-size;
# 3. tune: a threshold x rule sweep on buildings 6-15 (never reported on), each class's best stored in all
#    four files with `semmap model apply-sweep`;
# 4. report: landmark F1 on buildings 1-5 with the tuned INT8 file (what `--detector model` would give).
#
# Every step writes its JSON and text under OUTDIR; nothing under models/weights changes. Ship by copying the
# four .onnx files there once the numbers say so. Needs .venv (make setup) and .venv-train (see the model card)
# and DATA from `semmap sim dataset` (default out/dataset2). Env: WORKERS (default 2), SKIP_640=1, TUNE_FROM=SWEEP.json
# (store that earlier sweep's choices instead of sweeping again: quicker, but tuned on another model's scores),
# SWEEP_CONF (the thresholds swept, default 0.3,0.4,0.45,...,0.85,0.9),
# CACHE (default out/evalcache, `semmap eval --cache`: rendered frames shared by every candidate, each model's
# detections kept; about 0.13 MB per frame).
set -euo pipefail
[[ $# -ge 2 ]] || { sed -n 2,18p "$0"; exit 2; }
WEIGHTS=$1
OUT=$2
DATA=${3:-out/dataset2}
WORKERS=${WORKERS:-2}
SEMMAP=${SEMMAP:-.venv/bin/semmap}
CACHE=${CACHE:-out/evalcache}
[[ -f $WEIGHTS ]] || { echo "candidate: no checkpoint $WEIGHTS" >&2; exit 2; }
[[ -f $DATA/data.yaml ]] || { echo "candidate: no dataset at $DATA (semmap sim dataset --out $DATA ...)" >&2; exit 2; }
mkdir -p "$OUT"
log() { echo "[$(date +%H:%M:%S)] $*"; }

sizes=(320)
[[ ${SKIP_640:-0} == 1 ]] || sizes+=(640)
for s in "${sizes[@]}"; do
    log "export $s"
    $SEMMAP model export --weights "$WEIGHTS" --data "$DATA" --imgsz "$s" --out "$OUT/msyolo-$s" > "$OUT/export-$s.txt" 2>&1
done
files=()
for s in "${sizes[@]}"; do files+=("$OUT/msyolo-$s.onnx" "$OUT/msyolo-$s-int8.onnx"); done

log "mAP on $DATA val"
$SEMMAP model eval --weights "$OUT/msyolo-320.onnx" "$OUT/msyolo-320-int8.onnx" --data "$DATA" --by-size \
    --json "$OUT/eval-320.json" 2>&1 | tee "$OUT/eval-320.txt" | tail -8

if [[ -n ${TUNE_FROM:-} ]]; then
    log "thresholds and rules from $TUNE_FROM"
    $SEMMAP model apply-sweep "$TUNE_FROM" "${files[@]}"
else
    log "sweep on buildings 6-15"
    $SEMMAP eval --seeds 6,7,8,9,10,11,12,13,14,15 --detector "$OUT/msyolo-320-int8.onnx" --method semmap \
        --workers "$WORKERS" --cache "$CACHE" --quiet \
        --sweep-conf ${SWEEP_CONF:-0.3,0.4,0.45,0.5,0.55,0.6,0.65,0.7,0.75,0.8,0.85,0.9} --sweep-confirm 3/5,5/8 \
        --json "$OUT/sweep-seeds6-15.json" > "$OUT/sweep-seeds6-15.txt" 2>&1
    sed -n '/best variant per class/,/^$/p' "$OUT/sweep-seeds6-15.txt"
    $SEMMAP model apply-sweep "$OUT/sweep-seeds6-15.json" "${files[@]}"
fi

log "landmarks on buildings 1-5"
$SEMMAP eval --seeds 1,2,3,4,5 --detector "$OUT/msyolo-320-int8.onnx" --workers "$WORKERS" --quiet --errors \
    --cache "$CACHE" \
    --json "$OUT/eval-landmarks-seeds1-5.json" > "$OUT/eval-landmarks-seeds1-5.txt" 2>&1
grep -A 7 "^semmap    all" "$OUT/eval-landmarks-seeds1-5.txt"
log "done: $OUT"
