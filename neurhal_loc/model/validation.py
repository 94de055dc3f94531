"""Validation figures of a NeurHal checkpoint on a dataset: per-task NRE and argmax error
(the paper's Fig. 3), on pairs drawn by visual overlap."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..data.dataset import Dataset
from ..geometry import Size
from ..stores.atomic import TextKind
from .precision import PRECISIONS
from ..options import setting


@dataclass(frozen=True)
class ValidateOptions:
    """What ``model validate`` draws and how it runs the network (torch is imported only when it does)."""

    network_size: Size | None = setting(None, "Network input size (default: the weights' network height, else their "
                                        "training height, at each dataset's aspect).", flag="--resize", kind="size")
    pair_count: int = setting(50, "Pairs drawn per dataset.", low=1)
    overlap: tuple[float, ...] = setting((0.02, 0.5), "Overlap range of the pairs drawn.", kind="floats", metavar="LOW,HIGH")
    seed: int = setting(0, "Random seed of the draw.")
    precision: str = setting("auto", "auto: bfloat16 autocast where the CPU runs it natively, else float32.",
                             choices=PRECISIONS)
    time_range: tuple[float, ...] = setting((0.0, 1.0), "Share of each sequence, in capture order, to draw frames from "
                                            "(e.g. 0.5,1 for its second half).", kind="floats", metavar="START,END")
    max_frame_gap: int | None = setting(None, "Only pairs at most this many frames apart (tracking that drifts on "
                                        "revisits).", low=1)

    def __post_init__(self) -> None:
        from ..errors import UsageError

        if len(self.overlap) != 2 or not self.overlap[0] < self.overlap[1]:
            raise UsageError(f"the overlap range is LOW,HIGH with LOW < HIGH; got {self.overlap}")
        if len(self.time_range) != 2 or not 0.0 <= self.time_range[0] < self.time_range[1] <= 1.0:
            raise UsageError(f"the time range is START,END shares of the sequence, 0 <= START < END <= 1; got {self.time_range}")


VALIDATION_KEYS = ("weights", "datasets")  # what every validate_checkpoint output holds (precision came later)


def _validation_problem(text: str) -> str | None:
    """Why ``text`` is not a model validate output (None: it is one)."""
    import json

    try:
        doc = json.loads(text)
    except ValueError:
        return "not JSON"
    if not isinstance(doc, dict) or not all(k in doc for k in VALIDATION_KEYS):
        return f"JSON without the keys {', '.join(VALIDATION_KEYS)}"
    return None


VALIDATION_FILE = TextKind("a model validate output", _validation_problem)


def validate_checkpoint(weights: Path | None, datasets: dict[str, Dataset], options: ValidateOptions = ValidateOptions(),
                        output: Path | None = None) -> dict:
    """``model validate``: the figures of checkpoint ``weights`` (default: the shipped ones) on each dataset,
    at ``options.network_size`` or the weights' default height at the dataset's aspect; also written to ``output``
    as JSON when given."""
    from ..stores.atomic import check_replaceable, write_text_atomic
    from .precision import resolve_precision
    from .weights import load_model, weights_network_size

    if output is not None:  # before any work: a file of another kind is never replaced
        check_replaceable(output, VALIDATION_FILE)
    net, meta = load_model(weights)
    precision = resolve_precision(options.precision, "cpu")
    results = {"weights": meta, "precision": precision, "datasets": {}}
    for name, dataset in datasets.items():
        size = options.network_size or weights_network_size(meta, dataset.frames[0].image_size)
        results["datasets"][name] = validate_on_dataset(net, dataset, size, options.pair_count, tuple(options.overlap), options.seed,
                                                        precision=precision, time_range=tuple(options.time_range),
                                                        max_frame_gap=options.max_frame_gap)
    if output is not None:
        import json

        write_text_atomic(output, json.dumps(results, indent=1), VALIDATION_FILE)
    return results


def validate_on_dataset(
    model,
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
    argmax figures; its NRE is not a probability and is left out), and for the maps outpainted by the
    pair's own motion (``outpainted_maps``, model/outpainting.py; ``fitted_pairs`` of them had a fit).

    Errors are in pixels of the dataset's own resolution; ``precision`` is a resolved one (fp32 or bf16).
    """
    import torch

    from ..train.data import PairSource, build_sample, collate
    from .metrics import MapStatistics
    from .outpainting import outpainted_log_maps
    from .precision import autocast

    source = PairSource(dataset, overlap, cache_dir, time_range=time_range, max_frame_gap=max_frame_gap)
    rng = np.random.default_rng(seed)
    picks = rng.choice(len(source), size=min(pairs, len(source)), replace=False)
    plane = model.plane(image_size)
    stats = MapStatistics(plane, pixel_scale=source.frames[0].image_size[0] / image_size[0])
    nn_stats = MapStatistics(plane, pixel_scale=stats.pixel_scale)
    outpainted_stats = MapStatistics(plane, pixel_scale=stats.pixel_scale)
    fitted = 0
    device = next(model.parameters()).device
    for p in picks:
        i, j = source.pairs[p]
        sample = build_sample(source.frames[i], source.frames[j], image_size, plane, max_keypoints, rng,
                              overlap=source.overlaps[p])
        batch = {k: v.to(device) for k, v in collate([sample]).items()}
        with torch.no_grad(), autocast(precision, device):
            log_maps = model(batch["source"], batch["target"], batch["keypoints"])
        stats.add(log_maps, batch["cells"], batch["labels"], batch["valid"])
        outpainted, H = outpainted_log_maps(log_maps[0], batch["keypoints"][0], plane, usable=batch["valid"][0])
        outpainted_stats.add(outpainted[None], batch["cells"], batch["labels"], batch["valid"])
        fitted += H is not None
        with torch.no_grad(), autocast(precision, device):
            similarity = model.nearest_neighbour_maps(batch["source"], batch["target"], batch["keypoints"])
        nn_stats.add(similarity, batch["cells"], batch["labels"], batch["valid"])
    nearest = {task: {k: v for k, v in s.items() if not k.startswith("nre")} for task, s in nn_stats.summary().items()}
    return {"pairs": len(picks), "overlap": list(overlap), "image_size": list(image_size), "tasks": stats.summary(),
            "nearest_neighbour": nearest,
            "outpainted_maps": {"fitted_pairs": fitted, "tasks": outpainted_stats.summary()}}
