"""The paper's qualitative figure for a pair: the reference image with keypoints; the query image (dashed border)
with a keypoint's correspondence map overlaid as probability, over as much of the padded plane as its argmax and
its ground-truth correspondent (when the query has a pose) need, with a colour bar."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from .geometry import relative_pose, warp
from .pose.correspondences import map_argmax
from .stores.maps import PairMaps

COLORS = ("#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4")


def default_keypoints(pm: PairMaps, count: int = 3) -> list[int]:
    """Peaked keypoints spread over the reference image: among the quarter most peaked (lowest best NLL), the most
    peaked first, then each time the one farthest from those already chosen."""
    best = np.array([nll.min() if len(nll) else np.inf for nll in pm.cells_nll])
    candidates = np.argsort(best, kind="stable")[: max(count, int(np.isfinite(best).sum()) // 4)]
    if not len(candidates):
        return [0]
    chosen = [int(candidates[0])]
    xy = pm.keypoints[candidates].astype(np.float64)
    while len(chosen) < min(count, len(candidates)):
        gap = np.min(np.linalg.norm(xy[:, None] - pm.keypoints[chosen][None].astype(np.float64), axis=2), axis=1)
        chosen.append(int(candidates[int(np.argmax(gap))]))
    return chosen


def pair_figure(pm: PairMaps, reference, query, path: str | Path, keypoints: Sequence[int] | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import PowerNorm
    from matplotlib.patches import Rectangle

    keypoints = list(keypoints) if keypoints else default_keypoints(pm)
    src, tgt = reference.load_color(), query.load_color()
    W, H = pm.plane_size
    dense = pm.dense_nll()
    K_C_inv = np.linalg.inv(pm.K_C)
    # the plane's extent in query pixels: cell centres at 0..W-1 are pixels K_C^-1 (cell)
    x0, y0 = (K_C_inv @ [-0.5, -0.5, 1])[:2]
    x1, y1 = (K_C_inv @ [W - 0.5, H - 0.5, 1])[:2]
    truth = None
    if query.has_pose and reference.has_pose:
        uv, z = warp(pm.keypoints[keypoints].astype(np.float64), pm.depth[keypoints].astype(np.float64), reference.K,
                     query.K, relative_pose(query.cam_from_world, reference.cam_from_world))
        truth = np.where((z > 0)[:, None], uv, np.nan)

    fig, axes = plt.subplots(1, 1 + len(keypoints), figsize=(4.4 * (1 + len(keypoints)), 3.8))
    axes[0].imshow(src)
    axes[0].set_title(f"reference {reference.name}", fontsize=8)
    for k, color in zip(keypoints, COLORS):
        axes[0].plot(*pm.keypoints[k], "o", color=color, ms=7, mec="white")
    h, w = tgt.shape[:2]
    argmax = map_argmax(pm)
    for ax, k, color in zip(axes[1:], keypoints, COLORS):
        probability = np.exp(-dense[k].astype(np.float64))
        probability[dense[k] >= pm.log_omega] = 0.0  # cells not stored: below the truncation
        best = argmax[k]
        marks = [K_C_inv @ [best % W, best // W, 1]] if best >= 0 else []
        if truth is not None and np.isfinite(truth[keypoints.index(k)]).all():
            marks.append(np.r_[truth[keypoints.index(k)], 1.0])
        # the image and a margin, widened to the marks off it, within the plane
        left, top = min([-0.15 * w] + [m[0] - 0.05 * w for m in marks]), min([-0.15 * h] + [m[1] - 0.05 * h for m in marks])
        right, bottom = max([1.15 * w] + [m[0] + 0.05 * w for m in marks]), max([1.15 * h] + [m[1] + 0.05 * h for m in marks])
        ax.set_facecolor("#303030")
        ax.imshow(tgt, extent=(-0.5, w - 0.5, h - 0.5, -0.5))
        # a power scale: a sharp map is one bright cell among faint ones that a linear scale hides
        shown = ax.imshow(np.ma.masked_equal(probability, 0.0), extent=(x0, x1, y1, y0), cmap="inferno", alpha=0.8,
                          norm=PowerNorm(0.4, vmin=0.0, vmax=max(probability.max(), 1e-12)))
        ax.add_patch(Rectangle((-0.5, -0.5), w, h, fill=False, ls="--", ec="white", lw=1.2))
        ax.set_xlim(max(x0, left), min(x1, right))
        ax.set_ylim(min(y1, bottom), max(y0, top))
        if best is not None:
            ax.plot(marks[0][0], marks[0][1], "x", color=color, ms=9, mew=2, label="argmax")
        if truth is not None and np.isfinite(truth[keypoints.index(k)]).all():
            ax.plot(*truth[keypoints.index(k)], "o", mfc="none", mec="cyan", ms=10, mew=2, label="ground truth")
        ax.set_title(f"query {query.name}: map of keypoint {k}", fontsize=8)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6, loc="lower right")
        fig.colorbar(shown, ax=ax, fraction=0.046, pad=0.02).set_label("probability of a cell", fontsize=7)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
