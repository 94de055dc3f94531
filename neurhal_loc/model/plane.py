"""The correspondence-map plane: the query image's feature grid padded by gamma on each side, and
the affine K_C that maps query-image pixels to its cells (pixel-centre convention throughout)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..geometry import Size


@dataclass(frozen=True)
class MapPlane:
    image_size: Size  # query image (width, height) the network saw
    stride: int
    pad: tuple[int, int]  # cells of padding on each side (x, y)

    @classmethod
    def for_image(cls, image_size: Size, stride: int, gamma: float) -> "MapPlane":
        w, h = image_size
        if w % stride or h % stride:
            raise ValueError(f"image size {w}x{h} is not a multiple of the network stride {stride}")
        return cls(tuple(image_size), stride, (int(round(gamma * w / stride)), int(round(gamma * h / stride))))

    @property
    def feature_size(self) -> Size:
        return self.image_size[0] // self.stride, self.image_size[1] // self.stride

    @property
    def size(self) -> Size:
        """(width, height) of the padded plane, in cells."""
        fw, fh = self.feature_size
        return fw + 2 * self.pad[0], fh + 2 * self.pad[1]

    @property
    def cells(self) -> int:
        w, h = self.size
        return w * h

    @property
    def K_C(self) -> np.ndarray:
        """Query pixel -> plane cell: x_cell = (x + 0.5) / stride - 0.5 + pad_x (cell centres at integers)."""
        s = 1.0 / self.stride
        return np.array([[s, 0.0, (s - 1) / 2 + self.pad[0]], [0.0, s, (s - 1) / 2 + self.pad[1]], [0.0, 0.0, 1.0]])

    def pixel_to_cell(self, pixels: np.ndarray) -> np.ndarray:
        """K_C on (N, 2) query pixels."""
        return pixels @ self.K_C[:2, :2].T + self.K_C[:2, 2]

    def cell_to_pixel(self, cells: np.ndarray) -> np.ndarray:
        """Inverse of K_C on (N, 2) points."""
        return (cells - np.array(self.pad) + 0.5) * self.stride - 0.5

    def contains(self, cells: np.ndarray) -> np.ndarray:
        """Whether continuous cell coordinates can be bilinearly read inside the plane."""
        w, h = self.size
        x, y = cells[..., 0], cells[..., 1]
        with np.errstate(invalid="ignore"):
            return (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)


def store_plane(attrs: dict) -> MapPlane:
    """The plane of a maps store's maps, from its attributes (network size, gamma, the model's stride)."""
    stride = int((attrs.get("model_config") or {}).get("stride", 8))
    return MapPlane.for_image(tuple(attrs["network_size"]), stride, float(attrs["gamma"]))


def cell_xy(index: torch.Tensor, width: int) -> torch.Tensor:
    """(x, y) float cells (..., 2) of flat indices into a row-major grid ``width`` cells wide."""
    return torch.stack([index % width, torch.div(index, width, rounding_mode="floor")], -1).float()


def cell_centres(h: int, w: int, stride: int, device) -> torch.Tensor:
    """(1, h*w, 2) pixel coordinates (x, y) of the centres of a 1/stride grid's cells, row by row."""
    ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    return torch.stack([(xs + 0.5) * stride - 0.5, (ys + 0.5) * stride - 0.5], -1).view(1, -1, 2).float()


def plane_cell_centres(plane: MapPlane, device) -> torch.Tensor:
    """(1, cells, 2) query-pixel coordinates (x, y) of the centres of every cell of the padded plane, row by row
    (outside the image for the padding's)."""
    (wp, hp), (px, py) = plane.size, plane.pad
    return cell_centres(hp, wp, plane.stride, device) - plane.stride * torch.tensor([px, py], device=device)


def in_image_mask(plane: MapPlane, device) -> torch.Tensor:
    """(cells,) bool over the padded plane, row by row: True on the query image's cells."""
    (wp, hp), (px, py), (w, h) = plane.size, plane.pad, plane.feature_size
    mask = torch.zeros(hp, wp, dtype=torch.bool, device=device)
    mask[py : py + h, px : px + w] = True
    return mask.flatten()
