#!/usr/bin/env bash
# The README's Results table for a set of weights, on the pair sets scripts/eval_sets.sh builds:
#   bash scripts/results_table.sh WEIGHTS TAG [match options...]
# e.g. bash scripts/results_table.sh neurhal_loc/weights/neurhal-cpu.pt ship
#      bash scripts/results_table.sh neurhal_loc/weights/neurhal-cpu.pt grid --keypoint-layout grid
# For each set (holo: the HoloLens validation half, where choices are made; tum: TUM fr1/rpy, where they are
# reported), into OUT/SET-TAG/: maps.h5 (match with the options given), one localize run per row of the table,
# and report/ (evaluate over every row, by overlap bin). XFeat's matches and poses are made once per set, in
# OUT/SET-xfeat/, on TUM also with the queries turned as match turns them. Every step resumes: a rerun continues.
# About 10 minutes for HoloLens and 15 for TUM on 2 cores (the first time; XFeat's runs included).
set -euo pipefail
[ $# -ge 2 ] || { sed -n 2,5p "$0" >&2; exit 2; }
W=$1
TAG=$2
shift 2
OUT=${NEURHAL_EVAL_OUT:-outputs/eval}
DATA=${NEURHAL_SHARED_DATA:-../shared/data}
for SET in holo tum; do
  case $SET in
    holo) D=$DATA/hololens_dvmvs ;;
    tum) D=$DATA/tum_fr1_rpy ;;
  esac
  P=$OUT/$SET-consistent-pairs.txt
  [ -e "$P" ] || { echo "$P is missing: run scripts/eval_sets.sh first" >&2; exit 2; }
  O=$OUT/$SET-$TAG
  B=$OUT/$SET-xfeat
  mkdir -p "$O" "$B"
  L=(neurhal-loc localize --dataset "$D" --pairs "$P")
  neurhal-loc match --dataset "$D" --pairs "$P" --weights "$W" --output "$O/maps.h5" "$@"
  neurhal-loc match --dataset "$D" --pairs "$P" --method xfeat --output "$B/xfeat.h5"
  "${L[@]}" --maps "$O/maps.h5" --output "$O/nre.txt"
  "${L[@]}" --maps "$O/maps.h5" --output "$O/nre-noagree.txt" --no-argmax-agreement
  "${L[@]}" --maps "$O/maps.h5" --output "$O/nre-every.txt" --min-confident-share 0
  "${L[@]}" --maps "$O/maps.h5" --output "$O/argmax.txt" --estimator lo-ransac
  "${L[@]}" --maps "$O/maps.h5" --matches "$B/xfeat.h5" --output "$O/nre-xfeat.txt" --estimator nre
  "${L[@]}" --maps "$O/maps.h5" --matches "$B/xfeat.h5" --output "$O/auto-xfeat.txt" --estimator auto
  "${L[@]}" --matches "$B/xfeat.h5" --output "$B/xfeat-lo-ransac.txt" --estimator lo-ransac
  rows=(--results "NeurHal+NRE=$O/nre.txt" --results "no argmax agreement=$O/nre-noagree.txt"
        --results "every pose given=$O/nre-every.txt" --results "NeurHal+LO-RANSAC argmax=$O/argmax.txt"
        --results "NRE maps+XFeat=$O/nre-xfeat.txt" --results "auto=$O/auto-xfeat.txt"
        --results "XFeat+LO-RANSAC=$B/xfeat-lo-ransac.txt")
  if [ $SET = tum ]; then
    [ -e "$B/xfeat-turned.h5" ] || python scripts/turned_local_matches.py "$D" "$P" "$B/xfeat-turned.h5" --method xfeat
    "${L[@]}" --matches "$B/xfeat-turned.h5" --output "$B/xfeat-turned-lo-ransac.txt" --estimator lo-ransac
    rows+=(--results "XFeat+LO-RANSAC, turned=$B/xfeat-turned-lo-ransac.txt")
  fi
  neurhal-loc evaluate --dataset "$D" --pairs "$P" "${rows[@]}" --output-dir "$O/report"
done
