#!/usr/bin/env bash
# Train the detector on a GPU machine and turn the result into candidate model files (models/weights/MODEL_CARD.md,
# "Retraining and re-export").
#
#   bash models/train_gpu.sh pack [DATASET] [DIR]          # here: a small copy of the dataset and the warm starts
#   bash models/train_gpu.sh train [DIR] [RESULTS]          # on the GPU machine, in a copy of this repository
#   bash models/train_gpu.sh candidate WEIGHTS.pt OUTDIR [DATA]   # here: export, measure, tune, report
#
# pack: DATASET (default out/dataset2, from `semmap sim dataset`) shrunk to the training size into DIR/dataset
#   (default DIR: out/gpu; `semmap model dataset pack`), and the shipped FP32 models copied as warm starts
#   (DIR/init-msyolo.onnx, DIR/init-yolov8n-seg.onnx; delete one to train that architecture from scratch).
#   WHEELS=1 also downloads the ultralytics and ultralytics-thop wheels into DIR/whl for a GPU machine that cannot
#   install packages itself (WHEEL_PYTHON, default 3.12: that machine's Python version).
# train: needs torch with CUDA there. Installs ultralytics from DIR/whl into a temporary folder when it is missing,
#   trains with models.train warm-started from DIR/init-ARCH.onnx, and copies ARCH-last.pt, ARCH-best.pt,
#   ARCH-results.csv, ARCH-args.yaml, ARCH-curves.png and train.log into RESULTS (default $OUT, else out/gpu-run),
#   also when the run fails or is stopped part-way. Env: ARCH (msyolo | yolov8n-seg), HOURS (training budget,
#   default 1), DEVICE (default 0), IMGSZ (320), BATCH (64), WORKERS (8), EXTRA (further models.train options).
# candidate: export at 320 and 640, FP32 and INT8 (OUTDIR/msyolo-{320,640}{,-int8}.onnx); mask/box mAP on DATA's
#   validation split with --by-size; a threshold x rule sweep on buildings TUNE_SEEDS (never reported on), each
#   class's best stored in all four files with `semmap model apply-sweep --select RULE`; landmark F1 on each set of
#   REPORT_SEEDS with the tuned INT8 file. Every step writes its JSON and text under OUTDIR; models/weights is not
#   touched: ship by copying the four .onnx files there once the numbers say so. Needs .venv (make setup) and
#   .venv-train (the model card). Env: WORKERS (2), SKIP_640=1, TUNE_FROM=SWEEP.json (store an earlier sweep's
#   choices instead of sweeping), SWEEP_CONF (default 0.3,0.4,0.45,...,0.95), TUNE_SEEDS (default 6,...,15),
#   REPORT_SEEDS (sets separated by spaces, default "1,2,3,4,5"), SELECT (apply-sweep rules, default peak; "peak
#   smooth" reports each and leaves the last stored), CACHE (default out/evalcache, `semmap eval --cache`).
set -euo pipefail
cd "$(dirname "$0")/.."
usage() { awk 'NR > 1 && !/^#/ {exit} NR > 1 {print}' "$0" >&2; exit 2; }

pack() {
    local data=${1:-out/dataset2} dir=${2:-out/gpu}
    local py=${PY:-.venv/bin/python}
    [[ -f $data/data.yaml ]] || { echo "train_gpu: no $data/data.yaml (semmap sim dataset --out $data ...)" >&2; exit 2; }
    mkdir -p "$dir"
    if [[ ! -f $dir/dataset/data.yaml ]]; then
        rm -rf "$dir/dataset"
        "$py" -m app.cli model dataset pack "$data" --out "$dir/dataset" --imgsz "${IMGSZ:-320}"
    fi
    cp models/weights/msyolo-320.onnx "$dir/init-msyolo.onnx"
    cp models/weights/yolov8n-seg-320.onnx "$dir/init-yolov8n-seg.onnx"
    if [[ ${WHEELS:-0} == 1 ]] && ! ls "$dir"/whl/ultralytics-8.4.190-*.whl >/dev/null 2>&1; then
        python3 -m pip download -q --no-deps --only-binary=:all: --python-version "${WHEEL_PYTHON:-3.12}" \
            --implementation cp --platform manylinux2014_x86_64 -d "$dir/whl" ultralytics==8.4.190 ultralytics-thop==2.2.3
    fi
    echo "packed: $dir ($(du -sh "$dir" | cut -f1)); on the GPU machine: bash models/train_gpu.sh train $dir"
}

