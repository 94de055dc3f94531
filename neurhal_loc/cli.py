"""The ``neurhal-loc`` command line: one thin click command per stage; the work lives in the modules."""

from __future__ import annotations

import logging
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

import click
import numpy as np
from rich.console import Console
from rich.logging import RichHandler
from rich.table import Table

from . import __version__
from .errors import DatasetError
from .localize import (DEFAULT_AUTO_MIN_INLIERS, DEFAULT_MAP_WEIGHT, DEFAULT_MIN_MATCH_SUPPORT, ESTIMATORS, FALLBACKS)
from .matchers import LOCAL_MATCHERS
from .pose.match_terms import DEFAULT_MATCH_SIGMA_PX
from .model.precision import PRECISIONS, resolve_precision
from .pose_check import PoseCheckOptions

console = Console()
logger = logging.getLogger("neurhal_loc")


def _setup_logging(verbose: int) -> None:
    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    logging.basicConfig(
        level=level,
        format="%(message)s",
        handlers=[RichHandler(console=Console(stderr=True), show_path=verbose > 1, markup=False)],
        force=True,
    )


def _parse_intrinsics(value: str | None) -> tuple[float, ...] | None:
    if value is None:
        return None
    try:
        numbers = tuple(float(v) for v in value.replace(",", " ").split())
    except ValueError:
        raise click.BadParameter(f"expected fx,fy,cx,cy, got {value!r}") from None
    if len(numbers) != 4:
        raise click.BadParameter(f"expected 4 numbers fx,fy,cx,cy, got {len(numbers)}")
    return numbers


def _parse_size(value: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"expected WIDTHxHEIGHT, got {value!r}") from None
    if w <= 0 or h <= 0:
        raise click.BadParameter(f"size must be positive, got {value!r}")
    return w, h


