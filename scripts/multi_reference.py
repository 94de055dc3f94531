"""Does giving NRE several references per query help? From an evaluation pairs file (one reference
per query), write a second pairs file where each query also gets its next best-overlap references.

    python scripts/multi_reference.py DATASET PAIRS OUT_PAIRS [--extra 1]
"""

import argparse
from pathlib import Path

import numpy as np

from neurhal_loc.data import load_dataset
from neurhal_loc.pairs import frame_overlaps, read_pairs, write_pairs

parser = argparse.ArgumentParser()
parser.add_argument("dataset", type=Path)
parser.add_argument("pairs", type=Path)
parser.add_argument("out", type=Path)
parser.add_argument("--extra", type=int, default=1)
args = parser.parse_args()
ds = load_dataset(args.dataset)
pairs = read_pairs(args.pairs)
queries = [ds[q] for q, _ in pairs]
overlaps = frame_overlaps(queries, ds.frames)
out = []
for (q, r), row in zip(pairs, overlaps):
    out.append((q, r))
    order = [ds.frames[j].name for j in np.argsort(-row)]
    out += [(q, n) for n in order if n not in (q, r)][: args.extra]
write_pairs(args.out, out)
print(f"wrote {len(out)} pairs ({args.extra} extra reference(s) per query) to {args.out}")
