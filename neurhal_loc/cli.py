"""The ``neurhal-loc`` command line. It only parses and prints: each command builds its stage's options
dataclass from the options it was given (their defaults, help and choices come from the dataclass
fields, options.py) and prints what the stage returns; the work lives in the stage modules."""

from __future__ import annotations

import json
import logging
import sys
import time
from collections import Counter
from dataclasses import asdict
from pathlib import Path

import click
from rich.console import Console
from rich.logging import RichHandler

from . import __version__
from .click_options import INTRINSICS, SIZE, SIZE_OR_NONE, build, output_dir, output_file, stage_options
from .data.layouts import READERS
from .data.synthetic import SynthOptions
from .demo import DemoConfig
from .errors import DatasetError, UsageError
from .execution import ExecutorOptions
from .importers import SUPERGLUE_RESIZE
from .localization import LocalizeOptions
from .matching import MatchOptions
from .model.validation import ValidateOptions
from .pairs import OverlapPairsOptions, PosePairsOptions, Selection
from .pose_check import PoseCheckOptions
from .retrieval import RetrievalOptions

console = Console()


def input_sets(command):
    """--dataset, or --references and --queries (+ --query-intrinsics), then --pairs."""
    for option in reversed([
        click.option("--dataset", "dataset_root", type=click.Path(path_type=Path), help="RGB-D dataset holding references and queries."),
        click.option("--references", "references_root", type=click.Path(path_type=Path), help="RGB-D reference dataset."),
        click.option("--queries", "queries_root", type=click.Path(path_type=Path),
                     help="Query images: a dataset, or a folder of images with --query-intrinsics."),
        click.option("--query-intrinsics", type=click.Path(path_type=Path), help="hloc-style list 'name MODEL w h params...' for --queries."),
        click.option("--pairs", "pairs_path", required=True, type=click.Path(path_type=Path), help="Pairs file ('query reference' per line)."),
    ]):
        command = option(command)
    return command


def _given_dataset_options() -> tuple[str | None, tuple[float, ...] | None]:
    """(layout, intrinsics) given before the command."""
    given = click.get_current_context().find_root().obj or {}
    return given.get("layout"), given.get("intrinsics")


def _load_dataset(root: Path):
    from .data import load_dataset

    return load_dataset(root, *_given_dataset_options())


def _load_inputs(params: dict):
    """(references, queries, pairs) from input_sets' options (taken out of ``params``)."""
    from .data.queries import load_references_and_queries
    from .stores.pairs import read_pairs

    roots = [params.pop(k) for k in ("dataset_root", "references_root", "queries_root", "query_intrinsics")]
    references, queries = load_references_and_queries(*roots, *_given_dataset_options())
    return references, queries, read_pairs(params.pop("pairs_path"))


def say(message: str) -> None:
    console.print(message, highlight=False, soft_wrap=True)


def _progress(label: str, total: int | None):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    bar = Progress(TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                   TimeElapsedColumn(), TimeRemainingColumn(), console=console)
    task = bar.add_task(label, total=total, info="")
    return bar, lambda done, total=total, info="": bar.update(task, completed=done, total=total, info=info)


class NeurhalGroup(click.Group):
    """Bad input and usage errors from the stages are one clear line and exit code 2, never a traceback."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except (DatasetError, UsageError) as err:
            console.print(f"[bold red]error:[/] {err}", highlight=False)
            sys.exit(2)


@click.group(cls=NeurhalGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="neurhal-loc")
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
@click.option("--layout", type=click.Choice(list(READERS)), help="Layout of the RGB-D datasets the command reads (default: detected).")
@click.option("--intrinsics", type=INTRINSICS, metavar="FX,FY,CX,CY",
              help="Intrinsics overriding the RGB-D datasets' own (7-Scenes ships none: 585,585,320,240).")
@click.pass_context
def main(ctx: click.Context, verbose: int, layout: str | None, intrinsics: tuple[float, ...] | None) -> None:
    """neurhal-loc: relocalize low-overlap queries against RGB-D references.

    --layout and --intrinsics go before the command (neurhal-loc --intrinsics 585,585,320,240 match ...)
    and apply to every RGB-D dataset it reads. Options name a file --output, a folder --output-dir (or
    --output where the folder is the command's one product: demo, train), and a count --NOUN-count."""
    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(message)s", force=True,
                        handlers=[RichHandler(console=Console(stderr=True), show_path=verbose > 1, markup=False)])
    ctx.obj = {"layout": layout, "intrinsics": intrinsics}


