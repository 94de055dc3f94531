"""Does giving NRE several references per query help? From an evaluation pairs file (one reference
per query), pick for each query a second reference whose overlap with it is as close as possible to
the first one's (so the second is neither easier nor harder), and write three pairs files: the first
reference alone, the second alone, and both (one NRE optimisation over the maps of both).

    python scripts/multi_reference.py DATASET PAIRS OUT_DIR [--queries 60]

Then match OUT_DIR/both.txt once (its maps serve all three), localize each file as
OUT_DIR/{nre,lr}-{first,second,both}.txt and compare with scripts/multi_reference_report.py.
"""

import argparse
from pathlib import Path

import numpy as np

from neurhal_loc.data import load_dataset
from neurhal_loc.covisibility import frame_overlaps
from neurhal_loc.stores.pairs import read_pairs, write_pairs

parser = argparse.ArgumentParser()
parser.add_argument("dataset", type=Path)
parser.add_argument("pairs", type=Path)
parser.add_argument("out", type=Path)
parser.add_argument("--queries", type=int, default=60)
args = parser.parse_args()
ds = load_dataset(args.dataset)
pairs = read_pairs(args.pairs)
picks = np.linspace(0, len(pairs) - 1, min(args.queries, len(pairs))).astype(int)
pairs = [pairs[i] for i in picks]
overlaps = frame_overlaps([ds[q] for q, _ in pairs], ds.frames)
names = [f.name for f in ds.frames]
first, second = [], []
for (q, r), row in zip(pairs, overlaps):
    target = row[names.index(r)]
    candidates = [j for j in np.argsort(np.abs(row - target)) if names[j] not in (q, r)]
    first.append((q, r))
    second.append((q, names[candidates[0]]))
args.out.mkdir(parents=True, exist_ok=True)
write_pairs(args.out / "first.txt", first)
write_pairs(args.out / "second.txt", second)
write_pairs(args.out / "both.txt", [p for pair in zip(first, second) for p in pair])
print(f"{len(first)} queries: first.txt, second.txt and both.txt in {args.out}")
