"""The paper's qualitative figure for a pair: source image with keypoints; target image inside its
padded correspondence plane (dashed border) with a keypoint's negative-log map overlaid, and the
ground-truth correspondent when the query has a pose."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from .geometry import relative_pose, warp
from .stores.maps import PairMaps

COLORS = ("#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4")


def default_keypoints(pm: PairMaps, count: int = 3) -> list[int]:
    """The most peaked keypoints (lowest best NLL), spread over the list."""
    best = np.array([nll.min() if len(nll) else np.inf for nll in pm.cells_nll])
    order = np.argsort(best)
    return [int(i) for i in order[: max(count * 8, count)][:: 8][:count]] or [0]


def pair_figure(pm: PairMaps, reference, query, path: str | Path, keypoints: Sequence[int] | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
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

    fig, axes = plt.subplots(1, 1 + len(keypoints), figsize=(4 * (1 + len(keypoints)), 3.4))
    axes[0].imshow(src)
    axes[0].set_title(f"source {reference.name}", fontsize=8)
    for k, color in zip(keypoints, COLORS):
        axes[0].plot(*pm.keypoints[k], "o", color=color, ms=7, mec="white")
    for ax, k, color in zip(axes[1:], keypoints, COLORS):
        ax.set_facecolor("#202020")
        ax.imshow(tgt, extent=(-0.5, tgt.shape[1] - 0.5, tgt.shape[0] - 0.5, -0.5))
        ax.imshow(dense[k], extent=(x0, x1, y1, y0), cmap="magma_r", alpha=0.6, vmin=0, vmax=pm.log_omega)
        ax.add_patch(Rectangle((-0.5, -0.5), tgt.shape[1], tgt.shape[0], fill=False, ls="--", ec="white", lw=1.2))
        ax.set_xlim(x0, x1)
        ax.set_ylim(y1, y0)
        best = pm.cells_index[k][0] if len(pm.cells_index[k]) else None
        if best is not None:
            px = K_C_inv @ [best % W, best // W, 1]
            ax.plot(px[0], px[1], "x", color=color, ms=9, mew=2, label="argmax")
        if truth is not None and np.isfinite(truth[keypoints.index(k)]).all():
            ax.plot(*truth[keypoints.index(k)], "o", mfc="none", mec="cyan", ms=10, mew=2, label="ground truth")
        ax.set_title(f"target {query.name}: -log map of keypoint {k}", fontsize=8)
        ax.legend(fontsize=6, loc="lower right")
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