# --- dataset -------------------------------------------------------------------------------------


@main.group()
def dataset() -> None:
    """Inspect RGB-D datasets, check their ground truth, and make synthetic ones."""


@dataset.command("info")
@click.argument("root", type=click.Path(path_type=Path))
@click.option("--layout", type=click.Choice(list(READERS)), help="Layout to read (default: detected).")
@click.option("--intrinsics", type=INTRINSICS, help="fx,fy,cx,cy overriding the layout's intrinsics.")
@click.option("--max-frames", type=click.IntRange(min=1), help="Decode only this many frames, evenly spread.")
@click.option("--overlap", "overlap_size", type=SIZE, help="Also histogram the visual overlap of all pairs, at this depth resolution (e.g. 160x120).")
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
def dataset_info(root: Path, layout, intrinsics, max_frames, overlap_size, as_json) -> None:
    """Print what the dataset in ROOT holds and warn about its problems."""
    from .data import load_dataset
    from .data.inspect import HISTOGRAM_EDGES, inspect_dataset, overlap_histogram
    from .tables import dataset_table, overlap_table

    given_layout, given_intrinsics = _given_dataset_options()  # as before the command, unless given here
    ds = load_dataset(root, layout or given_layout, intrinsics or given_intrinsics)
    report = inspect_dataset(ds, max_frames)
    histogram = overlap_histogram(ds, overlap_size) if overlap_size else None
    if as_json:
        click.echo(json.dumps({**asdict(report), **({"overlap_histogram": histogram} if histogram is not None else {})}, indent=1))
        return
    console.print(dataset_table(report))
    if histogram:
        console.print(overlap_table(HISTOGRAM_EDGES, [b["pairs"] for b in histogram], "visual overlap of all pairs"))
    for w in report.warnings:
        say(f"[yellow]warning:[/] {w}")
    if report.problems:
        say("[bold]problems[/] (count, problem, example files):")
        for problem, n, examples in report.problems:
            say(f"  {n:>5}  {problem}" + "".join(f"\n         {example}" for example in examples))


@dataset.command("synth")
@click.argument("out_dir", type=click.Path(path_type=Path))
@stage_options(SynthOptions)
def dataset_synth(out_dir: Path, **params) -> None:
    """Render a synthetic RGB-D room (7-Scenes layout) into OUT_DIR."""
    from .data.synthetic import SyntheticScene

    options, start = build(SynthOptions, params), time.perf_counter()
    scene = SyntheticScene.generate(options.seed, options.scene_config())
    with console.status(f"rendering {options.frames} frames at {options.size[0]}x{options.size[1]}"):
        scene.write(out_dir)
    say(f"wrote {options.frames} frames ({len(scene.boxes)} occluders, room {' x '.join(f'{v:.1f}' for v in scene.room)} m) "
        f"to {out_dir} in {time.perf_counter() - start:.1f} s")


@dataset.command("check-poses")
@click.argument("root", type=click.Path(path_type=Path))
@click.option("--pairs", "pairs_path", required=True, type=click.Path(path_type=Path), help="Pairs to check (\"query reference\" per line).")
@click.option("--queries", "queries_root", type=click.Path(path_type=Path), help="A separate query dataset (with poses).")
@output_file("Report: one line per pair (query reference matches agreeing share verdict); pairs overlap --exclude reads it.",
             required=True)
@stage_options(PoseCheckOptions)
def dataset_check_poses(root, pairs_path, queries_root, output, **params) -> None:
    """Check ROOT's ground truth: for each pair, the share of a local matcher's matches that agree with the
    depth+pose warp; pairs where too few agree are flagged inconsistent (drifting tracking, wrong depth)."""
    from .pose_check import INCONSISTENT, PoseChecker, write_checks
    from .stores.pairs import read_pairs

    references = _load_dataset(root)
    queries = _load_dataset(queries_root) if queries_root else references
    pair_list, options = read_pairs(pairs_path), build(PoseCheckOptions, params)
    checker = PoseChecker(queries, references, options)

    def report(result, pair, error):
        if error:
            say(f"[yellow]skipped[/] {pair[0]} {pair[1]}: {error}")

    with console.status(f"checking {len(pair_list)} pairs with {options.matcher}"):
        checks = checker.check_all(pair_list, report)
    write_checks(output, checks)
    counts = Counter(c.verdict for c in checks)
    say(f"{len(checks)} pairs checked ({', '.join(f'{n} {v}' for v, n in sorted(counts.items()))}); report in {output}")
    if counts[INCONSISTENT]:
        say(f"exclude the inconsistent ones with: pairs overlap ... --exclude {output}")


