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
from rich.markup import escape

from . import __version__
from .click_options import (EXECUTION, INPUT_NAMES, INTRINSICS, SIZE, SIZE_OR_NONE, HelpSection, build, input_options, named_paths,
                            output_dir, output_file, sectioned_help, stage_options)
from .data import load_dataset
from .data.dataset import unknown_pair_names
from .data.layouts import READERS
from .data.queries import load_references_and_queries
from .data.synthetic import SynthOptions
from .demo import DemoConfig
from .errors import DatasetError, UsageError
from .execution import ExecutorOptions, executor_session
from .importers import SUPERGLUE_RESIZE
from .localization import LocalizeOptions
from .matching import MatchOptions
from .model.validation import ValidateOptions
from .pairs import OverlapPairsOptions, PosePairsOptions, Selection
from .pose_check import PoseCheckOptions
from .retrieval import RetrievalOptions
from .stores.pairs import read_pairs
from .tables import progress_bar

console = Console()


def _given_dataset_options() -> tuple[str | None, tuple[float, ...] | None]:
    """(layout, intrinsics) given before the command."""
    given = click.get_current_context().find_root().obj or {}
    return given.get("layout"), given.get("intrinsics")


def _load_dataset(root: Path):
    return load_dataset(root, *_given_dataset_options())


def _load_datasets(root: Path, queries_root: Path | None):
    """(references from ROOT, queries from --queries, or the references themselves when it is not given)."""
    references = _load_dataset(root)
    return references, _load_dataset(queries_root) if queries_root else references


def _load_inputs(params: dict):
    """(references, queries, pairs) from input_options' options (taken out of ``params``)."""
    roots = [params.pop(k) for k in ("dataset_root", "references_root", "queries_root", "query_intrinsics")]
    references, queries = load_references_and_queries(*roots, *_given_dataset_options())
    return references, queries, read_pairs(params.pop("pairs_path"))


def say(message: str) -> None:
    console.print(message, highlight=False, soft_wrap=True)


def say_lines(lines: list[str]) -> None:
    """A stage summary's lines, as written (no markup: paths may hold brackets)."""
    for line in lines:
        console.print(line, markup=False, highlight=False, soft_wrap=True)


def error_line(message: str) -> None:
    """``error: MESSAGE`` as one line, wrapped by the terminal alone (so a path is never cut), without markup
    (paths may hold brackets)."""
    console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)


def exit_if_nothing_succeeded(noun: str, succeeded: int, failed: dict[str, str], inputs: tuple, pairs_path: Path) -> None:
    """Exit code 1 and one line when every item of a batch failed, so that no script reads the run as done.
    ``inputs`` are the batch's (references, queries, pairs): pairs naming images their dataset lacks are
    the likely cause, named with the pairs file and the near name they meant."""
    if succeeded or not failed:
        return
    references, queries, pair_list = inputs
    unique = list(dict.fromkeys(pair_list))
    unknown = unknown_pair_names(references, queries, unique)
    if unknown:
        why = f"{pairs_path} names images the dataset lacks in {len(unknown)} of {len(unique)} pairs, e.g. {unknown[0]}"
    else:
        reason, n = Counter(failed.values()).most_common(1)[0]
        why = f"the commonest reason ({n}x): {reason}"
    error_line(f"all {len(failed)} {noun} failed: {why}")
    sys.exit(1)


# The top-level help lists the commands in the order a run uses them, then the others alphabetically.
PIPELINE_ORDER = ("dataset", "pairs", "match", "localize", "evaluate")


