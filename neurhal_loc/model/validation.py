"""Validation figures of a NeurHal checkpoint on a dataset: per-task NRE and argmax error
(the paper's Fig. 3), on pairs drawn by visual overlap."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..data.dataset import Dataset
from ..geometry import Size
from ..train.data import PairSource, build_sample, collate
from .metrics import MapStatistics
from .neurhal import NeurHal
from .precision import autocast


@torch.no_grad()
def validate_on_dataset(
    model: NeurHal,
    dataset: Dataset,
    image_size: Size,
    pairs: int = 50,
    overlap: tuple[float, float] = (0.02, 0.5),
    seed: int = 0,
    max_keypoints: int = 400,
    cache_dir: Path | None = None,
    precision: str = "fp32",
    time_range: tuple[float, float] = (0.0, 1.0),
    max_frame_gap: int | None = None,
) -> dict:
    """Per-task statistics over ``pairs`` pairs drawn at random among those with overlap in range (of
    the frames in ``time_range``, at most ``max_frame_gap`` frames apart), for the maps and for a raw
    nearest-neighbour search on the same trunk's compressed features (``nearest_neighbour``: its
    argmax figures; its NRE is not a probability and is left out).

    Errors are in pixels of the dataset's own resolution; ``precision`` is a resolved one (fp32 or bf16).
    """
    source = PairSource(dataset, overlap, cache_dir, time_range=time_range, max_frame_gap=max_frame_gap)
    rng = np.random.default_rng(seed)
    picks = rng.choice(len(source), size=min(pairs, len(source)), replace=False)
    plane = model.plane(image_size)
    stats = MapStatistics(plane, pixel_scale=source.frames[0].image_size[0] / image_size[0])
    nn_stats = MapStatistics(plane, pixel_scale=stats.pixel_scale)
    device = next(model.parameters()).device
    for p in picks:
        i, j = source.pairs[p]
        sample = build_sample(source.frames[i], source.frames[j], image_size, plane, max_keypoints, rng,
                              overlap=source.overlaps[p])
        batch = {k: v.to(device) for k, v in collate([sample]).items()}
        with autocast(precision, device):
            log_maps = model(batch["source"], batch["target"], batch["keypoints"])
        stats.add(log_maps, batch["cells"], batch["labels"], batch["valid"])
        with autocast(precision, device):
            similarity = model.nearest_neighbour_maps(batch["source"], batch["target"], batch["keypoints"])
        nn_stats.add(similarity, batch["cells"], batch["labels"], batch["valid"])
    nearest = {task: {k: v for k, v in s.items() if not k.startswith("nre")} for task, s in nn_stats.summary().items()}
    return {"pairs": len(picks), "overlap": list(overlap), "image_size": list(image_size), "tasks": stats.summary(),
            "nearest_neighbour": nearest}