# --- pairs ---------------------------------------------------------------------------------------


@main.group()
def pairs() -> None:
    """Write a pairs file ("query reference" per line) for match and localize."""


def pair_command(name: str, *classes: type):
    """A pairs command: --dataset (and --queries), the frame selection, ``classes``' options, --output."""

    def decorate(function):
        for option in reversed([
            click.option("--dataset", "dataset_root", required=True, type=click.Path(path_type=Path),
                         help="RGB-D dataset holding the references (and the queries unless --queries is given)."),
            click.option("--queries", "queries_root", type=click.Path(path_type=Path), help="A separate query dataset (any layout)."),
            stage_options(Selection, *classes),
            output_file("Pairs file to write.", required=True),
        ]):
            function = option(function)
        return pairs.command(name)(function)

    return decorate


def _selected_frames(params: dict):
    """(query frames, reference frames, the sequence: references when queries come from them too, else None)."""
    from .pairs import select_frames

    references = _load_dataset(params.pop("dataset_root"))
    queries_root = params.pop("queries_root")
    queries = _load_dataset(queries_root) if queries_root else references
    return (*select_frames(references, queries, build(Selection, params)), None if queries_root else references)


@pair_command("exhaustive")
def pairs_exhaustive(output, **params) -> None:
    """Every selected query with every selected reference (no self-pairs)."""
    from .pairs import exhaustive_pairs
    from .stores.pairs import write_pairs

    queries, refs, _ = _selected_frames(params)
    write_pairs(output, result := exhaustive_pairs([q.name for q in queries], [r.name for r in refs]))
    say(f"wrote {len(result)} pairs ({len(queries)} queries x {len(refs)} references) to {output}")


@pair_command("poses", PosePairsOptions)
def pairs_poses(output, **params) -> None:
    """For queries with a pose prior: the nearest references by camera centre within an axis-angle limit."""
    from .pairs import pose_pairs
    from .stores.pairs import write_pairs

    queries, refs, _ = _selected_frames(params)
    options = build(PosePairsOptions, params)
    write_pairs(output, result := pose_pairs(queries, refs, options.top_k, options.max_angle))
    say(f"wrote {len(result)} pairs for {len(queries)} queries to {output}")


@pair_command("retrieval", RetrievalOptions)
def pairs_retrieval(output, **params) -> None:
    """Top-k references per query by VLAD over RootSIFT (no downloaded weights)."""
    from .retrieval import retrieval_pairs
    from .stores.pairs import write_pairs

    queries, refs, _ = _selected_frames(params)
    o = build(RetrievalOptions, params)
    with console.status(f"describing {len(refs)} references and {len(queries)} queries"):
        write_pairs(output, result := retrieval_pairs(queries, refs, o.top_k, o.clusters, o.cache, o.seed))
    say(f"wrote {len(result)} pairs ({o.top_k} per query) to {output}")


OVERLAP_WARN_PAIRS = 1_000_000


@pair_command("overlap", OverlapPairsOptions)
def pairs_overlap(output, **params) -> None:
    """An evaluation set sampled near-uniformly over ground-truth overlap bins; overlaps go to OUTPUT.overlap."""
    import numpy as np

    from .naming import overlap_path
    from .pairs import overlap_bin_pairs, overlap_exclusions, overlap_frame_step
    from .stores.pairs import write_pairs
    from .tables import overlap_table

    frame_step = params["frame_step"]
    o = build(OverlapPairsOptions, params)  # bad bins before any data is read
    queries, refs, sequence = _selected_frames(params)
    excluded = overlap_exclusions(o, sequence, queries, refs)
    if o.exclude:
        say(f"excluding {len(excluded)} pairs (flagged in {o.exclude}, or beyond --max-frame-gap)")
    if len(queries) * len(refs) > OVERLAP_WARN_PAIRS:
        extra = overlap_frame_step(max(len(queries), len(refs)))
        say(f"[yellow]warning:[/] scoring {len(queries)} x {len(refs)} pairs takes a while (about 2,000 pairs/s on 2 cores); "
            f"--frame-step {extra * frame_step} would score {-(-len(queries) // extra) * -(-len(refs) // extra)}")
    with console.status(f"scoring the overlap of {len(queries)} x {len(refs)} pairs"):
        result, overlaps = overlap_bin_pairs(queries, refs, o.total, o.bins, o.seed, exclude=excluded)
    write_pairs(output, result, overlaps)
    say(f"wrote {len(result)} pairs to {output} (their overlaps to {overlap_path(output)})")
    console.print(overlap_table(o.bins, np.histogram(overlaps, o.bins)[0]))
    if len(result) < o.total:
        say(f"[yellow]warning:[/] only {len(result)} of {o.total} pairs: the dataset has too few queries with pairs in "
            "these bins (each query is used once)")