class NeurhalGroup(click.Group):
    """Bad input and usage errors from the stages are one clear line and exit code 2, never a traceback."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        first = [name for name in PIPELINE_ORDER if name in self.commands]
        return first + sorted(name for name in self.commands if name not in first)

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except (DatasetError, UsageError) as err:
            error_line(str(err))
            sys.exit(2)
        except PermissionError as err:  # a results, pairs or settings file this user may not read or write
            error_line(f"{err.filename}: {err.strerror}" if err.filename else str(err))
            sys.exit(2)


@click.group(cls=NeurhalGroup, context_settings={"help_option_names": ["-h", "--help"]},
             epilog="Workflow: pairs -> match -> localize -> evaluate")
@click.version_option(__version__, prog_name="neurhal-loc")
@click.option("-v", "--verbose", count=True, help="More log output (-v info, -vv debug).")
@click.option("--layout", type=click.Choice(list(READERS), case_sensitive=False), help="Layout of the RGB-D datasets the command reads (default: detected).")
@click.option("--intrinsics", type=INTRINSICS, metavar="FX,FY,CX,CY",
              help="Colour intrinsics overriding the RGB-D datasets' own; depth is then read as registered to "
                   "colour. 7-Scenes needs none: its colour camera (525,525,320,240) is the default, each depth map "
                   "(585 camera) registered to it.")
@click.pass_context
def main(ctx: click.Context, verbose: int, layout: str | None, intrinsics: tuple[float, ...] | None) -> None:
    """neurhal-loc: relocalize low-overlap queries against RGB-D references.

    --layout and --intrinsics go before the command (neurhal-loc --intrinsics 525,525,319.5,239.5 match ...)
    and apply to every RGB-D dataset it reads. Options name a file --output, a folder --output-dir (or
    --output where the folder is the command's one product: demo, train), and a count --NOUN-count."""
    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(message)s", force=True,
                        handlers=[RichHandler(console=Console(stderr=True), show_path=verbose > 1, markup=False)])
    ctx.obj = {"layout": layout, "intrinsics": intrinsics}


@main.group()
def dataset() -> None:
    """Inspect RGB-D datasets, check their ground truth, and make synthetic ones."""


@dataset.command("info")
@click.argument("root", type=click.Path(path_type=Path))
@click.option("--max-frames", type=click.IntRange(min=1), help="Decode only this many frames, evenly spread.")
@click.option("--overlap", "overlap_size", type=SIZE, help="Also histogram the visual overlap of all pairs, at this depth resolution (e.g. 160x120).")
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
def dataset_info(root: Path, max_frames, overlap_size, as_json) -> None:
    """Print what the dataset in ROOT holds and warn about its problems."""
    from .data.inspect import inspect_dataset, overlap_histogram
    from .tables import dataset_report

    ds = _load_dataset(root)
    report = inspect_dataset(ds, max_frames)
    histogram = overlap_histogram(ds, overlap_size) if overlap_size else None
    if as_json:
        click.echo(json.dumps({**asdict(report), **({"overlap_histogram": histogram} if histogram is not None else {})}, indent=1))
        return
    for renderable in dataset_report(report, histogram):
        console.print(renderable, highlight=False, soft_wrap=True)


@dataset.command("synth")
@click.argument("out_dir", type=click.Path(path_type=Path))
@stage_options(SynthOptions)
def dataset_synth(out_dir: Path, **params) -> None:
    """Render a synthetic RGB-D room (7-Scenes layout) into OUT_DIR, a new or empty folder."""
    from .data.synthetic import SyntheticScene, new_scene_folder

    options, start = build(SynthOptions, params), time.perf_counter()
    out_dir = new_scene_folder(out_dir)  # before any rendering: one line for a folder that holds files, or none at all
    with console.status(f"rendering {options.frames} frames at {options.size[0]}x{options.size[1]}"):
        scene = SyntheticScene.generate(options.seed, options.scene_config())
        say(f"wrote {scene.describe()} to {scene.write(out_dir)} in {time.perf_counter() - start:.1f} s")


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
    from .pose_check import check_poses

    options, pair_list = build(PoseCheckOptions, params), read_pairs(pairs_path)
    references, queries = _load_datasets(root, queries_root)
    with console.status(f"checking {len(pair_list)} pairs with {options.matcher}"):
        say_lines(check_poses(references, queries, pair_list, output, options).lines(output))


@main.group()
def pairs() -> None:
    """Write a pairs file ("query reference" per line) for match and localize."""


