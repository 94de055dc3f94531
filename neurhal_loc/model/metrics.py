"""How good correspondence maps are, per task (identified / inpainted / outpainted), as the paper's
Fig. 3: the NRE at the ground-truth correspondent against ln|Omega| (a uniform map), and the
argmax error against the error of a random prediction."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import torch

from ..covisibility import Label
from .loss import inside_plane, read_log_maps
from .plane import MapPlane


# Points per block of mean_distances: a block's distances (points x cells, float64) stay near 100 MB on a 640x480 plane.
DISTANCE_BLOCK = 1024


def mean_distances(points: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """(N,) mean Euclidean distance from each of ``points`` (N, 2) to every row of ``grid`` (M, 2), float64: the
    argmax error of a random prediction. In blocks of points (a pair has thousands, a plane over ten thousand cells)."""
    cells = torch.from_numpy(grid)
    blocks = [torch.cdist(torch.from_numpy(points[i:i + DISTANCE_BLOCK]), cells).mean(1).numpy()
              for i in range(0, len(points), DISTANCE_BLOCK)]
    return np.concatenate(blocks) if blocks else np.zeros(0)


class MapStatistics:
    """Accumulates per-keypoint NRE and argmax errors over pairs, by task."""

    def __init__(self, plane: MapPlane, pixel_scale: float = 1.0):
        self.plane = plane
        self.pixel_scale = pixel_scale  # network pixels -> reported pixels (e.g. full resolution)
        self.values: dict[str, dict[str, list[np.ndarray]]] = defaultdict(lambda: defaultdict(list))
        w, h = plane.size
        gy, gx = np.mgrid[0:h, 0:w]
        self._grid = np.stack([gx.ravel(), gy.ravel()], 1).astype(np.float64)

    @property
    def log_omega(self) -> float:
        """NRE of a uniform map: ln |Omega| (|Omega| = cells + 1, the NRE code's convention)."""
        return float(np.log(self.plane.cells + 1))

    @torch.no_grad()
    def add(self, log_maps: torch.Tensor, cells: torch.Tensor, labels: torch.Tensor, valid: torch.Tensor) -> None:
        """log_maps (B, N, H, W); cells (B, N, 2); labels (B, N); valid (B, N)."""
        W, H = self.plane.size
        ok = (valid & inside_plane(cells, (W, H))).cpu().numpy()
        nre = (-read_log_maps(log_maps.float(), torch.nan_to_num(cells))).clamp(max=self.log_omega).cpu().numpy()
        flat = log_maps.flatten(2).argmax(-1).cpu().numpy()
        argmax = np.stack([flat % W, flat // W], -1).astype(np.float64)
        gt = cells.cpu().numpy().astype(np.float64)
        err = np.linalg.norm(argmax - gt, axis=-1) * self.plane.stride * self.pixel_scale
        labels = labels.cpu().numpy()
        for label in Label:
            sel = ok & (labels == label)
            if not sel.any():
                continue
            task = label.name.lower()
            self.values[task]["nre"].append(nre[sel])
            self.values[task]["argmax_px"].append(err[sel])
            # best cell in the 3x3 cells around the correspondent (the issue-14 measure of matching)
            self.values[task]["within_cell"].append(np.abs(argmax[sel] - gt[sel]).max(-1) <= 1.0)
            # a random prediction: the mean distance from every plane cell to the correspondent
            rand = mean_distances(gt[sel], self._grid)
            self.values[task]["random_px"].append(rand * self.plane.stride * self.pixel_scale)

    def summary(self) -> dict[str, dict[str, float]]:
        out = {}
        for task, v in self.values.items():
            nre = np.concatenate(v["nre"])
            err = np.concatenate(v["argmax_px"])
            rnd = np.concatenate(v["random_px"])
            out[task] = {
                "keypoints": int(nre.size),
                "nre_mean": float(nre.mean()),
                "nre_median": float(np.median(nre)),
                "uniform_nre": self.log_omega,
                "argmax_px_mean": float(err.mean()),
                "argmax_px_median": float(np.median(err)),
                "random_px_mean": float(rnd.mean()),
                "within_cell_share": float(np.concatenate(v["within_cell"]).mean()),
            }
        return out
