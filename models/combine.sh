#!/usr/bin/env bash
# Combine the training splits of several `semmap sim dataset` folders into one dataset, keeping the first
# folder's validation split (its unseen buildings), by symlinks (no copies):
#
#   bash models/combine.sh OUT BASE [EXTRA...]
#
# OUT/images/{train,val} and OUT/labels/{train,val} link to every file of BASE's and each EXTRA's training split
# and to BASE's validation split; OUT/data.yaml is BASE's with its path set to OUT. File names carry the building
# seed (b<seed>_<frame>), so the sets must come from disjoint seeds (`--first-seed`); a clash is an error, and an
# error leaves no OUT behind. The shipped model's training set (the model card's "Data"), from the base set and
# four sets of 34 new buildings each (`semmap sim dataset ... --first-seed 2000`, 3000, 4000, 5000):
#   bash models/combine.sh out/dataset-wide out/dataset2 out/dataset-extra-2000 out/dataset-extra-3000 \
#       out/dataset-extra-4000 out/dataset-extra-5000
# A set with fewer old buildings and more new ones is built the same way, e.g.:
#   bash models/combine.sh out/dataset-new out/dataset2 out/dataset-extra-5000 out/dataset-extra-6000 \
#       out/dataset-extra-7000
set -euo pipefail
[[ $# -ge 2 ]] || { sed -n 2,16p "$0"; exit 2; }
OUT=$1
BASE=$2
shift 2
for d in "$BASE" "$@"; do
    [[ -f $d/data.yaml && -d $d/images/train && -d $d/labels/train ]] \
        || { echo "combine: $d is not a semmap sim dataset (no data.yaml, images/train, labels/train)" >&2; exit 2; }
done
[[ ! -e $OUT ]] || { echo "combine: $OUT exists; remove it first" >&2; exit 2; }
complete=0
trap '[[ $complete == 1 ]] || rm -rf "$OUT"' EXIT
mkdir -p "$OUT"/images/{train,val} "$OUT"/labels/{train,val}
link_all() {  # link_all SRC_DIR DST_DIR
    local src dst f
    src=$(realpath "$1")
    dst=$2
    for f in "$src"/*; do
        [[ -e $f ]] || continue
        [[ ! -e $dst/${f##*/} ]] || { echo "combine: ${f##*/} is in two datasets (same building seeds?)" >&2; exit 1; }
        ln -s "$f" "$dst/"
    done
}
for d in "$BASE" "$@"; do
    link_all "$d/images/train" "$OUT/images/train"
    link_all "$d/labels/train" "$OUT/labels/train"
done
link_all "$BASE/images/val" "$OUT/images/val"
link_all "$BASE/labels/val" "$OUT/labels/val"
sed "s|^path:.*|path: $(realpath "$OUT")|" "$BASE/data.yaml" > "$OUT/data.yaml"
grep -q "^path: " "$OUT/data.yaml" || { echo "combine: $BASE/data.yaml has no path: line" >&2; exit 1; }
complete=1
echo "combine: $OUT: $(ls "$OUT/images/train" | wc -l) training and $(ls "$OUT/images/val" | wc -l) validation images"