# --- match, import, localize, evaluate -----------------------------------------------------------


def _print_failures(summary, output: Path, noun: str) -> None:
    for reason, n in summary.failure_reasons():
        say(f"  [yellow]failed[/] {n}x: {reason}")
    if summary.failed:
        from .naming import failures_path

        say(f"failed {noun} and reasons: {failures_path(output)} (rerun the command to retry them)")


@main.command("match")
@input_sets
@output_file("maps.h5 (NeurHal) or matches.h5 (a local matcher); resumed if it exists.", required=True)
@stage_options(MatchOptions, ExecutorOptions)
def match_command(output, **params) -> None:
    """NeurHal correspondence maps (maps.h5), or local-feature matches (matches.h5), for every pair."""
    from .matching import match
    from .model.precision import resolve_precision

    options, executor = build(MatchOptions, params), build(ExecutorOptions, params)  # usage errors before any data is read
    references, queries, pair_list = _load_inputs(params)
    if options.method == "neurhal":
        say(f"NeurHal on {options.device} in {resolve_precision(options.precision, options.device)} (--precision {options.precision})")
    bar, update = _progress("match", len(pair_list))
    started = time.perf_counter()
    with bar:
        summary = match(references, queries, pair_list, output, options, executor, lambda done, total: update(
            done, total, f"{done / max(time.perf_counter() - started, 1e-9):.2f} pairs/s"))
    retried = f", {summary.retried} retried" if summary.retried else ""
    say(f"{summary.done} pairs matched, {summary.skipped} already in {output}, {len(summary.failed)} failed{retried} "
        f"({summary.seconds:.1f} s)")
    _print_failures(summary, output, "pairs")


@main.group("import")
def import_group() -> None:
    """Turn other tools' matches into matches.h5 (hloc layout) for our pairs."""


def import_command(name: str, *extra):
    def decorate(function):
        for option in reversed([*extra, input_sets, output_file("matches.h5 to write.", required=True),
                                click.option("--features", type=click.Path(path_type=Path), help="features.h5 (default: OUTPUT-features.h5).")]):
            function = option(function)
        return import_group.command(name)(function)

    return decorate


def _run_import(fn, source_args, output, features, params, **kw):
    from .naming import features_path_for

    references, queries, pair_list = _load_inputs(params)
    report = fn(*source_args, pair_list, references, queries, output, features or features_path_for(output), **kw)
    for i, line in enumerate(report.lines()):
        say(("" if i == 0 else "[yellow]warning:[/] ") + line)


@import_command("superglue", click.argument("npz_dir", type=click.Path(path_type=Path)),
                click.option("--resize", type=SIZE_OR_NONE, default=SUPERGLUE_RESIZE, show_default="x".join(map(str, SUPERGLUE_RESIZE)),
                             help="The size match_pairs.py resized images to ('none' if it did not)."))
def import_superglue_cmd(npz_dir, resize, output, features, **params) -> None:
    """SuperPoint+SuperGlue match_pairs.py outputs (<stem0>_<stem1>_matches.npz) in NPZ_DIR."""
    from .importers import import_superglue

    _run_import(import_superglue, (npz_dir,), output, features, params, resize=resize)


@import_command("loftr", click.argument("npy_path", type=click.Path(path_type=Path)),
                click.option("--resize", type=SIZE, help="The size LoFTR saw the images at (default: their own)."))
def import_loftr_cmd(npy_path, resize, output, features, **params) -> None:
    """A LoFTR dump (LoFTR_pred_eval.npy from test.py --dump_dir)."""
    from .importers import import_loftr

    _run_import(import_loftr, (npy_path,), output, features, params, resize=resize)


@import_command("hloc", click.option("--hloc-features", required=True, type=click.Path(path_type=Path)),
                click.option("--hloc-matches", required=True, type=click.Path(path_type=Path)))