def pairs_command(kind: str, options_class: type | None, doc: str) -> None:
    """The pairs command KIND: --dataset (and --queries), the frame selection, the kind's options, --output."""

    @pairs.command(kind, help=doc)
    @click.option("--dataset", "dataset_root", required=True, type=click.Path(path_type=Path),
                  help="RGB-D dataset holding the references (and the queries unless --queries is given).")
    @click.option("--queries", "queries_root", type=click.Path(path_type=Path), help="A separate query dataset (any layout).")
    @stage_options(Selection, *[c for c in (options_class,) if c])
    @output_file("Pairs file to write.", required=True)
    def command(dataset_root, queries_root, output, **params) -> None:
        from .pairs import make_pairs
        from .tables import overlap_table

        # usage errors (bad bins) before any data is read
        selection, options = build(Selection, params), build(options_class, params) if options_class else None
        references, queries = _load_dataset(dataset_root), _load_dataset(queries_root) if queries_root else None
        with console.status(f"writing {kind} pairs"):
            summary = make_pairs(kind, references, queries, output, selection, options)
        say_lines(summary.lines(output))
        if summary.bin_counts is not None:
            console.print(overlap_table(options.bins, summary.bin_counts))


for _kind, _options, _doc in (
    ("exhaustive", None, "Every selected query with every selected reference (no self-pairs)."),
    ("poses", PosePairsOptions, "For queries with a pose prior: the nearest references by camera centre within an axis-angle limit."),
    ("retrieval", RetrievalOptions, "Top-k references per query by VLAD over RootSIFT (no downloaded weights)."),
    ("overlap", OverlapPairsOptions, "An evaluation set sampled near-uniformly over ground-truth overlap bins; overlaps go to OUTPUT.overlap."),
):
    pairs_command(_kind, _options, _doc)


MATCH_HELP = sectioned_help(
    HelpSection("Inputs and output", INPUT_NAMES + ("method", "network_size", "device")),
    HelpSection("NeurHal", ("weights", "rotation_search"), ("NeurHal",)),
    HelpSection("Local matchers", prefixes=("Local matchers",)),
    EXECUTION,
)


@main.command("match", cls=MATCH_HELP)
@input_options
@output_file("maps.h5 (NeurHal) or matches.h5 (a local matcher); resumed if it exists.", required=True)
@stage_options(MatchOptions, ExecutorOptions)
def match_command(output, **params) -> None:
    """NeurHal correspondence maps (maps.h5), or local-feature matches (matches.h5), for every pair."""
    from .matching import match
    from .model.precision import resolve_precision

    options, executor = build(MatchOptions, params), build(ExecutorOptions, params)  # usage errors before any data is read
    pairs_path = params["pairs_path"]
    references, queries, pair_list = inputs = _load_inputs(params)
    if options.method == "neurhal":
        say(f"NeurHal on {options.device} in {resolve_precision(options.precision, options.device)} (--precision {options.precision})")
    bar, update = progress_bar(console, "match", len(pair_list))
    started = time.perf_counter()
    with executor_session(executor), bar:
        summary = match(references, queries, pair_list, output, options, executor, lambda done, total: update(
            done, total, f"{done / max(time.perf_counter() - started, 1e-9):.2f} pairs/s"))
    say_lines(summary.lines(output))
    exit_if_nothing_succeeded("pairs", summary.done + summary.skipped, summary.failed, inputs, pairs_path)


@main.group("import")
def import_group() -> None:
    """Turn other tools' matches into matches.h5 (hloc layout) for our pairs."""


def import_command(name: str, sources: list, doc: str) -> None:
    """import NAME: the other tool's ``sources`` options (named as importers.import_NAME's parameters), the
    stage inputs, --output and --features."""

    def command(output, features, **params) -> None:
        from . import importers
        from .naming import features_path_for

        references, queries, pair_list = _load_inputs(params)  # what is left in params are the sources
        report = getattr(importers, f"import_{name}")(pairs=pair_list, references=references, queries=queries, output=output,
                                                      features=features or features_path_for(output), **params)
        say_lines([line if i == 0 else f"warning: {line}" for i, line in enumerate(report.lines())])

    for option in reversed([*sources, input_options, output_file("matches.h5 to write.", required=True),
                            click.option("--features", type=click.Path(path_type=Path), help="features.h5 (default: OUTPUT-features.h5).")]):
        command = option(command)
    import_group.command(name, help=doc)(command)


