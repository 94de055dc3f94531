#!/usr/bin/env bash
# NeurHal weights on the real evaluation sets, beside the shipped weights and the local matchers:
#   bash scripts/evaluate_weights.sh WEIGHTS TAG
# 1. the maps' figures (model validate, as in the model card): HoloLens validation half, TUM fr1/rpy;
# 2. the whole chain (pipelines/compare.py) on the HoloLens validation-half pairs (93) and TUM (150),
#    the local matchers' stores and poses copied from the shipped weights' runs (they do not depend on
#    NeurHal's weights), so only NeurHal runs;
# 3. evaluate on the check-poses-consistent pairs (91 and 137), the shipped weights' NeurHal rows beside.
# Figures already in outputs/eval/validate-*-TAG.json are kept. Reads and writes outputs/eval/ (the shipped weights' runs are outputs/eval/{holo,tum}-ship).
set -euo pipefail
W=$1
TAG=$2
H=../shared/data/hololens_dvmvs
T=../shared/data/tum_fr1_rpy
mkdir -p outputs/eval
[ -e outputs/eval/validate-holo-$TAG.json ] || neurhal-loc model validate $H --weights $W --pair-count 40 --time-range 0.5,1 --max-frame-gap 15 --overlap 0.02,0.7 \
    --output outputs/eval/validate-holo-$TAG.json
[ -e outputs/eval/validate-tum-$TAG.json ] || neurhal-loc model validate $T --weights $W --pair-count 40 --overlap 0.02,0.7 --output outputs/eval/validate-tum-$TAG.json
for set in holo tum; do
  dst=outputs/eval/$set-$TAG
  mkdir -p $dst
  for f in outputs/eval/$set-ship/pairs.txt* outputs/eval/$set-ship/matches-* outputs/eval/$set-ship/results-sift* \
           outputs/eval/$set-ship/results-xfeat-lo* outputs/eval/$set-ship/results-disk* outputs/eval/$set-ship/results-identity*; do
    [ -e "$f" ] && cp -n "$f" $dst/
  done
done
python pipelines/compare.py $H outputs/eval/holo-$TAG --weights $W
python pipelines/compare.py $T outputs/eval/tum-$TAG --weights $W
report() {  # dataset set consistent-pairs
  neurhal-loc evaluate --dataset $1 --pairs $3 \
    --results "NeurHal+NRE (shipped)=outputs/eval/$2-ship/results-neurhal-nre.txt" \
    --results "NeurHal+NRE ($TAG)=outputs/eval/$2-$TAG/results-neurhal-nre.txt" \
    --results "NeurHal+LO-RANSAC ($TAG)=outputs/eval/$2-$TAG/results-neurhal-lo-ransac.txt" \
    --results "NeurHal+XFeat NRE ($TAG)=outputs/eval/$2-$TAG/results-neurhal-xfeat-nre.txt" \
    --results "auto NeurHal+XFeat ($TAG)=outputs/eval/$2-$TAG/results-auto-neurhal-xfeat.txt" \
    --results "XFeat=outputs/eval/$2-ship/results-xfeat-lo-ransac.txt" \
    --results "DISK+LightGlue=outputs/eval/$2-ship/results-disk-lightglue-lo-ransac.txt" \
    --results "identity=outputs/eval/$2-ship/results-identity.txt" \
    --maps outputs/eval/$2-$TAG/maps.h5 --output-dir outputs/eval/report-$2-$TAG
}
report $H holo outputs/eval/holo-val-consistent-pairs.txt
report $T tum outputs/eval/tum-consistent-pairs.txt
