"""Markdown tables of `neurhal-loc model validate --output figures.json` (for the model card)."""

import json
import sys

doc = json.load(open(sys.argv[1]))
for root, res in doc["datasets"].items():
    print(f"\n{root}: {res['pairs']} pairs, overlap {res['overlap'][0]:.2f}-{res['overlap'][1]:.2f}, "
          f"network input {res['image_size'][0]}x{res['image_size'][1]}\n")
    print("| task | keypoints | NRE mean | NRE median | uniform ln\\|Omega\\| | argmax error mean / median (px) | random prediction (px) |")
    print("|---|---|---|---|---|---|---|")
    for task in ("identified", "inpainted", "outpainted"):
        t = res["tasks"].get(task)
        if t:
            print(f"| {task} | {t['keypoints']} | {t['nre_mean']:.2f} | {t['nre_median']:.2f} | {t['uniform_nre']:.2f} | "
                  f"{t['argmax_px_mean']:.1f} / {t['argmax_px_median']:.1f} | {t['random_px_mean']:.1f} |")
