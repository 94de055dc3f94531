"""What the commands print, as rich tables: a dataset report, overlap counts, evaluation metrics and
validation figures, and the progress bar. Built from the stages' plain results, so a notebook can show
the same tables."""

from __future__ import annotations

from typing import Sequence

from rich.table import Table


def _fmt(value: float | None, unit: str = "") -> str:
    return "-" if value is None else f"{value:.3g}{unit}"


def dataset_table(report) -> Table:
    """A ``data.inspect.DatasetReport`` as a two-column table."""
    table = Table(title=f"{report.root}", show_header=False, title_justify="left")
    table.add_column(style="bold")
    table.add_column()
    table.add_row("layout", report.layout)
    table.add_row("frames", f"{report.frames} ({report.with_depth} with depth, {report.with_pose} with pose)")
    table.add_row("image size", ", ".join(f"{s} ({n})" for s, n in report.image_sizes.items()))
    table.add_row("depth size", ", ".join(f"{s} ({n})" for s, n in report.depth_sizes.items()) or "-")
    if report.focal_px:
        table.add_row("focal (px)", f"fx {report.focal_px[0]:.1f}, fy {report.focal_px[1]:.1f}")
    if report.camera:
        table.add_row("camera", report.camera)
    table.add_row("depth range", f"{_fmt(report.depth_min_m, ' m')} .. {_fmt(report.depth_max_m, ' m')} "
                                 f"(median {_fmt(report.depth_median_m, ' m')})")
    table.add_row("invalid depth", "-" if report.invalid_depth_share is None else f"{report.invalid_depth_share:.1%}")
    if report.pose_span_m:
        span = " x ".join(f"{v:.2f}" for v in report.pose_span_m)
        table.add_row("pose span", f"{span} m (camera centres), path {report.path_length_m:.2f} m")
    table.add_row("decoded", f"{report.frames_checked} of {report.frames} frames")
    return table


def dataset_report(report, histogram: list[dict] | None = None) -> list:
    """What ``dataset info`` prints: the report's table, the overlap histogram, warnings, problems."""
    from .data.inspect import HISTOGRAM_EDGES

    out: list = [dataset_table(report)]
    if histogram:
        out.append(overlap_table(HISTOGRAM_EDGES, [b["pairs"] for b in histogram], "visual overlap of all pairs"))
    out += [f"[yellow]warning:[/] {w}" for w in report.warnings]
    if report.problems:
        out.append("[bold]problems[/] (count, problem, example files):")
        out += [f"  {n:>5}  {problem}" + "".join(f"\n         {example}" for example in examples) for problem, n, examples in report.problems]
    return out


def overlap_table(edges: Sequence[float], counts: Sequence[int], title: str | None = None) -> Table:
    """Pairs per overlap bin (``edges`` has one more entry than ``counts``)."""
    table = Table(title=title, title_justify="left")
    table.add_column("overlap")
    table.add_column("pairs", justify="right")
    for lo, hi, n in zip(edges[:-1], edges[1:], counts):
        table.add_row(f"{lo:.2f}-{min(hi, 1.0):.2f}", str(int(n)))
    return table


def metrics_table(metrics: dict) -> Table:
    """evaluate's metrics: each method's posed queries and recall at every threshold, over all pairs."""
    from .evaluation import THRESHOLDS, threshold_name

    table = Table(title="correct poses (all pairs)", title_justify="left")
    table.add_column("method", no_wrap=True)
    table.add_column("posed", justify="right", no_wrap=True)
    for t in THRESHOLDS:
        table.add_column(f"{t[0]:g}m {t[1]:g}°", justify="right", no_wrap=True)
    for m, e in metrics["methods"].items():
        table.add_row(m, f"{e['localized']}/{e['queries']}", *(f"{e[threshold_name(t)]['recall_all']:.1f}%" for t in THRESHOLDS))
    return table


def validation_tables(res: dict, title: str) -> list[Table]:
    """``model.validation.validate_on_dataset``'s figures per task: the maps beside the trunk's nearest
    neighbour, then the maps outpainted by the pair's own motion (model/outpainting.py)."""
    outpainted = res.get("outpainted_maps", {})
    tables = [_task_table(res["tasks"], title, res["nearest_neighbour"])]
    if outpainted.get("tasks"):
        tables.append(_task_table(outpainted["tasks"], f"the same maps outpainted by the pair's motion (a fit on "
                                  f"{outpainted['fitted_pairs']} of {res['pairs']} pairs)"))
    return tables


def _task_table(tasks: dict, title: str, nearest: dict | None = None) -> Table:
    table = Table(title=title, title_justify="left")
    columns = ["task", "keypoints", "NRE mean", "NRE median", "uniform ln|Omega|", "argmax err mean / median (px)",
               "random err (px)", "argmax within 1 cell"]
    for col in columns + (["trunk NN within 1 cell"] if nearest is not None else []):
        table.add_column(col, justify="right")
    for task in ("identified", "inpainted", "outpainted"):
        t = tasks.get(task)
        if t:
            row = [task, str(t["keypoints"]), f"{t['nre_mean']:.2f}", f"{t['nre_median']:.2f}", f"{t['uniform_nre']:.2f}",
                   f"{t['argmax_px_mean']:.1f} / {t['argmax_px_median']:.1f}", f"{t['random_px_mean']:.1f}",
                   f"{t['within_cell_share']:.3f}"]
            if nearest is not None:
                nn = nearest.get(task)
                row.append(f"{nn['within_cell_share']:.3f}" if nn else "-")
            table.add_row(*row)
    return table


def parameter_table(counts: dict[str, int], title: str) -> Table:
    table = Table(title=title, title_justify="left")
    table.add_column("block")
    table.add_column("parameters", justify="right")
    for block, n in counts.items():
        table.add_row(block, f"{n / 1e6:.2f} M" if n >= 1e6 else f"{n / 1e3:.0f} K")
    return table


def progress_bar(console, label: str, total: int | None):
    """(a rich progress bar, update(done, total=, info=)) for a stage's progress callback. The bar starts at its
    first update: a stage refused before any work (a usage error) prints its one line, no empty bar before it."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    bar = _StartedOnUpdate(Progress(TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(),
                                    TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                                    console=console))
    task = bar.progress.add_task(label, total=total, info="")
    return bar, lambda done, total=total, info="": bar.update(task, completed=done, total=total, info=info)


class _StartedOnUpdate:
    """A rich Progress used as a context manager whose display starts with its first update, not on entry."""

    def __init__(self, progress):
        self.progress, self.inside, self.started = progress, False, False

    def __enter__(self):
        self.inside = True
        return self

    def update(self, task, **fields) -> None:
        if self.inside and not self.started:
            self.progress.start()
            self.started = True
        self.progress.update(task, **fields)

    def __exit__(self, *exc) -> None:
        self.inside = False
        if self.started:
            self.progress.stop()