for _name, _sources, _doc in (
    ("superglue", [click.argument("npz_dir", type=click.Path(path_type=Path)),
                   click.option("--resize", type=SIZE_OR_NONE, default=SUPERGLUE_RESIZE, show_default="x".join(map(str, SUPERGLUE_RESIZE)),
                                help="The size match_pairs.py resized images to ('none' if it did not).")],
     "SuperPoint+SuperGlue match_pairs.py outputs (<stem0>_<stem1>_matches.npz) in NPZ_DIR."),
    ("loftr", [click.argument("npy_path", type=click.Path(path_type=Path)),
               click.option("--resize", type=SIZE, help="The size LoFTR saw the images at (default: their own).")],
     "A LoFTR dump (LoFTR_pred_eval.npy from test.py --dump_dir)."),
    ("hloc", [click.option("--hloc-features", required=True, type=click.Path(path_type=Path)),
              click.option("--hloc-matches", required=True, type=click.Path(path_type=Path))],
     "hloc's own features.h5 + matches.h5."),
):
    import_command(_name, _sources, _doc)


LOCALIZE_HELP = sectioned_help(
    HelpSection("Inputs and output", INPUT_NAMES + ("maps", "matches", "features")),
    HelpSection("Estimator", ("estimator", "seed", "fallback")),
    HelpSection("NRE", prefixes=("NRE:",)),  # not the next section's: their help starts "NRE with"
    HelpSection("NRE with --matches", prefixes=("NRE with --matches",)),
    HelpSection("LO-RANSAC", prefixes=("LO-RANSAC",)),
    HelpSection("auto", prefixes=("auto:",)),
    EXECUTION,
)


@main.command("localize", cls=LOCALIZE_HELP)
@input_options
@output_file("results.txt (records in results.txt.jsonl).", required=True)
@stage_options(LocalizeOptions, ExecutorOptions)
def localize_command(output, **params) -> None:
    """Estimate each query's pose; resumes an interrupted run."""
    from .localization import check_options, localize

    options, executor = build(LocalizeOptions, params), build(ExecutorOptions, params)  # usage errors before any data is read
    check_options(options)  # and before the progress bar
    pairs_path = params["pairs_path"]
    references, queries, pair_list = inputs = _load_inputs(params)
    bar, update = progress_bar(console, f"localize ({options.estimator})", None)
    with executor_session(executor), bar:
        summary = localize(references, queries, pair_list, output, options, executor, update)
    say_lines(summary.lines(output))
    exit_if_nothing_succeeded("queries", summary.localized + summary.skipped, summary.failed, inputs, pairs_path)


@main.command("evaluate")
@click.option("--dataset", "dataset_root", required=True, type=click.Path(path_type=Path), help="Dataset with ground-truth poses.")
@click.option("--pairs", "pairs_path", required=True, type=click.Path(path_type=Path),
              help="The pairs file the results were localized on ('query reference' per line); its overlaps "
                   "(PAIRS.overlap, from pairs overlap) bin the recall, else they are computed from the ground truth.")
@click.option("--results", multiple=True, required=True, metavar="NAME=results.txt", callback=named_paths,
              help="A method's results, as localize writes them (repeatable).")
