#!/usr/bin/env bash
# The two real pair sets every figure since issue 33 is measured on, rebuilt from the data (outputs/ is not kept):
#   bash scripts/eval_sets.sh [OUT]      (default OUT: outputs/eval)
# OUT/holo-pairs.txt: the HoloLens walk's second half (frames 94-186, never trained on), each query once, at most 15
#   frames from its reference; OUT/holo-consistent-pairs.txt: the 91 of them dataset check-poses does not flag.
#   Every weight, threshold and size is chosen on it.
# OUT/tum-pairs.txt: TUM fr1/rpy by overlap bin; OUT/tum-consistent-pairs.txt: the 159 of them not flagged (the
#   report scene: nothing is chosen on it).
# Each step is skipped when its file exists, so a rerun continues.
set -euo pipefail
OUT=${1:-outputs/eval}
DATA=${NEURHAL_SHARED_DATA:-../shared/data}
H=$DATA/hololens_dvmvs
T=$DATA/tum_fr1_rpy
mkdir -p "$OUT"

consistent() {  # check-poses report -> the pairs it does not flag inconsistent
  awk '!/^#/ && NF >= 2 && !/inconsistent/ {print $1, $2}' "$1"
}

if [ ! -e "$OUT/holo-second-half.txt" ]; then
  python - "$H" "$OUT/holo-second-half.txt" <<'EOF'
import sys
from neurhal_loc.data import load_dataset
names = [f.name for f in load_dataset(sys.argv[1]).frames]
open(sys.argv[2], "w").write("".join(n + "\n" for n in names[94:]))
EOF
fi
[ -e "$OUT/holo-pairs.txt" ] || neurhal-loc pairs overlap --dataset "$H" --query-list "$OUT/holo-second-half.txt" \
  --reference-list "$OUT/holo-second-half.txt" --max-frame-gap 15 --total 100 --output "$OUT/holo-pairs.txt"
[ -e "$OUT/tum-pairs.txt" ] || neurhal-loc pairs overlap --dataset "$T" --bins 0.02,0.1,0.2,0.3,0.5,0.8 --total 180 \
  --output "$OUT/tum-pairs.txt"
for set in holo:$H tum:$T; do
  name=${set%%:*}
  root=${set#*:}
  [ -e "$OUT/$name-check-poses.txt" ] || neurhal-loc dataset check-poses "$root" --pairs "$OUT/$name-pairs.txt" \
    --second-matcher disk-lightglue --output "$OUT/$name-check-poses.txt"
  consistent "$OUT/$name-check-poses.txt" > "$OUT/$name-consistent-pairs.txt"
  echo "$name: $(grep -vc '^#' "$OUT/$name-pairs.txt") pairs, $(wc -l < "$OUT/$name-consistent-pairs.txt") consistent"
done
