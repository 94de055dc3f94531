"""Recall at (1.5 m, 20 deg) and (0.5 m, 10 deg) of the three runs of multi_reference.py, side by side,
and per query whether both references together beat each alone.

    python scripts/multi_reference_report.py DATASET OUT_DIR
"""

import argparse
import json
from pathlib import Path

import numpy as np

from neurhal_loc.data import load_dataset
from neurhal_loc.geometry import pose_errors
from neurhal_loc.naming import records_path
from neurhal_loc.stores.results import read_results

parser = argparse.ArgumentParser()
parser.add_argument("dataset", type=Path)
parser.add_argument("out", type=Path)
args = parser.parse_args()
ds = load_dataset(args.dataset)
for estimator in ("nre", "lr"):
    correct = {}
    for run in ("first", "second", "both"):
        path = args.out / f"{estimator}-{run}.txt"
        poses = read_results(path)
        queries = [json.loads(line)["query"] for line in records_path(path).read_text().splitlines()]
        errors = {q: pose_errors(poses[q], ds[q].cam_from_world) if q in poses else (np.inf, np.inf) for q in queries}
        correct[run] = {t: {q for q, (r, e) in errors.items() if e < t[0] and r < t[1]} for t in ((1.5, 20), (0.5, 10))}
        n = len(queries)
    for t in ((1.5, 20), (0.5, 10)):
        row = "  ".join(f"{run} {100 * len(correct[run][t]) / n:.1f}%" for run in ("first", "second", "both"))
        either = correct["first"][t] | correct["second"][t]
        print(f"{estimator:3s} at ({t[0]} m, {t[1]} deg): {row}   (either alone: {100 * len(either) / n:.1f}%, "
              f"both right where neither alone: {len(correct['both'][t] - either)}, "
              f"both wrong where one alone was right: {len(either - correct['both'][t])}; {n} queries)")
