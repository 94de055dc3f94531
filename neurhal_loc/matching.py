"""The match stage: NeurHal correspondence maps for every pair of a pairs file, into a maps.h5 store.

Resumable (pairs already in the store are skipped), and a bad pair (unreadable image, reference
without valid depth, name not in the dataset) is reported, listed in OUTPUT.failed.jsonl and
skipped, never the end of the batch. The pairs run on an executor (execution.py: in this process
or on Ray workers); this process stays the store's only writer.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import time
import uuid
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from .covisibility import grid_keypoints
from .data.dataset import Dataset, check_pair_names
from .data.frame import Frame
from .errors import DatasetError, StoreWriteError, UsageError
from .execution import ExecutorOptions, execute, local_worker_count
from .geometry import Size, default_network_size, pixel_to_network
from .matchers import LOCAL_MATCHERS, MatcherSpec
from .matchers.worker import LocalMatchWorker, PairMatches
from .model.precision import PRECISIONS, resolve_precision
from .model.trunk_cache import TrunkCache
from .naming import failures_path, features_path_for, names_to_pair, shard_files, shards_dir
from .options import setting
from .stores.atomic import write_text_atomic
from .stores.maps import EncodedPair, MapsReader, MapsWriter, check_same_settings, encode_top_cells

if TYPE_CHECKING:
    from .model.rotation import TurnFeatures

logger = logging.getLogger(__name__)



METHODS = ("neurhal", *LOCAL_MATCHERS)
# Matchers whose outputs come in through `import`, not `match` (no wheel here ships their weights)
IMPORTED_METHODS = {name: f"{name}'s outputs come in with `neurhal-loc import {command}`" for name, command in
                    (("superglue", "superglue"), ("superpoint", "superglue"), ("loftr", "loftr"), ("hloc", "hloc"))}


# LightGlue's own pruning threshold for XFeat (the wheel's width_confidence 0.95); chosen on the HoloLens validation
# half against 0.1 and none (model card, "Pruning").
DEFAULT_PRUNE_BELOW = 0.05
# Where the reference keypoints lie: every point of the grid, or every other one in a checkerboard (half as many,
# so the head's attention over them costs about a third less at 640x480); checkerboard chosen on the HoloLens
# validation half (model card, "Keypoint layout").
KEYPOINT_LAYOUTS = ("checkerboard", "grid")


@dataclass(frozen=True)
class MatchOptions:
    """Every setting of the match stage, each default written once (the CLI builds its options from these)."""

    method: str = setting("neurhal", "neurhal: maps.h5; a local matcher: hloc-layout matches.h5 (+ features.h5).",
                          choices=METHODS, elsewhere=IMPORTED_METHODS)
    weights: Path | None = setting(None, "NeurHal checkpoint (default: the shipped weights).", kind="path")
    network_size: Size | None = setting(None, "Network input size (default: the weights' network height, else their "
                                        "training height, at the images' aspect; local matchers: the images' own).",
                                        flag="--resize", kind="size")
    grid_cell: int = setting(8, "NeurHal: keypoint grid cell at the network size (pixels).", low=1)
    keypoint_layout: str = setting("checkerboard", "NeurHal: reference keypoints on every other point of the grid "
                                   "(checkerboard: half as many, match about 1.5x faster at 640x480) or on every point "
                                   "(grid).", choices=KEYPOINT_LAYOUTS)
    max_cells: int = setting(256, "NeurHal: map cells kept per keypoint.", low=1)
    device: str = setting("cpu", "cpu, cuda or cuda:N.", kind="device")
    precision: str = setting("auto", "NeurHal: auto is bfloat16 autocast where the device runs it natively (CPUs with "
                             "AMX or AVX512-BF16, recent GPUs; 1.4x faster on an AMX CPU), else float32.", choices=PRECISIONS)
    features: Path | None = setting(None, "Local matchers: features.h5 (default: OUTPUT-features.h5 beside it).", kind="path")
    max_keypoints: int = setting(2048, "Local matchers: keypoint budget.", low=1)
    sharded: bool = setting(False, "NeurHal with --executor ray: each worker writes its own shard (OUTPUT.shards/), "
                            "read with OUTPUT as one store; 'maps merge OUTPUT' makes one file.", negatable=False)
    prune_below: float = setting(
        DEFAULT_PRUNE_BELOW, "NeurHal: tokens whose matchability after an attention layer is below this leave the later "
        "layers (LightGlue's point pruning; a pruned keypoint's map is uniform); 0 keeps every token.", low=0.0, high=0.99)
    rotation_search: bool = setting(True, "NeurHal: turn each query by the quarter turn that faces its reference most "
                                    "nearly upright (from the trunk's features) before its maps, for cameras that roll.")


@dataclass
class MatchSummary:
    done: int = 0
    skipped: int = 0  # already in the store
    failed: dict[str, str] = field(default_factory=dict)  # pair key -> reason
    retried: int = 0  # pairs that needed more than one attempt (a worker died or errored)
    seconds: float = 0.0
    bad_input: set[str] = field(default_factory=set)  # failed pairs whose input is bad: a rerun fails them again

    def failure_reasons(self) -> list[tuple[str, int]]:
        return Counter(self.failed.values()).most_common()

    def lines(self, output: Path) -> list[str]:
        """The run in a few lines: counts, each failure reason, where the failed pairs are listed."""
        retried = f", {self.retried} retried" if self.retried else ""
        out = [f"{self.done} pairs matched, {self.skipped} already in {output}, {len(self.failed)} failed{retried} "
               f"({self.seconds:.1f} s)"]
        out += [f"  failed {n}x: {reason}" for reason, n in self.failure_reasons()]
        if self.failed:
            out.append(f"failed pairs and reasons: {failures_path(output)} ({self._next_step()})")
        return out

    def _next_step(self) -> str:
        """What to do about the failed pairs: a rerun retries them all, but bad input fails again until it is fixed."""
        bad = len(self.bad_input)
        if bad == len(self.failed):
            return "bad input: fix it, then rerun"
        if bad:
            return f"rerun the command to retry them; {bad} of them have bad input to fix first"
        return "rerun the command to retry them"


def _write_failures(output: Path, summary: MatchSummary, attempts: dict[str, int]) -> None:
    """This run's failures, replacing the previous run's (its failed pairs were retried)."""
    path = failures_path(output)
    if not summary.failed:
        path.unlink(missing_ok=True)
        return
    write_text_atomic(path, "".join(json.dumps({"pair": key, "reason": reason, "attempts": attempts.get(key, 1)}) + "\n"
                                    for key, reason in summary.failed.items()))


def run_pairs(pairs: list[tuple[str, str]], done: Callable[[str, str], bool], factory: Callable,
              commit: Callable[[str, str, object], None], output: Path, executor: ExecutorOptions | None,
              progress: Callable[[int, int], None] | None) -> MatchSummary:
    """The batch loop every matcher shares: skip finished pairs, compute the others on the executor's
    workers, write each result here (the one writer), record a failed pair's reason and go on."""
    summary = MatchSummary()
    started = time.perf_counter()
    todo = []
    unique = list(dict.fromkeys(pairs))  # a pair listed twice is done once
    for q, r in unique:
        if done(q, r):
            summary.skipped += 1
        else:
            todo.append((q, r))
    finished = summary.skipped
    attempts: dict[str, int] = {}
    if progress:
        progress(finished, len(unique))
    try:
        for outcome in execute(factory, todo, executor):
            q, r = outcome.item
            key = f"{q} {r}"
            attempts[key] = outcome.attempts
            summary.retried += outcome.attempts > 1
            if outcome.store_full:
                raise StoreWriteError(None, outcome.error)
            if outcome.ok:
                try:
                    commit(q, r, outcome.value)
                    summary.done += 1
                except StoreWriteError:
                    raise  # the output cannot take more: stop, the store keeps what it has
                except DatasetError as err:
                    summary.failed[key] = str(err)
                    summary.bad_input.add(key)
            else:
                summary.failed[key] = outcome.error
                if outcome.bad_input:
                    summary.bad_input.add(key)
            if key in summary.failed:
                logger.warning("skipping pair %s: %s", key, summary.failed[key])
            finished += 1
            if progress:
                progress(finished, len(unique))
    finally:
        _write_failures(output, summary, attempts)
        summary.seconds = time.perf_counter() - started
    return summary


