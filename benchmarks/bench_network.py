"""NeurHal forward pass: seconds per pair and peak memory, float32 and bfloat16 autocast, against a
naive attention baseline (dense softmax(g QK^T) V) measured in the same run.

Each configuration runs in its own subprocess so that peak RSS is its own.

    python benchmarks/bench_network.py [--quick] [--no-bf16] [--weights PATH]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

CONFIGS = [
    # (width, height, keypoints)
    (640, 480, 1200),
    (320, 240, 300),
]


def run_one(width: int, height: int, keypoints: int, dtype: str, attention: str, weights: str | None, repeats: int) -> dict:
    import torch

    import neurhal_loc.model.attention as attn
    from neurhal_loc.model.paper import PaperNeurHal
    from neurhal_loc.model.precision import autocast

    if attention == "naive":
        def naive(q, k, v, chunk=0):
            s = q @ k.transpose(-1, -2) / q.shape[-1] ** 0.5
            g = torch.sigmoid(s.amax(-1, keepdim=True))
            return torch.softmax(g * s, -1) @ v

        attn.gated_attention = naive
    if weights:
        from neurhal_loc.model.weights import load_model

        model, _ = load_model(weights)
    else:
        model = PaperNeurHal().eval()
    src, tgt = torch.rand(1, 3, height, width), torch.rand(1, 3, height, width)
    kps = torch.rand(1, keypoints, 2) * torch.tensor([width - 1.0, height - 1.0])
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    times = []
    with torch.no_grad(), autocast(dtype, "cpu"):
        for _ in range(repeats + 1):
            t0 = time.perf_counter()
            model(src, tgt, kps, keypoint_chunk=400)
            times.append(time.perf_counter() - t0)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"seconds": min(times[1:]), "peak_rss_gb": peak / 1e6, "added_rss_gb": (peak - rss0) / 1e6}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="320x240 only")
    parser.add_argument("--weights", default=None, help="a checkpoint (default: the paper configuration, random weights)")
    parser.add_argument("--repeats", type=int, default=4, help="timed runs after one warm-up; the fastest is kept")
    parser.add_argument("--no-bf16", action="store_true", help="skip bfloat16 autocast (emulated, so about 20x slower, "
                        "on CPUs without AMX/AVX512-BF16)")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(run_one(**json.loads(args.child))))
        return
    import torch

    from neurhal_loc.model.precision import cpu_has_native_bf16, resolve_precision

    print(f"native bfloat16 on this CPU: {'yes' if cpu_has_native_bf16() else 'no'}; match's --precision auto runs "
          f"{resolve_precision('auto', 'cpu')}; threads: {torch.get_num_threads()}")
    configs = CONFIGS[1:] if args.quick else CONFIGS
    rows = []
    for w, h, n in configs:
        runs = [("fp32", "sdpa"), ("bf16", "sdpa"), ("fp32", "naive")]
        for dtype, attention in [r for r in runs if not (args.no_bf16 and r[0] == "bf16")]:
            child = json.dumps({"width": w, "height": h, "keypoints": n, "dtype": dtype, "attention": attention,
                                "weights": args.weights, "repeats": args.repeats})
            out = subprocess.run([sys.executable, __file__, "--child", child], capture_output=True, text=True)
            if out.returncode != 0:
                res = {"error": out.stderr.strip().splitlines()[-1] if out.stderr else f"exit {out.returncode}"}
            else:
                res = json.loads(out.stdout.strip().splitlines()[-1])
            rows.append(((w, h, n, dtype, attention), res))
            print(f"{w}x{h} {n:5d} kps  {dtype}  {attention:5s}  ", end="")
            print(f"{res['seconds']:7.2f} s/pair  peak {res['peak_rss_gb']:.2f} GB" if "seconds" in res else res["error"], flush=True)
    base = {k[:3]: r for k, r in rows if k[3:] == ("fp32", "naive") and "seconds" in r}
    for key, res in rows:
        if key[3:] != ("fp32", "naive") and key[:3] in base and "seconds" in res:
            b = base[key[:3]]
            print(f"ratio vs naive fp32 at {key[0]}x{key[1]} ({key[3]} {key[4]}): time {res['seconds'] / b['seconds']:.2f}x, "
                  f"peak memory {res['peak_rss_gb'] / b['peak_rss_gb']:.2f}x")


if __name__ == "__main__":
    main()