def import_hloc_cmd(hloc_features, hloc_matches, output, features, **params) -> None:
    """hloc's own features.h5 + matches.h5."""
    from .importers import import_hloc

    _run_import(import_hloc, (hloc_features, hloc_matches), output, features, params)


@main.command("localize")
@input_sets
@output_file("results.txt (records in results.txt.jsonl).", required=True)
@stage_options(LocalizeOptions, ExecutorOptions)
def localize_command(output, **params) -> None:
    """Estimate each query's pose; resumes an interrupted run."""
    from .localization import localize

    options, executor = build(LocalizeOptions, params), build(ExecutorOptions, params)  # usage errors before any data is read
    references, queries, pair_list = _load_inputs(params)
    bar, update = _progress(f"localize ({options.estimator})", None)
    with bar:
        summary = localize(references, queries, pair_list, output, options, executor, update)
    priors = f" ({summary.priors} given their reference's pose)" if summary.priors else ""
    say(f"{summary.localized} queries localized, {len(summary.failed)} failed{priors}, {summary.skipped} already in {output} "
        f"({summary.seconds:.1f} s)")
    for reason, n in Counter(summary.failed.values()).most_common(5):
        say(f"  [yellow]failed[/] {n}x: {reason}")


def _named_paths(ctx, param, items: tuple[str, ...]) -> dict[str, Path]:
    named = {}
    for item in items:
        if "=" not in item:
            raise click.BadParameter(f"expected NAME={param.metavar.split('=')[1]}, got {item!r}")
        name, path = item.split("=", 1)
        named[name] = Path(path)
    return named


@main.command("evaluate")
@click.option("--dataset", "dataset_root", required=True, type=click.Path(path_type=Path), help="Dataset with ground-truth poses.")
@click.option("--pairs", "pairs_path", required=True, type=click.Path(path_type=Path))
@click.option("--results", multiple=True, required=True, metavar="NAME=results.txt", callback=_named_paths,
              help="A method's results (repeatable).")
@click.option("--maps", type=click.Path(path_type=Path), help="maps.h5: also the per-task correspondence-map metrics (the paper's Fig. 3).")
@click.option("--matches", multiple=True, metavar="NAME=matches.h5", callback=_named_paths,
              help="A local matcher's matches (features in MATCHES-features.h5): also its per-task correspondence "
                   "metrics beside the maps' (repeatable).")
@output_dir("Report folder (created if missing).", required=True)
def evaluate_command(dataset_root, pairs_path, results, maps, matches, output_dir) -> None:
    """Recall of correct poses by overlap, median errors and the worst-25% analysis, methods side by side."""
    from .evaluation import EvaluateOptions, evaluate
    from .tables import metrics_table

    metrics = evaluate(_load_dataset(dataset_root), pairs_path, results, output_dir, EvaluateOptions(maps, matches))
    console.print(metrics_table(metrics))
    say(f"report: {Path(output_dir) / 'report.md'}")


# --- demo, maps, train, model --------------------------------------------------------------------


@main.command("demo")
@click.option("--dataset", "dataset_root", type=click.Path(path_type=Path), help="Your RGB-D dataset (default: a synthetic scene rendered on the spot).")
@output_dir("Demo folder (created if missing).", flag="--output", default=Path("neurhal-demo"), show_default=True)
@click.option("--weights", type=click.Path(path_type=Path), help="Checkpoint (default: the shipped weights).")
@stage_options(DemoConfig)
def demo_command(dataset_root, output, weights, **params) -> None:
    """Every stage on a synthetic scene: NeurHal (NRE, LO-RANSAC) against SIFT and the identity pose."""
    from .demo import run_demo
    from .tables import metrics_table

    started, layout, intrinsics = time.perf_counter(), *_given_dataset_options()
    result = run_demo(output, dataset_root, weights, build(DemoConfig, params), say=lambda m: say(f"[bold cyan]>[/] {m}"),
                      layout=layout, intrinsics=intrinsics)
    console.print(metrics_table(result["metrics"]))
    say(f"report: {result['report']}\nqualitative figure: {result['figure']}\n({time.perf_counter() - started:.0f} s)")


@main.group("maps")
def maps_group() -> None:
    """Inspect maps.h5 stores."""


