"""Executors: match and localize throughput with the local executor (the baseline) and with Ray at
1 and 2 workers, measured in the same run; then the single writer's commit rate, and from both the
number of workers at which the one writer would become the bottleneck.

    python benchmarks/bench_executors.py [--pairs 24] [--size 320x240] [--weights PATH]

Ray's start-up (a few seconds) is inside the measured time, as a user pays it once per command.
"sharded": each worker writes its own shard of the store (match --sharded).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from neurhal_loc.data import load_dataset
from neurhal_loc.data.synthetic import SceneConfig, SyntheticScene
from neurhal_loc.execution import ExecutorOptions, start_ray
from neurhal_loc.localization import LocalizeOptions, localize
from neurhal_loc.matching import MatchOptions, match_pairs
from neurhal_loc.pairs import overlap_bin_pairs
from neurhal_loc.stores.maps import MapsReader, MapsWriter


def writer_rate(stored: Path, tmp: Path, repeats: int = 40) -> float:
    """Pairs/s the single writer commits, replaying real encoded pairs (no network in the loop)."""
    from neurhal_loc.stores.maps import EncodedPair

    with MapsReader(stored) as reader:
        attrs = dict(reader.attrs)
        maps = [reader.read(q, r) for q, r in reader.pairs]
    step = attrs["log_omega"] / 255
    encoded = [EncodedPair(m.keypoints, m.depth, m.K_C, m.cells_index,
                           [np.rint(v / step).astype(np.uint8) for v in m.cells_nll]) for m in maps]
    t0 = time.perf_counter()
    with MapsWriter(tmp / "writer.h5", attrs) as writer:
        for n in range(repeats):
            writer.write_encoded(f"q{n}", "r", encoded[n % len(encoded)])
    return repeats / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=24)
    parser.add_argument("--size", default="320x240")
    parser.add_argument("--weights", type=Path, default=None)
    args = parser.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        SyntheticScene.generate(2, SceneConfig(frames=30, width=w, height=h)).write(tmp / "scene")
        ds = load_dataset(tmp / "scene")
        pairs, _ = overlap_bin_pairs(ds.frames, ds.frames, args.pairs, (0.02, 0.2, 0.5), seed=0)
        runs = [("local", ExecutorOptions("local")), ("ray, 1 worker", ExecutorOptions("ray", 1)),
                ("ray, 2 workers", ExecutorOptions("ray", 2)), ("ray, 2, sharded", ExecutorOptions("ray", 2))]
        match_rate, localize_rate = {}, {}
        for n, (name, executor) in enumerate(runs):
            out = tmp / f"maps-{n}.h5"
            t0 = time.perf_counter()
            s = match_pairs(ds, ds, pairs, out, MatchOptions(weights=args.weights, network_size=(w, h), sharded="sharded" in name),
                            executor=executor)
            match_rate[name] = s.done / (time.perf_counter() - t0)
            t0 = time.perf_counter()
            loc = localize(ds, ds, pairs, tmp / f"results-{n}.txt", LocalizeOptions("nre", maps=out), executor=executor)
            localize_rate[name] = (loc.localized + len(loc.failed)) / (time.perf_counter() - t0)
        base_m, base_l = match_rate["local"], localize_rate["local"]
        print(f"{len(pairs)} pairs at {w}x{h}, NeurHal weights {args.weights or 'shipped'}")
        for name, _ in runs:
            print(f"  {name:15s} match {match_rate[name]:.3f} pairs/s ({match_rate[name] / base_m:.2f}x local)   "
                  f"localize (NRE) {localize_rate[name]:.3f} queries/s ({localize_rate[name] / base_l:.2f}x local)")
        t0 = time.perf_counter()
        import ray

        start_ray(ExecutorOptions("ray", 2))
        ray.shutdown()
        print(f"starting and stopping a local Ray runtime alone: {time.perf_counter() - t0:.1f} s (inside the Ray rates above)")
        commit = writer_rate(tmp / "maps-0.h5", tmp)
        per_worker = match_rate["local"]  # one process computing pairs back to back
        print(f"single writer commits {commit:.1f} pairs/s; one worker computes {per_worker:.3f} pairs/s, so the writer "
              f"becomes the bottleneck at about {commit / per_worker:.0f} workers of this speed; with --sharded each "
              "worker commits its own pairs and the driver writes nothing")


if __name__ == "__main__":
    main()