@click.option("--maps", type=click.Path(path_type=Path), help="maps.h5: also the per-task correspondence-map metrics (the paper's Fig. 3).")
@click.option("--matches", multiple=True, metavar="NAME=matches.h5", callback=named_paths,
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
@click.option("--dataset", "dataset_root", type=click.Path(path_type=Path), required=True,
              help="RGB-D dataset holding REFERENCE (and QUERY unless --queries is given), as given to match.")
@click.option("--queries", "queries_root", type=click.Path(path_type=Path),
              help="A separate query dataset holding QUERY, as given to match.")
@click.option("--keypoints", help="Comma-separated keypoint indices (default: three peaked ones).")
@output_file("PNG to write.", default=Path("pair.png"), show_default=True)
def maps_show(maps_path, query, reference, dataset_root, queries_root, keypoints, output) -> None:
    """Render the qualitative figure of pair QUERY REFERENCE (PNG)."""
    from .plots import pair_figure
    from .stores.maps import MapsReader

    refs, qds = _load_datasets(dataset_root, queries_root)
    with MapsReader(maps_path) as reader:
        pm = reader.read(query, reference)
    chosen = _keypoint_indices(keypoints, len(pm.keypoints), maps_path, (query, reference)) if keypoints else None
    say(f"wrote {pair_figure(pm, refs[reference], qds[query], output, chosen)}")


def _keypoint_indices(text: str, count: int, maps_path: Path, pair: tuple[str, str]) -> list[int]:
    """--keypoints as indices into the pair's keypoints; anything else is one line saying how many there are."""
    parts = [part.strip() for part in text.split(",")]
    bad = next((part for part in parts if not (part.isascii() and part.isdigit()) or int(part) >= count), None)
    if bad is not None:
        valid = f"0 to {count - 1}" if count else "none"
        raise DatasetError(maps_path, f"pair {pair[0]} {pair[1]} has {count} keypoints (indices {valid}): "
                           f"--keypoints {bad!r} is not one of them")
    return [int(part) for part in parts]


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
    from .train.loop import TrainingStopped, resolve_device, train

    config = load_config(config_path)
    device = resolve_device(config.device)
    say(f"training on {device} in {resolve_precision(config.precision, device)} (precision {config.precision!r})")
    bar, update = progress_bar(console, "train", config.optim.epochs * config.optim.steps_per_epoch)
    try:
        with bar:
            best = train(config, output, resume=resume, progress=lambda row: update(row["step"] + 1, info=(
                f"epoch {row['epoch']:.2f}  loss {row['loss']:.3f}  lr {row['lr']:.2e}  {1 / max(row['seconds'], 1e-9):.2f} steps/s")))
    except TrainingStopped as stopped:  # checkpointed, not finished: a scheduler must be able to tell
        say(f"training {stopped}")
        sys.exit(128 + stopped.signum)
    say(f"best checkpoint: {best}")


@main.group()
def model() -> None:
    """The NeurHal network."""


@model.command("params")
@click.option("--dim", type=click.IntRange(min=1), help="Attention width (default: the paper's configuration).")
@click.option("--cross-layers", type=click.IntRange(min=1), help="k, cross-attention layers to the target (default: the paper's).")
def model_params(dim: int | None, cross_layers: int | None) -> None:
    """Print the parameter count per block (the paper's configuration by default: 11.7 M)."""
    from .model.paper import PaperConfig, PaperNeurHal
    from .tables import parameter_table

    config = PaperConfig(**{k: v for k, v in (("dim", dim), ("cross_layers", cross_layers)) if v is not None})
    if config.dim % config.heads:  # the attention splits its width over the heads
        raise click.BadParameter(f"{config.dim} is not a multiple of the {config.heads} attention heads", param_hint="--dim")
    console.print(parameter_table(PaperNeurHal(config).parameter_counts(),
                                  f"NeurHal parameters (dim {config.dim}, k = {config.cross_layers})"))


@model.command("validate")
@click.argument("datasets", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--weights", type=click.Path(path_type=Path), help="Checkpoint (default: the shipped weights).")
@output_file("Write the figures as JSON here.")
@stage_options(ValidateOptions)
def model_validate(datasets, weights, output, **params) -> None:
    """Per-task NRE and argmax error of a checkpoint on DATASETS (the paper's Fig. 3 figures)."""
    from .model.validation import validate_checkpoint
    from .tables import validation_tables

    o = build(ValidateOptions, params)
    with console.status(f"validating on {len(datasets)} dataset(s)"):
        results = validate_checkpoint(weights, {str(root): _load_dataset(root) for root in datasets}, o, output)
    for root, res in results["datasets"].items():
        for table in validation_tables(res, f"{root}: {res['pairs']} pairs, overlap {o.overlap[0]:.2f}-{o.overlap[1]:.2f}, "
                                            f"at {'x'.join(map(str, res['image_size']))} ({results['precision']})"):
            console.print(table)


if __name__ == "__main__":
    main()