@maps_group.command("show")
@click.argument("maps_path", type=click.Path(path_type=Path))
@click.argument("query")
@click.argument("reference")
@click.option("--dataset", "dataset_root", type=click.Path(path_type=Path), required=True)
@click.option("--queries", "queries_root", type=click.Path(path_type=Path))
@click.option("--keypoints", help="Comma-separated keypoint indices (default: three peaked ones).")
@output_file("PNG to write.", default=Path("pair.png"), show_default=True)
def maps_show(maps_path, query, reference, dataset_root, queries_root, keypoints, output) -> None:
    """Render the qualitative figure of pair QUERY REFERENCE (PNG)."""
    from .plots import pair_figure
    from .stores.maps import MapsReader

    refs = _load_dataset(dataset_root)
    qds = _load_dataset(queries_root) if queries_root else refs
    with MapsReader(maps_path) as reader:
        pm = reader.read(query, reference)
    say(f"wrote {pair_figure(pm, refs[reference], qds[query], output, [int(k) for k in keypoints.split(',')] if keypoints else None)}")


@maps_group.command("merge")
@click.argument("maps_path", type=click.Path(path_type=Path))
def maps_merge(maps_path) -> None:
    """Copy the shards of a sharded match run (MAPS.shards/) into MAPS itself, then remove them."""
    from .stores.maps import merge_shards

    copied, removed = merge_shards(maps_path)
    say(f"{copied} pairs copied from {removed} shard files into {maps_path}")


@main.command("train")
@click.option("--config", "config_path", required=True, type=click.Path(path_type=Path), help="Training config (.toml or .yaml).")
@output_dir("Run folder: checkpoints, logs, cache.", flag="--output", required=True)
@click.option("--resume", is_flag=True, help="Continue the run in --output from its last checkpoint.")
def train_command(config_path: Path, output: Path, resume: bool) -> None:
    """Train NeurHal with the NRE loss (from random initialisation, or the config's init_from)."""
    from .model.precision import resolve_precision
    from .train.config import load_config
    from .train.loop import resolve_device, train

    config = load_config(config_path)
    device = resolve_device(config.device)
    say(f"training on {device} in {resolve_precision(config.precision, device)} (precision {config.precision!r})")
    bar, update = _progress("train", config.optim.epochs * config.optim.steps_per_epoch)
    with bar:
        best = train(config, output, resume=resume, progress=lambda row: update(row["step"] + 1, info=(
            f"epoch {row['epoch']:.2f}  loss {row['loss']:.3f}  lr {row['lr']:.2e}  {1 / max(row['seconds'], 1e-9):.2f} steps/s")))
    say(f"best checkpoint: {best}")


@main.group()
def model() -> None:
    """The NeurHal network."""


@model.command("params")
@click.option("--dim", type=click.IntRange(min=1), help="Attention width (default: the paper's configuration).")
@click.option("--cross-layers", type=click.IntRange(min=1), help="k, cross-attention layers to the target (default: the paper's).")
def model_params(dim: int | None, cross_layers: int | None) -> None:
    """Print the parameter count per block (the paper's configuration by default: 11.7 M)."""
    from .model.neurhal import NeurHal, NeurHalConfig, parameter_counts
    from .tables import parameter_table

    given = {k: v for k, v in (("dim", dim), ("cross_layers", cross_layers)) if v is not None}
    config = NeurHalConfig(**given)
    console.print(parameter_table(parameter_counts(NeurHal(config)), f"NeurHal parameters (dim {config.dim}, k = {config.cross_layers})"))


@model.command("validate")
@click.argument("datasets", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--weights", type=click.Path(path_type=Path), help="Checkpoint (default: the shipped weights).")
@output_file("Write the figures as JSON here.")
@stage_options(ValidateOptions)
def model_validate(datasets, weights, output, **params) -> None:
    """Per-task NRE and argmax error of a checkpoint on DATASETS (the paper's Fig. 3 figures)."""
    from .model.validation import validate_checkpoint
    from .stores.atomic import write_text_atomic
    from .tables import validation_table

    o = build(ValidateOptions, params)
    with console.status(f"validating on {len(datasets)} dataset(s)"):
        results = validate_checkpoint(weights, {str(root): _load_dataset(root) for root in datasets}, o)
    for root, res in results["datasets"].items():
        size = res["image_size"]
        console.print(validation_table(res, f"{root}: {res['pairs']} pairs, overlap {o.overlap[0]:.2f}-{o.overlap[1]:.2f}, "
                                            f"at {size[0]}x{size[1]} ({results['precision']})"))
    if output:
        write_text_atomic(output, json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