def match(
    references: Dataset,
    queries: Dataset,
    pairs: list[tuple[str, str]],
    output: str | Path,
    options: MatchOptions = MatchOptions(),
    executor: ExecutorOptions | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> MatchSummary:
    """The match stage: NeurHal maps (``options.method`` "neurhal") into the maps.h5 ``output``, or a local
    matcher's matches into the matches.h5 ``output`` (+ its features.h5); resumable, one writer."""
    o = options
    if o.method == "neurhal":
        return match_pairs(references, queries, pairs, output, o, executor, progress)
    if o.sharded:
        raise UsageError("--sharded is for --method neurhal")
    return match_pairs_local(references, queries, pairs, output, MatcherSpec(o.method, o.max_keypoints), o.features,
                             o.network_size, progress, executor)


def match_pairs(
    references: Dataset,
    queries: Dataset,
    pairs: list[tuple[str, str]],
    output: str | Path,
    options: MatchOptions = MatchOptions(),
    executor: ExecutorOptions | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> MatchSummary:
    """Write the NeurHal maps of every (query, reference) pair into ``output``; returns what was done.

    ``options.sharded`` (Ray executor only): each worker writes its own store in OUTPUT.shards/ instead of
    sending its maps to this process, for when one writer would hold many workers back; readers
    see the store and its shards as one, and ``merge_shards`` makes them one file. ``options.precision``: fp32,
    bf16 (autocast) or auto (bf16 where the device runs it natively; each worker asks its own hardware).
    ``options.rotation_search``: each query is turned by the quarter turn nearest upright against its reference
    (model/rotation.py) and its maps turned back, so the store's maps are in the query's own frame."""
    import torch  # here, not at the top: the CLI imports this module for its options

    from .model.weights import load_model, weights_network_size

    o = options
    weights, grid_cell, device, precision = o.weights, o.grid_cell, o.device, o.precision
    model, meta = load_model(weights, device)
    pruning = model.set_pruning(o.prune_below)
    stride = model.config.stride
    first_ref = references[pairs[0][1]] if pairs and pairs[0][1] in references else references.frames[0]
    size = tuple(o.network_size) if o.network_size else weights_network_size(meta, first_ref.image_size)
    if size[0] % stride or size[1] % stride:
        down = f"{size[0] // stride * stride}x{size[1] // stride * stride}"
        up = f"{-(-size[0] // stride) * stride}x{-(-size[1] // stride) * stride}"
        raise UsageError(f"network size {size[0]}x{size[1]} (--resize) is not a multiple of the network stride "
                           f"{stride}: use {down} or {up}")
    plane = model.plane(size)
    _check_memory(first_ref, size, grid_cell, o.keypoint_layout, stride, plane, device, executor, len(pairs))
    settings = {
        "weights_id": meta["weights_id"],
        "model_config": meta["model_config"],
        "gamma": model.config.gamma,
        "network_size": list(size),
        "plane_size": list(plane.size),
        "log_omega": float(np.log(plane.cells + 1)),
        "max_cells": o.max_cells,
        "grid_cell": grid_cell,
        "keypoint_layout": o.keypoint_layout,
        "precision": resolve_precision(precision, device),  # bf16 maps differ from fp32 ones within rounding
        "device_kind": torch.device(device).type,  # cpu and cuda kernels differ in the last bits
        "localize_defaults": meta["localize_defaults"],  # travel with the maps to localize
        "rotation_search": o.rotation_search,
        "prune_below": pruning,
    }
    worker = NeurHalPairWorker(references, queries, weights, size, grid_cell, o.keypoint_layout, o.max_cells, device,
                               settings["log_omega"], precision, o.rotation_search, pruning)
    if o.sharded:
        return _match_sharded(pairs, worker, Path(output), settings, executor, progress)
    if executor is None or executor.kind == "local":
        worker.model = model  # already loaded: no second copy in this process
    # an earlier sharded run's pairs are done too: not recomputed into the main file
    in_shards = _stored_pairs(Path(output), settings) if shard_files(output) else set()
    with MapsWriter(output, settings) as store:
        return run_pairs(pairs, lambda q, r: (q, r) in store or names_to_pair(q, r) in in_shards, worker.factory,
                         store.write_encoded, Path(output), executor, progress)


def reference_keypoints(depth: np.ndarray, grid_cell: int, layout: str, stride: int) -> np.ndarray:
    """The reference keypoints (N, 2) NeurHal gives maps for, at the network size, where depth is valid: on the
    network's own cells, every grid_cell / stride of them (a keypoint between two cells, 16 px from 8, lands between
    two query cells too, and its map splits its peak over them), and with ``layout`` checkerboard every other one."""
    check_keypoint_layout(layout)
    return grid_keypoints(depth, grid_cell, first=stride // 2, checkerboard=layout == "checkerboard")


def check_keypoint_layout(layout: str) -> None:
    if layout not in KEYPOINT_LAYOUTS:
        raise UsageError(f"keypoint layout must be one of {', '.join(KEYPOINT_LAYOUTS)}, got {layout!r}")


def _check_memory(ref: Frame, size: Size, grid_cell: int, layout: str, stride: int, plane, device: str,
                  executor: ExecutorOptions | None, pairs: int) -> None:
    """Refuse, before any work, a network size whose maps cannot fit: counted on the first pair's reference
    (its keypoints where depth is valid), one pair per worker on this machine."""
    from .resources import check_pair_memory

    try:
        keypoints = len(reference_keypoints(ref.load_depth(size), grid_cell, layout, stride))
    except DatasetError:
        return  # a bad reference is that pair's failure, reported when it runs
    workers = local_worker_count(executor or ExecutorOptions(), pairs)
    if not workers:
        return  # the pairs run on a cluster, whose memory is not this machine's
    width, height = plane.feature_size
    check_pair_memory(keypoints, width * height, workers, device, f"{size[0]}x{size[1]} (--resize)")


def _stored_pairs(output: Path, settings: dict) -> set[str]:
    """The pair keys OUTPUT and its shards already hold; refused, before any work, where they were made with other
    settings."""
    if not (output.is_file() or shard_files(output)):
        return set()
    with MapsReader(output) as reader:
        check_same_settings(output, reader.attrs, settings)
        return set(reader.index)


def _match_sharded(pairs, worker: "NeurHalPairWorker", output: Path, settings: dict, executor: ExecutorOptions | None,
                   progress) -> MatchSummary:
    if executor is None or executor.kind != "ray":
        raise DatasetError(output, "a sharded store is written by Ray workers: use --executor ray")
    done = _stored_pairs(output, settings)
    shards_dir(output).mkdir(parents=True, exist_ok=True)
    shard_worker = ShardWriterWorker(worker, shards_dir(output), settings)
    return run_pairs(pairs, lambda q, r: names_to_pair(q, r) in done, shard_worker.factory, lambda q, r, _: None,
                     output, executor, progress)


class ShardWriterWorker:
    """A pair worker that commits into its own shard store (one per worker process, named by host and
    process, so a restarted worker starts a new shard and never shares a file)."""

    def __init__(self, pair_worker: "NeurHalPairWorker", folder: Path, settings: dict):
        self.pair_worker, self.folder, self.settings = pair_worker, folder, settings
        self.writer = None

    def factory(self) -> "ShardWriterWorker":
        return self

    def __getstate__(self) -> dict:
        return {**self.__dict__, "writer": None}

    def __call__(self, pair: tuple[str, str]) -> None:
        if self.writer is None:
            name = f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}.h5"
            self.writer = MapsWriter(self.folder / name, self.settings)  # committed pair by pair, like any store
        self.writer.write_encoded(*pair, self.pair_worker(pair))

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


class NeurHalPairWorker:
    """Computes one pair's maps, sparsified for the store (so a remote worker sends ~1 MB, not the
    dense maps). Picklable before its model is loaded; each worker loads the weights once."""

    def __init__(self, references: Dataset, queries: Dataset, weights, size: Size, grid_cell: int, keypoint_layout: str,
                 max_cells: int, device: str, log_omega: float, precision: str = "auto",
                 rotation_search: bool = MatchOptions.rotation_search, prune_below: float = 0.0):
        self.references, self.queries, self.weights = references, queries, weights
        self.rotation_search, self.prune_below = rotation_search, prune_below
        self.size, self.grid_cell, self.keypoint_layout = size, grid_cell, keypoint_layout
        self.max_cells, self.device, self.log_omega = max_cells, device, log_omega
        resolve_precision(precision, device)  # a bad value fails here, before any work
        check_keypoint_layout(keypoint_layout)
        self.precision = precision  # resolved where the model is loaded: a Ray worker asks its own hardware
        self.model = None
        self.trunk_cache = TrunkCache()  # each image's trunk features across its pairs

    def factory(self) -> "NeurHalPairWorker":
        return self

    def __getstate__(self) -> dict:
        return {**self.__dict__, "model": None, "trunk_cache": TrunkCache()}  # workers load their own copy

    def __call__(self, pair: tuple[str, str]) -> EncodedPair:
        import torch

        from .model.precision import autocast
        from .model.weights import load_model

        if self.model is None:
            self.model, _ = load_model(self.weights, self.device)
            self.model.set_pruning(self.prune_below)
        q, r = pair
        check_pair_names(self.references, self.queries, q, r)
        ref, query, size = self.references[r], self.queries[q], self.size
        if not ref.has_depth or not ref.has_pose:
            raise DatasetError(ref.color_path, "reference has no depth or no pose")
        plane = self.model.plane(size)
        depth = ref.load_depth(size)
        points = reference_keypoints(depth, self.grid_cell, self.keypoint_layout, self.model.config.stride)
        if len(points) == 0:
            raise DatasetError(ref.depth_path, "reference has no valid depth at any keypoint")
        src, tgt = image_tensor(ref, size, self.device), image_tensor(query, size, self.device)
        kps = torch.from_numpy(points.astype(np.float32))[None].to(self.device)
        precision = resolve_precision(self.precision, self.device)
        with torch.no_grad(), autocast(precision, self.device):
            turns, trunk = 0, None
            if self.rotation_search:
                turns, features = self._upright_turns(ref, query, src, tgt, depth)
                if features is not None:  # the search ran at this size: the head reuses its trunk features
                    trunk = (features.source, features.turned[turns])
            turned = torch.rot90(tgt, turns, dims=(-2, -1)).contiguous()
            if trunk is None:
                cache, trunk_of = self.trunk_cache, self.model.trunk_features
                trunk = (cache.get((("reference", r), size, 0, precision), lambda: trunk_of(src)),
                         cache.get((("query", q), size, turns, precision), lambda: trunk_of(turned)))
            index, log_p = self.model.top_cells(src, turned, kps, self.max_cells, keypoint_chunk=512, trunk=trunk)
        if turns:
            logger.debug("%s: query turned %d quarter turn(s) against %s", q, turns, r)
            index = turned_back_cells(index, self.model.plane(turned.shape[-1:-3:-1]).size, turns)
        # keypoints back to reference pixels; K_C from query pixels through the network resize
        to_ref = np.linalg.inv(pixel_to_network(ref.image_size, size))
        keypoints = points @ to_ref[:2, :2].T + to_ref[:2, 2]
        d = depth[points[:, 1].astype(int), points[:, 0].astype(int)]
        K_C = plane.K_C @ pixel_to_network(query.image_size, size)
        # a row of max_cells cells was cut from the image's (on an image of exactly max_cells cells nothing was,
        # and a map flat over all of them is dropped too: it loses only that the keypoint is in the image)
        return encode_top_cells(keypoints, d, K_C, index[0].cpu().numpy(), (-log_p[0]).cpu().numpy(), self.log_omega,
                                cut=index.shape[-1] == self.max_cells)

    def _upright_turns(self, ref: Frame, query: Frame, src, tgt, depth: np.ndarray) -> tuple[int, TurnFeatures | None]:
        """The quarter turns that bring the query upright against ``ref`` (model/rotation.py), searched at most
        SEARCH_HEIGHT high, and the trunk features of the search when it ran at the network size."""
        from .model.rotation import SEARCH_HEIGHT, quarter_turn_scores, turn_features, upright_quarter_turns

        size = self.size
        if size[1] > SEARCH_HEIGHT:
            size = default_network_size(ref.image_size, None, self.model.config.stride, SEARCH_HEIGHT)
            src, tgt = image_tensor(ref, size, self.device), image_tensor(query, size, self.device)
            depth = ref.load_depth(size)
        features = turn_features(self.model, src, tgt, self.trunk_cache, (("reference", ref.name), ("query", query.name)))
        scores = quarter_turn_scores(self.model, src, tgt, depth, ref.intrinsics(size), query.intrinsics(size), features)
        return upright_quarter_turns(scores), features if size == self.size else None


def image_tensor(frame: Frame, size: Size, device: str):
    """A frame's colour at ``size`` as the network takes it: (1, 3, H, W) float in [0, 1] on ``device``."""
    import torch

    return torch.from_numpy(frame.load_color(size)).permute(2, 0, 1)[None].float().div(255).to(device)


def turned_back_cells(index, turned_plane_size: Size, turns: int):
    """Flat cell indices into the plane of the query turned ``turns`` quarter turns (torch.rot90), of that
    plane's (width, height), -> the same cells' indices in the query's own plane: the grid and its padding
    are symmetric, so a quarter turn maps cells onto cells exactly."""
    import torch

    w, h = turned_plane_size
    own = torch.rot90(torch.arange(w * h, device=index.device).view(h, w), -turns).flatten()  # own cell -> turned
    back = torch.empty_like(own)
    back[own] = torch.arange(len(own), device=index.device)
    return back[index]


def match_pairs_local(
    references: Dataset,
    queries: Dataset,
    pairs: list[tuple[str, str]],
    output: str | Path,
    matcher,  # a MatcherSpec (built in each worker), or a ready matcher (local executor only)
    features: str | Path | None = None,
    resize: Size | None = None,
    progress: Callable[[int, int], None] | None = None,
    executor: ExecutorOptions | None = None,
) -> MatchSummary:
    """Local-feature matches of every pair into hloc-layout matches.h5 (+ features.h5); resumable."""
    from .stores.matches import FeatureMatchWriter

    if isinstance(matcher, MatcherSpec):
        matcher.check_installed()  # once, before the batch, not inside every pair
    features = Path(features) if features else features_path_for(output)
    settings = {"resize": "x".join(map(str, resize)) if resize else "native"}
    if isinstance(matcher, MatcherSpec):
        settings.update(matcher=matcher.name, max_keypoints=matcher.max_keypoints)
    writer = FeatureMatchWriter(features, output, settings=settings)
    worker = LocalMatchWorker(references, queries, matcher, resize)

    def commit(q: str, r: str, result: "PairMatches") -> None:
        for name, feats in ((q, result.query), (r, result.reference)):
            if feats is not None and not writer.has_features(name):
                writer.write_features(name, *feats)
        writer.write_matches(q, r, result.matches0, result.scores0)

    complete = False
    try:
        summary = run_pairs(pairs, writer.has_pair, worker.factory, commit, Path(output), executor, progress)
        complete = True
    finally:
        writer.close(complete=complete)
    return summary
