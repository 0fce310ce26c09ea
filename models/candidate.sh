#!/usr/bin/env bash
# Turn a trained checkpoint into a candidate set of model files and measure it, the way the shipped files were:
#
#   bash models/candidate.sh WEIGHTS.pt OUTDIR [DATA]
#
# 1. export at 320 and 640, FP32 and INT8 (OUTDIR/msyolo-{320,640}{,-int8}.onnx);
# 2. mask/box mAP on DATA's validation split (unseen buildings), FP32 and INT8, with --by-size;
# 3. tune: a threshold x rule sweep on buildings TUNE_SEEDS (never reported on), each class's best stored in all
#    four files with `semmap model apply-sweep --select RULE`;
# 4. report: landmark F1 on each set of REPORT_SEEDS with the tuned INT8 file (what `--detector model` would give).
#
# Every step writes its JSON and text under OUTDIR; nothing under models/weights changes. Ship by copying the
# four .onnx files there once the numbers say so. Needs .venv (make setup) and .venv-train (see the model card)
# and DATA from `semmap sim dataset` (default out/dataset2). Env: WORKERS (default 2), SKIP_640=1, TUNE_FROM=SWEEP.json
# (store that earlier sweep's choices instead of sweeping again: quicker, but tuned on another model's scores),
# SWEEP_CONF (the thresholds swept, default 0.3,0.4,0.45,...,0.9,0.95; until session 17 the grid ended at 0.9),
# TUNE_SEEDS (default 6,...,15), REPORT_SEEDS (sets separated by spaces, default "1,2,3,4,5"; e.g.
# "1,2,3,4,5 16,17,18,19,20"), SELECT (apply-sweep's rules, default peak; "peak smooth" reports each rule and leaves
# the last one stored), CACHE (default out/evalcache, `semmap eval --cache`: rendered frames shared by every
# candidate, each model's detections kept; about 0.13 MB per frame).
set -euo pipefail
[[ $# -ge 2 ]] || { sed -n 2,21p "$0"; exit 2; }
WEIGHTS=$1
OUT=$2
DATA=${3:-out/dataset2}
WORKERS=${WORKERS:-2}
SEMMAP=${SEMMAP:-.venv/bin/semmap}
CACHE=${CACHE:-out/evalcache}
TUNE_SEEDS=${TUNE_SEEDS:-6,7,8,9,10,11,12,13,14,15}
REPORT_SEEDS=${REPORT_SEEDS:-1,2,3,4,5}
SELECT=${SELECT:-peak}
span() {  # 6,7,...,15,21,...,30 -> 6-15+21-30 (file names)
    local out="" a="" b="" s
    for s in ${1//,/ } ""; do
        if [[ -n $b && $s == $((b + 1)) ]]; then b=$s; continue; fi
        [[ -z $a ]] || out+="${out:++}$a$([[ $a == "$b" ]] || echo "-$b")"
        a=$s b=$s
    done
    echo "$out"
}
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
    SWEEP=$TUNE_FROM
    log "thresholds and rules from $SWEEP"
else
    SWEEP="$OUT/sweep-seeds$(span "$TUNE_SEEDS").json"
    log "sweep on buildings $TUNE_SEEDS"
    $SEMMAP eval --seeds "$TUNE_SEEDS" --detector "$OUT/msyolo-320-int8.onnx" --method semmap \
        --workers "$WORKERS" --cache "$CACHE" --quiet \
        --sweep-conf ${SWEEP_CONF:-0.3,0.4,0.45,0.5,0.55,0.6,0.65,0.7,0.75,0.8,0.85,0.9,0.95} --sweep-confirm 3/5,5/8 \
        --json "$SWEEP" > "${SWEEP%.json}.txt" 2>&1
fi

for rule in $SELECT; do
    suffix=""
    [[ $SELECT == "$rule" ]] || suffix="-$rule"  # several rules: one report per rule
    $SEMMAP model apply-sweep "$SWEEP" --select "$rule" "${files[@]}" | tee "$OUT/apply-sweep-$rule.txt" | sed -n 1,8p
    for seeds in $REPORT_SEEDS; do
        name="eval-landmarks-seeds$(span "$seeds")$suffix"
        log "landmarks on buildings $seeds ($rule)"
        $SEMMAP eval --seeds "$seeds" --detector "$OUT/msyolo-320-int8.onnx" --workers "$WORKERS" --quiet --errors \
            --cache "$CACHE" --json "$OUT/$name.json" > "$OUT/$name.txt" 2>&1
        grep -A 7 "^semmap    all" "$OUT/$name.txt"
    done
done
log "done: $OUT"