train() {
    # Globals, not locals: the EXIT trap reads them after this function has returned.
    dir=${1:-out/gpu}
    results=${2:-${OUT:-out/gpu-run}}
    arch=${ARCH:-msyolo}
    [[ -f $dir/dataset/data.yaml ]] || { echo "train_gpu: no $dir/dataset/data.yaml: run 'pack' first" >&2; exit 2; }
    mkdir -p "$results"
    log="$results/train.log"
    runs=$(mktemp -d)
    d="$runs/$arch"
    copy_back() {
        local rc=$?
        for f in last best; do cp "$d/weights/$f.pt" "$results/$arch-$f.pt" 2>/dev/null || true; done
        for f in results.csv args.yaml curves.png; do cp "$d/$f" "$results/$arch-$f" 2>/dev/null || true; done
        tail -n 5 "$d/results.csv" 2>/dev/null | cut -c1-200 || true
        if [[ $rc -ne 0 ]]; then
            echo "train_gpu: training failed (exit $rc); the log's end:" >&2
            tail -n 60 "$log" >&2 || true
        fi
        echo "results: $results ($(ls "$results" | tr '\n' ' '))"
    }
    trap copy_back EXIT
    trap 'exit 143' TERM INT
    if ! python3 -c 'import ultralytics' 2>/dev/null; then
        ls "$dir"/whl/*.whl >/dev/null 2>&1 || { echo "train_gpu: no ultralytics and no $dir/whl/*.whl (pack with WHEELS=1)" >&2; exit 2; }
        site=$(mktemp -d)
        python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target "$site" "$dir"/whl/*.whl
        export PYTHONPATH=$site${PYTHONPATH:+:$PYTHONPATH}
    fi
    export PYTHONPATH=$PWD:${PYTHONPATH:-} PYTHONUNBUFFERED=1 YOLO_OFFLINE=1 MPLBACKEND=Agg
    { date -u; nvidia-smi -L 2>/dev/null || true; python3 -c 'import torch; print("torch", torch.__version__,
      "cuda", torch.cuda.is_available())'; } | tee "$log"
    init=()
    [[ -f $dir/init-$arch.onnx ]] && init=(--init "$dir/init-$arch.onnx")
    # shellcheck disable=SC2086  # EXTRA is a list of further models.train options
    python3 -m models.train --arch "$arch" --data "$dir/dataset" --imgsz "${IMGSZ:-320}" --time "${HOURS:-1}" \
        --batch "${BATCH:-64}" --workers "${WORKERS:-8}" --threads 4 --device "${DEVICE:-0}" --cache ram --no-plots \
        --project "$runs" --name "$arch" ${init[@]+"${init[@]}"} ${EXTRA:-} 2>&1 | tr '\r' '\n' >> "$log"
}

span() {  # 6,7,...,15,21,...,30 -> 6-15+21-30 (file names)
    local out="" a="" b="" s
    for s in ${1//,/ } ""; do
        if [[ -n $b && $s == $((b + 1)) ]]; then b=$s; continue; fi
        [[ -z $a ]] || out+="${out:++}$a$([[ $a == "$b" ]] || echo "-$b")"
        a=$s b=$s
    done
    echo "$out"
}

candidate() {
    [[ $# -ge 2 ]] || usage
    local weights=$1 out=$2 data=${3:-out/dataset2}
    local semmap=${SEMMAP:-.venv/bin/semmap} workers=${WORKERS:-2} cache=${CACHE:-out/evalcache}
    local tune_seeds=${TUNE_SEEDS:-6,7,8,9,10,11,12,13,14,15} report_seeds=${REPORT_SEEDS:-1,2,3,4,5}
    local select=${SELECT:-peak}
    [[ -f $weights ]] || { echo "train_gpu: no checkpoint $weights" >&2; exit 2; }
    [[ -f $data/data.yaml ]] || { echo "train_gpu: no dataset at $data (semmap sim dataset --out $data ...)" >&2; exit 2; }
    mkdir -p "$out"
    log() { echo "[$(date +%H:%M:%S)] $*"; }
    local sizes=(320) files=() s sweep rule suffix seeds name
    [[ ${SKIP_640:-0} == 1 ]] || sizes+=(640)
    for s in "${sizes[@]}"; do
        log "export $s"
        $semmap model export --weights "$weights" --data "$data" --imgsz "$s" --out "$out/msyolo-$s" > "$out/export-$s.txt" 2>&1
        files+=("$out/msyolo-$s.onnx" "$out/msyolo-$s-int8.onnx")
    done
    log "mAP on $data val"
    $semmap model eval --weights "$out/msyolo-320.onnx" "$out/msyolo-320-int8.onnx" --data "$data" --by-size \
        --json "$out/eval-320.json" 2>&1 | tee "$out/eval-320.txt" | tail -8
    if [[ -n ${TUNE_FROM:-} ]]; then
        sweep=$TUNE_FROM
        log "thresholds and rules from $sweep"
    else
        sweep="$out/sweep-seeds$(span "$tune_seeds").json"
        log "sweep on buildings $tune_seeds"
        $semmap eval --seeds "$tune_seeds" --detector "$out/msyolo-320-int8.onnx" --method semmap \
            --workers "$workers" --cache "$cache" --quiet \
            --sweep-conf "${SWEEP_CONF:-0.3,0.4,0.45,0.5,0.55,0.6,0.65,0.7,0.75,0.8,0.85,0.9,0.95}" \
            --sweep-confirm 3/5,5/8 --json "$sweep" > "${sweep%.json}.txt" 2>&1
    fi
    for rule in $select; do
        suffix=""
        [[ $select == "$rule" ]] || suffix="-$rule"  # several rules: one report per rule
        $semmap model apply-sweep "$sweep" --select "$rule" "${files[@]}" | tee "$out/apply-sweep-$rule.txt" | sed -n 1,8p
        for seeds in $report_seeds; do
            name="eval-landmarks-seeds$(span "$seeds")$suffix"
            log "landmarks on buildings $seeds ($rule)"
            $semmap eval --seeds "$seeds" --detector "$out/msyolo-320-int8.onnx" --workers "$workers" --quiet --errors \
                --cache "$cache" --json "$out/$name.json" > "$out/$name.txt" 2>&1
            grep -A 7 "^semmap    all" "$out/$name.txt"
        done
    done
    log "done: $out"
}

cmd=${1:-}
[[ $# -gt 0 ]] && shift
case "$cmd" in
    pack) pack "$@" ;;
    train) train "$@" ;;
    candidate) candidate "$@" ;;
    *) usage ;;
esac