def _check_device(value: str) -> str:
    """A torch device this machine has, or a usage error naming the ones it has."""
    import torch

    try:
        device = torch.device(value)
    except RuntimeError:
        raise click.BadParameter(f"{value!r} is not a device (cpu, cuda or cuda:N)") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise click.BadParameter(f"{value!r}: this machine has no CUDA device; use cpu")
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        raise click.BadParameter(f"{value!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    if device.type not in ("cpu", "cuda"):
        raise click.BadParameter(f"{value!r}: only cpu and cuda devices are supported")
    return value


def _writable_place(path: Path, inside: Path) -> None:
    """A usage error unless the nearest existing folder at or above ``inside`` lets this process write ``path``."""
    existing = next((p for p in (inside, *inside.parents) if p.exists()), Path("."))
    if not os.access(existing, os.W_OK | os.X_OK):
        raise click.BadParameter(f"{existing} is not writable, so {path} cannot be written there")


def _output_file(ctx, param, value: Path | None) -> Path | None:
    """An output file path that can be written: not a folder, in a folder this process may write."""
    if value is not None:
        if value.is_dir():
            raise click.BadParameter(f"{value} is a folder; --output names the file to write")
        _writable_place(value, value.parent)
    return value


def _output_folder(ctx, param, value: Path) -> Path:
    """An output folder that can be made and written: not a file, under a folder this process may write."""
    if value.exists() and not value.is_dir():
        raise click.BadParameter(f"{value} is a file; this option names a folder to write into")
    _writable_place(value, value)
    return value


class NeurhalGroup(click.Group):
    """Turns a DatasetError into one clear line and exit code 2, never a traceback."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except DatasetError as err:
            console.print(f"[bold red]error:[/] {err}", highlight=False)
            sys.exit(2)


LAYOUT_CHOICE = click.Choice(["7scenes", "scannet", "tum", "dvmvs", "manifest"])


@click.group(cls=NeurhalGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="neurhal-loc")
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
@click.option("--layout", type=LAYOUT_CHOICE, default=None,
              help="Layout of the RGB-D datasets the command reads (default: detected).")
@click.option("--intrinsics", default=None, metavar="FX,FY,CX,CY",
              help="Intrinsics overriding the RGB-D datasets' own (7-Scenes ships none: 585,585,320,240).")
@click.pass_context
def main(ctx: click.Context, verbose: int, layout: str | None, intrinsics: str | None) -> None:
    """neurhal-loc: relocalize low-overlap queries against RGB-D references.

    --layout and --intrinsics go before the command (neurhal-loc --intrinsics 585,585,320,240 match ...)
    and apply to every RGB-D dataset it reads."""
    _setup_logging(verbose)
    ctx.obj = {"layout": layout, "intrinsics": _parse_intrinsics(intrinsics)}


def _dataset_options() -> tuple[str | None, tuple[float, ...] | None]:
    """(layout, intrinsics) given before the command."""
    given = click.get_current_context().find_root().obj or {}
    return given.get("layout"), given.get("intrinsics")


def _load_dataset(root: Path):
    """An RGB-D dataset, read with the --layout and --intrinsics given before the command."""
    from .data import load_dataset

    return load_dataset(root, *_dataset_options())


# ---------------------------------------------------------------------------------------------
# dataset


@main.group()
def dataset() -> None:
    """Inspect RGB-D datasets and make synthetic ones."""


@dataset.command("info")
@click.argument("root", type=click.Path(path_type=Path))
@click.option("--layout", type=LAYOUT_CHOICE, default=None, help="Layout to read (default: detected).")
@click.option("--intrinsics", default=None, help="fx,fy,cx,cy overriding the layout's intrinsics.")
@click.option("--max-frames", type=int, default=None, help="Decode only this many frames, evenly spread.")
@click.option("--overlap", "overlap_size", default=None, metavar="WxH",
              help="Also histogram the visual overlap of all pairs, computed at this depth resolution (e.g. 160x120).")
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
def dataset_info(root: Path, layout, intrinsics, max_frames, overlap_size, as_json) -> None:
    """Print what the dataset in ROOT holds and warn about its problems."""
    import json

    from .data import load_dataset
    from .data.inspect import inspect_dataset

    given_layout, given_intrinsics = _dataset_options()  # as before the command, unless given here
    ds = load_dataset(root, layout or given_layout, _parse_intrinsics(intrinsics) or given_intrinsics)
    report = inspect_dataset(ds, max_frames)
    histogram = _overlap_histogram(ds, _parse_size(overlap_size)) if overlap_size else None
    if as_json:
        doc = asdict(report)
        if histogram is not None:
            doc["overlap_histogram"] = histogram
        click.echo(json.dumps(doc, indent=1))
        return
    _print_report(report, histogram)


def _overlap_histogram(ds, size: tuple[int, int]) -> list[dict]:
    from .covisibility import covisibility_ratios, load_for_covisibility, overlap_cell, overlap_matrix

    frames = [f for f in ds if f.has_depth and f.has_pose]
    if len(frames) < 2:
        return []
    overlap = overlap_matrix(covisibility_ratios(*load_for_covisibility(frames, size), cell=overlap_cell(size[0])))
    values = overlap[np.triu_indices(len(frames), 1)]
    edges = [0.0, 0.02, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 1.0001]
    counts, _ = np.histogram(values, edges)
    return [{"from": lo, "to": min(hi, 1.0), "pairs": int(n)} for lo, hi, n in zip(edges[:-1], edges[1:], counts)]


def _print_report(report, histogram) -> None:
    table = Table(title=f"{report.root}", show_header=False, title_justify="left")
    table.add_column(style="bold")
    table.add_column()
    fmt = lambda v, unit="": "-" if v is None else f"{v:.3g}{unit}"  # noqa: E731
    table.add_row("layout", report.layout)
    table.add_row("frames", f"{report.frames} ({report.with_depth} with depth, {report.with_pose} with pose)")
    table.add_row("image size", ", ".join(f"{s} ({n})" for s, n in report.image_sizes.items()))
    table.add_row("depth size", ", ".join(f"{s} ({n})" for s, n in report.depth_sizes.items()) or "-")
    if report.focal_px:
        table.add_row("focal (px)", f"fx {report.focal_px[0]:.1f}, fy {report.focal_px[1]:.1f}")
    table.add_row("depth range", f"{fmt(report.depth_min_m, ' m')} .. {fmt(report.depth_max_m, ' m')} "
                                 f"(median {fmt(report.depth_median_m, ' m')})")
    table.add_row("invalid depth", "-" if report.invalid_depth_share is None else f"{report.invalid_depth_share:.1%}")
    if report.pose_span_m:
        span = " x ".join(f"{v:.2f}" for v in report.pose_span_m)
        table.add_row("pose span", f"{span} m (camera centres), path {report.path_length_m:.2f} m")
    table.add_row("decoded", f"{report.frames_checked} of {report.frames} frames")
    console.print(table)
    if histogram:
        h = Table(title="visual overlap of all pairs", title_justify="left")
        h.add_column("overlap")
        h.add_column("pairs", justify="right")
        for row in histogram:
            h.add_row(f"{row['from']:.2f}-{row['to']:.2f}", str(row["pairs"]))
        console.print(h)
    for w in report.warnings:
        console.print(f"[yellow]warning:[/] {w}", highlight=False)
    if report.problems:
        console.print("[bold]problems[/] (count, problem, example files):")
        for problem, n, examples in report.problems:
            console.print(f"  {n:>5}  {problem}", highlight=False, soft_wrap=True)
            for example in examples:
                console.print(f"         {example}", highlight=False, soft_wrap=True)


@dataset.command("synth")
@click.argument("out_dir", type=click.Path(path_type=Path))
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--frames", type=int, default=50, show_default=True)
@click.option("--size", "size", default="320x240", show_default=True, metavar="WxH")
def dataset_synth(out_dir: Path, seed: int, frames: int, size: str) -> None:
    """Render a synthetic RGB-D room (7-Scenes layout) into OUT_DIR."""
    import time

    from .data.synthetic import SceneConfig, SyntheticScene

    width, height = _parse_size(size)
    if frames < 2:
        raise click.BadParameter("a scene needs at least 2 frames", param_hint="--frames")
    start = time.perf_counter()
    scene = SyntheticScene.generate(seed, SceneConfig(frames=frames, width=width, height=height))
    with console.status(f"rendering {frames} frames at {width}x{height}"):
        scene.write(out_dir)
    console.print(
        f"wrote {frames} frames ({len(scene.boxes)} occluders, room "
        f"{' x '.join(f'{v:.1f}' for v in scene.room)} m) to {out_dir} in {time.perf_counter() - start:.1f} s"
    )


@dataset.command("check-poses")
@click.argument("root", type=click.Path(path_type=Path))
@click.option("--pairs", "pairs_path", required=True, type=click.Path(path_type=Path), help="Pairs to check (\"query reference\" per line).")
@click.option("--queries", "queries_root", type=click.Path(path_type=Path), default=None, help="A separate query dataset (with poses).")
@click.option("--output", required=True, type=click.Path(path_type=Path), callback=_output_file,
              help="Report: one line per pair (query reference matches agreeing share verdict); pairs overlap --exclude reads it.")
@click.option("--matcher", type=click.Choice(LOCAL_MATCHERS), default=PoseCheckOptions.matcher, show_default=True)
@click.option("--max-keypoints", type=int, default=PoseCheckOptions.max_keypoints, show_default=True)
@click.option("--tolerance", type=click.FloatRange(min=0, min_open=True), default=PoseCheckOptions.tolerance_px, show_default=True,
              help="Pixels (at the images' resolution) within which a match agrees with the depth+pose warp.")
@click.option("--min-matches", type=click.IntRange(min=1), default=PoseCheckOptions.min_matches, show_default=True,
              help="Fewer matches with depth: the pair is untestable.")
@click.option("--min-share", type=click.FloatRange(0, 1), default=PoseCheckOptions.min_agreeing_share, show_default=True,
              help="Below this share of agreeing matches the pair is inconsistent.")
def dataset_check_poses(root, pairs_path, queries_root, output, matcher, max_keypoints, tolerance, min_matches, min_share) -> None:
    """Check ROOT's ground truth: for each pair, the share of a local matcher's matches that agree with the
    depth+pose warp; pairs where too few agree are flagged inconsistent (drifting tracking, wrong depth)."""
    from collections import Counter

    from .pairs import read_pairs
    from .pose_check import INCONSISTENT, PoseChecker, write_checks

    references = _load_dataset(root)
    queries = _load_dataset(queries_root) if queries_root else references
    pair_list = read_pairs(pairs_path)
    options = PoseCheckOptions(matcher, max_keypoints, tolerance, min_matches, min_share)
    checker = PoseChecker(queries, references, options)

    def report(result, pair, error):
        if error:
            console.print(f"[yellow]skipped[/] {pair[0]} {pair[1]}: {error}", highlight=False)

    with console.status(f"checking {len(pair_list)} pairs with {matcher}"):
        checks = checker.check_all(pair_list, report)
    write_checks(output, checks)
    counts = Counter(c.verdict for c in checks)
    console.print(f"{len(checks)} pairs checked ({', '.join(f'{n} {v}' for v, n in sorted(counts.items()))}); "
                  f"report in {output}", highlight=False)
    if counts[INCONSISTENT]:
        console.print(f"exclude the inconsistent ones with: pairs overlap ... --exclude {output}", highlight=False)


# ---------------------------------------------------------------------------------------------
# pairs


@main.group()
def pairs() -> None:
    """Write a pairs file ("query reference" per line) for match and localize."""


def _selection_options(f):
    options = [
        click.option("--dataset", "dataset_root", required=True, type=click.Path(path_type=Path),
                     help="RGB-D dataset holding the references (and the queries unless --queries is given)."),
        click.option("--queries", "queries_root", type=click.Path(path_type=Path), default=None,
                     help="A separate query dataset (any layout)."),
        click.option("--query-prefix", multiple=True, help="Keep queries whose name starts with this (repeatable)."),
        click.option("--reference-prefix", multiple=True, help="Keep references whose name starts with this (repeatable)."),
        click.option("--query-list", type=click.Path(path_type=Path), default=None, help="File of query names, one per line."),
        click.option("--reference-list", type=click.Path(path_type=Path), default=None, help="File of reference names."),
        click.option("--frame-step", type=click.IntRange(min=1), default=1, show_default=True,
                     help="Keep every n-th selected query and reference (video frames next to each other overlap almost fully)."),
        click.option("--output", required=True, type=click.Path(path_type=Path), callback=_output_file, help="Pairs file to write."),
    ]
    for option in reversed(options):
        f = option(f)
    return f


def _read_name_list(path: Path | None) -> list[str] | None:
    if path is None:
        return None
    if not path.is_file():
        raise DatasetError(path, "missing name list")
    return [line.split()[0] for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")]


def _select_frames(dataset_root, queries_root, query_prefix, reference_prefix, query_list, reference_list, frame_step):
    from .pairs import select_names

    refs = _load_dataset(dataset_root)
    qds = _load_dataset(queries_root) if queries_root else refs
    qnames = select_names(qds.names, query_prefix, _read_name_list(query_list))
    rnames = select_names(refs.names, reference_prefix, _read_name_list(reference_list))
    if not qnames:
        raise DatasetError(queries_root or dataset_root, "no query left after the prefix/list selection")
    if not rnames:
        raise DatasetError(dataset_root, "no reference left after the prefix/list selection")
    return [qds[n] for n in qnames[::frame_step]], [refs[n] for n in rnames[::frame_step]]


@pairs.command("exhaustive")
@_selection_options
def pairs_exhaustive(output, **selection) -> None:
    """Every selected query with every selected reference (no self-pairs)."""
    from .pairs import exhaustive_pairs, write_pairs

    queries, refs = _select_frames(**selection)
    result = exhaustive_pairs([q.name for q in queries], [r.name for r in refs])
    write_pairs(output, result)
    console.print(f"wrote {len(result)} pairs ({len(queries)} queries x {len(refs)} references) to {output}")


@pairs.command("poses")
@_selection_options
@click.option("--top-k", type=click.IntRange(min=1), default=10, show_default=True)
@click.option("--max-angle", type=float, default=60.0, show_default=True, help="Optical-axis angle limit (degrees).")
def pairs_poses(output, top_k, max_angle, **selection) -> None:
    """For queries with a pose prior: the nearest references by camera centre within an axis-angle limit."""
    from .pairs import pose_pairs, write_pairs

    queries, refs = _select_frames(**selection)
    result = pose_pairs(queries, refs, top_k, max_angle)
    write_pairs(output, result)
    console.print(f"wrote {len(result)} pairs for {len(queries)} queries to {output}")


@pairs.command("retrieval")
@_selection_options
@click.option("--top-k", type=click.IntRange(min=1), default=5, show_default=True)
@click.option("--clusters", type=click.IntRange(min=1), default=64, show_default=True, help="VLAD codebook size (fitted on the references).")
@click.option("--cache", type=click.Path(path_type=Path), default=None, help="HDF5 cache of codebook and global descriptors.")
@click.option("--seed", type=int, default=0, show_default=True)
def pairs_retrieval(output, top_k, clusters, cache, seed, **selection) -> None:
    """Top-k references per query by VLAD over RootSIFT (no downloaded weights)."""
    from .pairs import write_pairs
    from .retrieval import retrieval_pairs

    queries, refs = _select_frames(**selection)
    with console.status(f"describing {len(refs)} references and {len(queries)} queries"):
        result = retrieval_pairs(queries, refs, top_k, clusters, cache, seed)
    write_pairs(output, result)
    console.print(f"wrote {len(result)} pairs ({top_k} per query) to {output}")


OVERLAP_WARN_PAIRS = 1_000_000


@pairs.command("overlap")
@_selection_options
@click.option("--total", type=click.IntRange(min=1), default=2500, show_default=True, help="Pairs to sample (each query used once).")
@click.option("--bins", default=",".join(str(b) for b in (0.02, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)), show_default=True,
              help="Overlap bin edges.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--exclude", type=click.Path(path_type=Path), default=None,
              help="Pairs never to sample: a dataset check-poses report (its inconsistent pairs) or a pairs file.")
@click.option("--max-frame-gap", type=click.IntRange(min=1), default=None,
              help="Only pairs at most this many frames apart in the dataset's order (a sequence whose tracking drifts on revisits).")
def pairs_overlap(output, total, bins, seed, exclude, max_frame_gap, **selection) -> None:
    """An evaluation set sampled near-uniformly over ground-truth overlap bins; overlaps go to OUTPUT.overlap."""
    import numpy as np

    from .naming import overlap_path
    from .pairs import overlap_bin_pairs, write_pairs

    edges = [float(b) for b in bins.split(",")]
    if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:])):
        raise click.BadParameter("bin edges must be increasing, at least two", param_hint="--bins")
    queries, refs = _select_frames(**selection)
    excluded = set()
    if exclude is not None:
        from .pose_check import read_flagged

        excluded = read_flagged(exclude)
        console.print(f"excluding the {len(excluded)} pairs flagged in {exclude}", highlight=False)
    if max_frame_gap is not None:
        if selection["queries_root"] is not None:
            raise click.UsageError("--max-frame-gap needs queries and references from one sequence (no --queries)")
        position = {n: i for i, n in enumerate(_load_dataset(selection["dataset_root"]).names)}
        excluded |= {(q.name, r.name) for q in queries for r in refs if abs(position[q.name] - position[r.name]) > max_frame_gap}
    if len(queries) * len(refs) > OVERLAP_WARN_PAIRS:
        from .pairs import overlap_frame_step

        extra = overlap_frame_step(max(len(queries), len(refs)))
        fewer = -(-len(queries) // extra) * -(-len(refs) // extra)
        console.print(f"[yellow]warning:[/] scoring {len(queries)} x {len(refs)} pairs takes a while (about 2,000 pairs/s "
                      f"on 2 cores); --frame-step {extra * selection['frame_step']} would score {fewer}", highlight=False)
    with console.status(f"scoring the overlap of {len(queries)} x {len(refs)} pairs"):
        result, overlaps = overlap_bin_pairs(queries, refs, total, edges, seed, exclude=excluded)
    write_pairs(output, result, overlaps)
    counts, _ = np.histogram(overlaps, edges)
    console.print(f"wrote {len(result)} pairs to {output} (their overlaps to {overlap_path(output)})", highlight=False)
    table = Table()
    table.add_column("overlap")
    table.add_column("pairs", justify="right")
    for lo, hi, n in zip(edges[:-1], edges[1:], counts):
        table.add_row(f"{lo:.2f}-{hi:.2f}", str(int(n)))
    console.print(table)
    if len(result) < total:
        console.print(f"[yellow]warning:[/] only {len(result)} of {total} pairs: the dataset has too few queries "
                      "with pairs in these bins (each query is used once)", highlight=False)


# ---------------------------------------------------------------------------------------------
# match


def _executor_options(f):
    """--executor/--workers/--address/--max-attempts, shared by match and localize."""
    options = [
        click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True,
                     help="local: this process; ray: Ray workers (pip install 'neurhal-loc[distributed]')."),
        click.option("--workers", type=int, default=2, show_default=True,
                     help="Ray workers (each loads the model once); a local Ray runtime gets this many CPUs."),
        click.option("--address", default=None, help="Ray: an existing cluster ('auto' or HOST:PORT) instead of a local one."),
        click.option("--max-attempts", type=int, default=3, show_default=True,
                     help="Attempts per item when a worker dies or errors unexpectedly (bad input is not retried)."),
    ]
    for option in reversed(options):
        f = option(f)
    return f


def _executor(executor: str, workers: int, address: str | None, max_attempts: int):
    from .execution import ExecutorOptions

    if address and executor != "ray":
        raise click.UsageError("--address needs --executor ray")
    try:
        return ExecutorOptions(executor, workers, address, max_attempts)
    except ValueError as err:
        raise click.UsageError(str(err)) from None


@main.command("match")
@click.option("--dataset", "dataset_root", type=click.Path(path_type=Path), default=None,
              help="RGB-D dataset holding references and queries.")
@click.option("--references", "references_root", type=click.Path(path_type=Path), default=None, help="RGB-D reference dataset.")
@click.option("--queries", "queries_root", type=click.Path(path_type=Path), default=None,
              help="Query images: a dataset, or a folder of images with --query-intrinsics.")
@click.option("--query-intrinsics", type=click.Path(path_type=Path), default=None,
              help="hloc-style list 'name MODEL w h params...' for --queries.")
@click.option("--pairs", "pairs_path", required=True, type=click.Path(path_type=Path))
@click.option("--output", required=True, type=click.Path(path_type=Path), callback=_output_file, help="maps.h5 store (resumed if it exists).")
@click.option("--weights", type=click.Path(path_type=Path), default=None, help="Checkpoint (default: the shipped weights).")
@click.option("--resize", default=None, metavar="WxH", help="Network input size (default: training height at the images' aspect).")
@click.option("--grid-cell", type=click.IntRange(min=1), default=8, show_default=True,
              help="Keypoint grid cell at the network size (pixels).")
@click.option("--max-cells", type=click.IntRange(min=1), default=256, show_default=True, help="Map cells kept per keypoint.")
@click.option("--device", default="cpu", show_default=True, callback=lambda ctx, param, value: _check_device(value),
              help="cpu, cuda or cuda:N.")
@click.option("--precision", type=click.Choice(PRECISIONS), default="auto", show_default=True,
              help="NeurHal: auto is bfloat16 autocast where the device runs it natively (CPUs with AMX or AVX512-BF16, "
                   "recent GPUs; 1.4x faster on an AMX CPU), else float32.")
@click.option("--method", type=click.Choice(["neurhal", *LOCAL_MATCHERS]), default="neurhal", show_default=True,
              help="neurhal: maps.h5; a local matcher: hloc-layout matches.h5 (+ features.h5).")
@click.option("--features", type=click.Path(path_type=Path), default=None,
              help="Local matchers: features.h5 (default: OUTPUT-features.h5 beside it).")
@click.option("--max-keypoints", type=click.IntRange(min=1), default=2048, show_default=True,
              help="Local matchers: keypoint budget.")
@_executor_options
@click.option("--sharded", is_flag=True,
              help="NeurHal with --executor ray: each worker writes its own shard (OUTPUT.shards/), read with OUTPUT "
                   "as one store; 'maps merge OUTPUT' makes one file.")
def match_command(dataset_root, references_root, queries_root, query_intrinsics, pairs_path, output, weights, resize,
                  grid_cell, max_cells, device, precision, method, features, max_keypoints, executor, workers, address,
                  max_attempts, sharded) -> None:
    """NeurHal correspondence maps (maps.h5), or local-feature matches (matches.h5), for every pair."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from .match import match_pairs
    from .pairs import read_pairs

    run_on = _executor(executor, workers, address, max_attempts)
    references, queries = _reference_and_query_sets(dataset_root, references_root, queries_root, query_intrinsics)
    pairs = read_pairs(pairs_path)
    columns = [TextColumn("[bold]match"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[rate]}"),
               TimeElapsedColumn(), TimeRemainingColumn()]
    with Progress(*columns, console=console) as bar:
        task = bar.add_task("match", total=len(pairs), rate="")
        started = time.perf_counter()

        def progress(done: int, total: int) -> None:
            bar.update(task, completed=done, rate=f"{done / max(time.perf_counter() - started, 1e-9):.2f} pairs/s")

        size = _parse_size(resize) if resize else None
        if method == "neurhal":
            console.print(f"NeurHal on {device} in {resolve_precision(precision, device)} (--precision {precision})",
                          highlight=False)
            summary = match_pairs(references, queries, pairs, output, weights, size, grid_cell, max_cells, device, progress,
                                  run_on, sharded, precision)
        else:
            if sharded:
                raise click.UsageError("--sharded is for --method neurhal")
            from .match import match_pairs_local
            from .matchers import MatcherSpec

            summary = match_pairs_local(references, queries, pairs, output, MatcherSpec(method, max_keypoints), features,
                                        size, progress, run_on)
    retried = f", {summary.retried} retried" if summary.retried else ""
    console.print(f"{summary.done} pairs matched, {summary.skipped} already in {output}, {len(summary.failed)} failed"
                  f"{retried} ({summary.seconds:.1f} s)", highlight=False)
    for reason, n in summary.failure_reasons():
        console.print(f"  [yellow]failed[/] {n}x: {reason}", highlight=False)
    if summary.failed:
        from .naming import failures_path

        console.print(f"failed pairs and reasons: {failures_path(output)} (rerun the command to retry them)", highlight=False)


def _reference_and_query_sets(dataset_root, references_root, queries_root, query_intrinsics):
    from .data import load_queries

    if dataset_root is not None:
        if references_root or queries_root:
            raise click.UsageError("use either --dataset or --references/--queries")
        ds = _load_dataset(dataset_root)
        return ds, ds
    if references_root is None or queries_root is None:
        raise click.UsageError("give --dataset, or both --references and --queries")
    references = _load_dataset(references_root)
    queries = load_queries(queries_root, query_intrinsics) if query_intrinsics else _load_dataset(queries_root)
    return references, queries


# ---------------------------------------------------------------------------------------------
# import


@main.group("import")
def import_group() -> None:
    """Turn other tools' matches into matches.h5 (hloc layout) for our pairs."""


def _import_options(f):
    options = [
        click.option("--dataset", "dataset_root", type=click.Path(path_type=Path), default=None),
        click.option("--references", "references_root", type=click.Path(path_type=Path), default=None),
        click.option("--queries", "queries_root", type=click.Path(path_type=Path), default=None),
        click.option("--query-intrinsics", type=click.Path(path_type=Path), default=None),
        click.option("--pairs", "pairs_path", required=True, type=click.Path(path_type=Path)),
        click.option("--output", required=True, type=click.Path(path_type=Path), callback=_output_file, help="matches.h5 to write."),
        click.option("--features", type=click.Path(path_type=Path), default=None, help="features.h5 (default: OUTPUT-features.h5)."),
    ]
    for option in reversed(options):
        f = option(f)
    return f


def _run_import(fn, source_args, dataset_root, references_root, queries_root, query_intrinsics, pairs_path, output, features, **kw):
    from .naming import features_path_for
    from .pairs import read_pairs

    references, queries = _reference_and_query_sets(dataset_root, references_root, queries_root, query_intrinsics)
    report = fn(*source_args, read_pairs(pairs_path), references, queries, output, features or features_path_for(output), **kw)
    for i, line in enumerate(report.lines()):
        console.print(("" if i == 0 else "[yellow]warning:[/] ") + line, highlight=False, soft_wrap=True)


@import_group.command("superglue")
@click.argument("npz_dir", type=click.Path(path_type=Path))
@_import_options
@click.option("--resize", default="640x480", show_default=True, metavar="WxH",
              help="The size match_pairs.py resized images to ('none' if it did not).")
def import_superglue_cmd(npz_dir, resize, **kw) -> None:
    """SuperPoint+SuperGlue match_pairs.py outputs (<stem0>_<stem1>_matches.npz) in NPZ_DIR."""
    from .importers import import_superglue

    size = None if resize.lower() == "none" else _parse_size(resize)
    _run_import(import_superglue, (npz_dir,), resize=size, **kw)


@import_group.command("loftr")
@click.argument("npy_path", type=click.Path(path_type=Path))
@_import_options
@click.option("--resize", default=None, metavar="WxH", help="The size LoFTR saw the images at (default: their own).")
def import_loftr_cmd(npy_path, resize, **kw) -> None:
    """A LoFTR dump (LoFTR_pred_eval.npy from test.py --dump_dir)."""
    from .importers import import_loftr

    _run_import(import_loftr, (npy_path,), resize=_parse_size(resize) if resize else None, **kw)


@import_group.command("hloc")
@click.option("--hloc-features", required=True, type=click.Path(path_type=Path))
@click.option("--hloc-matches", required=True, type=click.Path(path_type=Path))
@_import_options
def import_hloc_cmd(hloc_features, hloc_matches, **kw) -> None:
    """hloc's own features.h5 + matches.h5."""
    from .importers import import_hloc

    _run_import(import_hloc, (hloc_features, hloc_matches), **kw)


# ---------------------------------------------------------------------------------------------
# localize


@main.command("localize")
@click.option("--dataset", "dataset_root", type=click.Path(path_type=Path), default=None)
@click.option("--references", "references_root", type=click.Path(path_type=Path), default=None)
@click.option("--queries", "queries_root", type=click.Path(path_type=Path), default=None)
@click.option("--query-intrinsics", type=click.Path(path_type=Path), default=None)
@click.option("--pairs", "pairs_path", required=True, type=click.Path(path_type=Path))
@click.option("--maps", "maps_path", type=click.Path(path_type=Path), default=None, help="maps.h5 from match.")
@click.option("--matches", "matches_path", type=click.Path(path_type=Path), default=None,
              help="Local-feature matches.h5 (hloc layout): alone for lo-ransac; with or without --maps for nre and auto.")
@click.option("--features", "features_path", type=click.Path(path_type=Path), default=None,
              help="features.h5 of --matches (default: MATCHES-features.h5).")
@click.option("--estimator", type=click.Choice(list(ESTIMATORS)), default="nre", show_default=True,
              help="nre: NRE over --maps and/or --matches; auto: LO-RANSAC on --matches when confident, else NRE over "
                   "both; lo-ransac: on --matches, or on the maps' argmax; identity: the first reference's pose.")
@click.option("--fallback", type=click.Choice(list(FALLBACKS)), default="none", show_default=True,
              help="reference-pose: a query that fails gets its first reference's pose, marked prior in its record "
                   "(evaluate scores it apart).")
@click.option("--output", required=True, type=click.Path(path_type=Path), callback=_output_file, help="results.txt (records in results.txt.jsonl).")
@click.option("--iterations", type=click.IntRange(min=1), default=5000, show_default=True, help="NRE: P3P-MSAC iterations.")
@click.option("--min-support", type=click.IntRange(min=0), default=12, show_default=True, help="NRE: fewer supporting keypoints is a failure.")
@click.option("--min-support-fraction", type=click.FloatRange(0.0, 1.0), default=None,
              help="NRE: a smaller share of supporting keypoints is a failure (0 keeps every pose; default: the value "
                   "calibrated on the weights, else 0.3).")
@click.option("--ransac-start/--no-ransac-start", default=False, show_default=True,
              help="NRE: also refine from the LO-RANSAC pose on the maps' argmax; the lower NRE wins.")
@click.option("--ransac-threshold", type=click.FloatRange(min=0.0, min_open=True), default=None,
              help="LO-RANSAC max error (px); default 12 px on --matches, 1.5 map cells on NeurHal's argmax.")
@click.option("--min-inliers", type=click.IntRange(min=3), default=12, show_default=True, help="LO-RANSAC: fewer inliers is a failure.")
@click.option("--min-inlier-ratio", type=click.FloatRange(0.0, 1.0), default=None,
              help="LO-RANSAC: a smaller share of inliers is a failure (default on NeurHal's argmax: the value calibrated "
                   "on the weights, else 0.2; none on --matches).")
@click.option("--match-sigma-px", type=click.FloatRange(min=0.0, min_open=True), default=DEFAULT_MATCH_SIGMA_PX, show_default=True,
              help="NRE with --matches: a match's noise, the sigma of its Gaussian map (measured on XFeat).")
@click.option("--map-weight", type=click.FloatRange(min=0.0), default=DEFAULT_MAP_WEIGHT, show_default=True,
              help="NRE with --matches: the maps' NLL is scaled by this beside the matches'.")
@click.option("--min-match-support", type=click.IntRange(min=1), default=DEFAULT_MIN_MATCH_SUPPORT, show_default=True,
              help="NRE with --matches: this many supporting matches pass the support test alone (with fewer, "
                   "supporting keypoints make up the rest).")
@click.option("--auto-min-inliers", type=click.IntRange(min=3), default=DEFAULT_AUTO_MIN_INLIERS, show_default=True,
              help="auto: the matches' LO-RANSAC pose is confident with this many inliers.")
@click.option("--auto-joint-refinement/--no-auto-joint-refinement", default=False, show_default=True,
              help="auto: refine a confident pose jointly with the maps (kept only where the matches fit it no worse).")
@click.option("--seed", type=int, default=0, show_default=True)
@_executor_options
def localize_command(dataset_root, references_root, queries_root, query_intrinsics, pairs_path, maps_path, matches_path,
                     features_path, estimator, output, iterations, min_support, min_support_fraction, ransac_start,
                     ransac_threshold, min_inliers, min_inlier_ratio, fallback, match_sigma_px, map_weight,
                     min_match_support, auto_min_inliers, auto_joint_refinement, seed, executor, workers, address, max_attempts) -> None:
    """Estimate each query's pose; resumes an interrupted run."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from .localize import LocalizeOptions, localize_queries
    from .pairs import read_pairs

    run_on = _executor(executor, workers, address, max_attempts)
    references, queries = _reference_and_query_sets(dataset_root, references_root, queries_root, query_intrinsics)
    pairs = read_pairs(pairs_path)
    options = LocalizeOptions(estimator, iterations, min_support=min_support, min_support_fraction=min_support_fraction,
                              ransac_max_error_px=ransac_threshold, ransac_min_inliers=min_inliers,
                              ransac_min_inlier_ratio=min_inlier_ratio, seed=seed, ransac_start=ransac_start,
                              matches=matches_path, features=features_path, fallback=fallback,
                              match_sigma_px=match_sigma_px, map_weight=map_weight, min_match_support=min_match_support,
                              auto_min_inliers=auto_min_inliers, auto_joint_refinement=auto_joint_refinement)
    with Progress(TextColumn(f"[bold]localize ({estimator})"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console) as bar:
        task = bar.add_task("localize", total=None)
        summary = localize_queries(references, queries, pairs, output, maps_path, options,
                                   lambda done, total: bar.update(task, completed=done, total=total), run_on)
    priors = f" ({summary.priors} given their reference's pose)" if summary.priors else ""
    console.print(f"{summary.localized} queries localized, {len(summary.failed)} failed{priors}, {summary.skipped} already "
                  f"in {output} ({summary.seconds:.1f} s)", highlight=False)
    from collections import Counter

    for reason, n in Counter(summary.failed.values()).most_common(5):
        console.print(f"  [yellow]failed[/] {n}x: {reason}", highlight=False)


# ---------------------------------------------------------------------------------------------
# evaluate


@main.command("evaluate")
@click.option("--dataset", "dataset_root", required=True, type=click.Path(path_type=Path), help="Dataset with ground-truth poses.")
@click.option("--pairs", "pairs_path", required=True, type=click.Path(path_type=Path))
@click.option("--results", "results", multiple=True, required=True, metavar="NAME=results.txt",
              help="A method's results (repeatable).")
@click.option("--maps", "maps_path", type=click.Path(path_type=Path), default=None,
              help="maps.h5: also the per-task correspondence-map metrics (the paper's Fig. 3).")
@click.option("--matches", "matches", multiple=True, metavar="NAME=matches.h5",
              help="A local matcher's matches (features in MATCHES-features.h5): also its per-task correspondence "
                   "metrics beside the maps' (repeatable).")
@click.option("--output-dir", required=True, type=click.Path(path_type=Path), callback=_output_folder,
              help="Report folder (created if missing).")
def evaluate_command(dataset_root, pairs_path, results, maps_path, matches, output_dir) -> None:
    """Recall of correct poses by overlap, median errors and the worst-25% analysis, methods side by side."""
    from .evaluation import run_evaluation
    from .match import features_path_for
    from .pairs import read_pairs

    named = _named_paths(results, "--results", "results.txt")
    matchers = {name: (path, features_path_for(path)) for name, path in _named_paths(matches, "--matches", "matches.h5").items()}
    for path, features in matchers.values():
        for needed in (path, features):
            if not needed.is_file():
                raise DatasetError(needed, "missing (given by --matches)")
    metrics = run_evaluation(_load_dataset(dataset_root), read_pairs(pairs_path), pairs_path, named, output_dir, maps_path,
                             matchers)
    _print_metrics(metrics)
    console.print(f"report: {Path(output_dir) / 'report.md'}", highlight=False)


def _named_paths(items: tuple[str, ...], option: str, example: str) -> dict[str, Path]:
    named = {}
    for item in items:
        if "=" not in item:
            raise click.BadParameter(f"expected NAME={example}, got {item!r}", param_hint=option)
        name, path = item.split("=", 1)
        named[name] = Path(path)
    return named


def _print_metrics(metrics: dict) -> None:
    from .evaluation import THRESHOLDS, threshold_name

    table = Table(title="correct poses (all pairs)", title_justify="left")
    table.add_column("method", no_wrap=True)
    table.add_column("posed", justify="right", no_wrap=True)
    for t in THRESHOLDS:
        table.add_column(f"{t[0]:g}m {t[1]:g}°", justify="right", no_wrap=True)
    for m, e in metrics["methods"].items():
        table.add_row(m, f"{e['localized']}/{e['queries']}", *(f"{e[threshold_name(t)]['recall_all']:.1f}%" for t in THRESHOLDS))
    console.print(table)


# ---------------------------------------------------------------------------------------------
# demo and maps show


@main.command("demo")
@click.option("--dataset", "dataset_root", type=click.Path(path_type=Path), default=None,
              help="Your RGB-D dataset (default: a synthetic scene rendered on the spot).")
@click.option("--output", type=click.Path(path_type=Path), default=Path("neurhal-demo"), show_default=True,
              callback=_output_folder, help="Demo folder (created if missing).")
@click.option("--weights", type=click.Path(path_type=Path), default=None, help="Checkpoint (default: the shipped weights).")
@click.option("--pairs", "n_pairs", type=click.IntRange(min=1), default=30, show_default=True)
@click.option("--frames", type=click.IntRange(min=2), default=40, show_default=True, help="Synthetic scene frames.")
@click.option("--size", default="320x240", show_default=True, metavar="WxH", help="Synthetic scene resolution.")
def demo_command(dataset_root, output, weights, n_pairs, frames, size) -> None:
    """Every stage on a synthetic scene: NeurHal (NRE, LO-RANSAC) against SIFT and the identity pose."""
    from .demo import DemoConfig, run_demo

    config = DemoConfig(frames=frames, size=_parse_size(size), pairs=n_pairs)
    started = time.perf_counter()
    layout, intrinsics = _dataset_options()
    result = run_demo(output, dataset_root, weights, config, say=lambda m: console.print(f"[bold cyan]>[/] {m}", highlight=False),
                      layout=layout, intrinsics=intrinsics)
    _print_metrics(result["metrics"])
    console.print(f"report: {result['report']}\nqualitative figure: {result['figure']}\n"
                  f"({time.perf_counter() - started:.0f} s)", highlight=False)


@main.group("maps")
def maps_group() -> None:
    """Inspect maps.h5 stores."""


@maps_group.command("show")
@click.argument("maps_path", type=click.Path(path_type=Path))
@click.argument("query")
@click.argument("reference")
@click.option("--dataset", "dataset_root", type=click.Path(path_type=Path), required=True)
@click.option("--queries", "queries_root", type=click.Path(path_type=Path), default=None)
@click.option("--keypoints", default=None, help="Comma-separated keypoint indices (default: three peaked ones).")
@click.option("--output", type=click.Path(path_type=Path), callback=_output_file, default=Path("pair.png"), show_default=True)
def maps_show(maps_path, query, reference, dataset_root, queries_root, keypoints, output) -> None:
    """Render the qualitative figure of pair QUERY REFERENCE (PNG)."""
    from .plots import pair_figure
    from .stores.maps import MapsReader

    refs = _load_dataset(dataset_root)
    qds = _load_dataset(queries_root) if queries_root else refs
    with MapsReader(maps_path) as reader:
        pm = reader.read(query, reference)
    picks = [int(k) for k in keypoints.split(",")] if keypoints else None
    console.print(f"wrote {pair_figure(pm, refs[reference], qds[query], output, picks)}")


@maps_group.command("merge")
@click.argument("maps_path", type=click.Path(path_type=Path))
def maps_merge(maps_path) -> None:
    """Copy the shards of a sharded match run (MAPS.shards/) into MAPS itself, then remove them."""
    from .stores.maps import merge_shards

    copied, removed = merge_shards(maps_path)
    console.print(f"{copied} pairs copied from {removed} shard files into {maps_path}", highlight=False)


# ---------------------------------------------------------------------------------------------
# train and model


@main.command("train")
@click.option("--config", "config_path", required=True, type=click.Path(path_type=Path), help="Training config (.toml or .yaml).")
@click.option("--output", required=True, type=click.Path(path_type=Path), callback=_output_folder,
              help="Run folder: checkpoints, logs, cache.")
@click.option("--resume", is_flag=True, help="Continue the run in --output from its last checkpoint.")
def train_command(config_path: Path, output: Path, resume: bool) -> None:
    """Train NeurHal from random initialisation with the NRE loss."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from .train.config import load_config
    from .train.loop import resolve_device, train

    config = load_config(config_path)
    device = resolve_device(config.device)
    console.print(f"training on {device} in {resolve_precision(config.precision, device)} (precision {config.precision!r})",
                  highlight=False)
    columns = [TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
               TimeRemainingColumn()]
    with Progress(*columns, console=console, transient=False) as bar:
        task = bar.add_task("train", total=config.optim.epochs * config.optim.steps_per_epoch, info="preparing data")

        def progress(row: dict) -> None:
            info = f"epoch {row['epoch']:.2f}  loss {row['loss']:.3f}  lr {row['lr']:.2e}  {1 / max(row['seconds'], 1e-9):.2f} steps/s"
            bar.update(task, completed=row["step"] + 1, info=info)

        best = train(config, output, resume=resume, progress=progress)
    console.print(f"best checkpoint: {best}")


@main.group()
def model() -> None:
    """The NeurHal network."""


@model.command("params")
@click.option("--dim", type=int, default=384, show_default=True)
@click.option("--cross-layers", type=int, default=4, show_default=True)
def model_params(dim: int, cross_layers: int) -> None:
    """Print the parameter count per block (the paper's configuration by default: 11.7 M)."""
    from .model.neurhal import NeurHal, NeurHalConfig, parameter_counts

    table = Table(title=f"NeurHal parameters (dim {dim}, k = {cross_layers})", title_justify="left")
    table.add_column("block")
    table.add_column("parameters", justify="right")
    for block, n in parameter_counts(NeurHal(NeurHalConfig(dim=dim, cross_layers=cross_layers))).items():
        table.add_row(block, f"{n / 1e6:.2f} M" if n >= 1e6 else f"{n / 1e3:.0f} K")
    console.print(table)


@model.command("validate")
@click.argument("datasets", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--weights", type=click.Path(path_type=Path), default=None, help="Checkpoint (default: the shipped weights).")
@click.option("--size", "size", default=None, metavar="WxH", help="Network input size (default: the training size, keeping each dataset's aspect).")
@click.option("--pairs", type=click.IntRange(min=1), default=50, show_default=True)
@click.option("--overlap", default="0.02,0.5", show_default=True, help="Overlap range of the pairs drawn.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--output", type=click.Path(path_type=Path), default=None, help="Write the figures as JSON here.")
@click.option("--precision", type=click.Choice(PRECISIONS), default="auto", show_default=True,
              help="auto: bfloat16 autocast where the CPU runs it natively, else float32.")
@click.option("--time-range", default="0,1", show_default=True, metavar="START,END",
              help="Share of each sequence, in capture order, to draw frames from (e.g. 0.5,1 for its second half).")
@click.option("--max-frame-gap", type=click.IntRange(min=1), default=None,
              help="Only pairs at most this many frames apart (tracking that drifts on revisits).")
def model_validate(datasets, weights, size, pairs, overlap, seed, output, precision, time_range, max_frame_gap) -> None:
    """Per-task NRE and argmax error of a checkpoint on DATASETS (the paper's Fig. 3 figures)."""
    import json

    from .model.validation import validate_on_dataset
    from .model.weights import load_model

    net, meta = load_model(weights)
    lo, hi = (float(v) for v in overlap.split(","))
    try:
        t0, t1 = (float(v) for v in time_range.split(","))
    except ValueError:
        raise click.BadParameter(f"expected START,END shares of the sequence, got {time_range!r}", param_hint="--time-range") from None
    if not 0.0 <= t0 < t1 <= 1.0:
        raise click.BadParameter(f"need 0 <= START < END <= 1, got {time_range!r}", param_hint="--time-range")
    precision = resolve_precision(precision, "cpu")
    results = {"weights": meta, "precision": precision, "datasets": {}}
    for root in datasets:
        ds = _load_dataset(root)
        image_size = _parse_size(size) if size else _network_size(ds.frames[0].image_size, meta)
        with console.status(f"validating on {root} at {image_size[0]}x{image_size[1]} ({precision})"):
            res = validate_on_dataset(net, ds, image_size, pairs, (lo, hi), seed, precision=precision,
                                      time_range=(t0, t1), max_frame_gap=max_frame_gap)
        results["datasets"][str(root)] = res
        table = Table(title=f"{root}: {res['pairs']} pairs, overlap {lo:.2f}-{hi:.2f}, at {image_size[0]}x{image_size[1]}",
                      title_justify="left")
        for col in ("task", "keypoints", "NRE mean", "NRE median", "uniform ln|Omega|", "argmax err mean / median (px)",
                    "random err (px)", "argmax within 1 cell", "trunk NN within 1 cell"):
            table.add_column(col, justify="right")
        for task in ("identified", "inpainted", "outpainted"):
            t, nn = res["tasks"].get(task), res["nearest_neighbour"].get(task)
            if t:
                table.add_row(task, str(t["keypoints"]), f"{t['nre_mean']:.2f}", f"{t['nre_median']:.2f}", f"{t['uniform_nre']:.2f}",
                              f"{t['argmax_px_mean']:.1f} / {t['argmax_px_median']:.1f}", f"{t['random_px_mean']:.1f}",
                              f"{t['within_cell_share']:.3f}", f"{nn['within_cell_share']:.3f}")
        console.print(table)
    if output:
        from .stores.atomic import write_text_atomic

        write_text_atomic(output, json.dumps(results, indent=1))


def _network_size(image_size: tuple[int, int], meta: dict) -> tuple[int, int]:
    """The training height (from the checkpoint's train config if known, else 192) at the image's aspect,
    both sides multiples of the stride."""
    stride = meta["model_config"]["stride"]
    height = (meta.get("image_size") or (256, 192))[1]
    w, h = image_size
    width = int(round(w * height / h / stride)) * stride
    return width, height


if __name__ == "__main__":
    main()
