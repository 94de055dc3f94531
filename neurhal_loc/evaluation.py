"""Pose-estimation metrics of the paper: recall of correct poses among pairs with overlap between
2% and x% (Fig. 5 and 7), per overlap bin, median errors, and the worst-25% analysis (Fig. 14);
written as per_query.csv, metrics.json, PNG plots and report.md."""

from __future__ import annotations

import csv
import io
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .data.dataset import Dataset
from .errors import DatasetError
from .estimators import ESTIMATORS, estimator_class
from .geometry import pose_errors
from .stores.pairs import group_by_query
from .naming import overlap_path, records_path, settings_path
from .covisibility import DEFAULT_BINS, frame_overlaps
from .stores.pairs import read_overlaps
from .stores.atomic import write_text_atomic
from .stores.results import read_results

logger = logging.getLogger(__name__)

# (metres, degrees): the paper's three and two finer ones for room-scale scenes.
THRESHOLDS = ((1.5, 20.0), (1.0, 15.0), (0.5, 10.0), (0.25, 5.0), (0.10, 2.0))
MIN_OVERLAP = 0.02
CURVE_X = tuple(np.round(np.arange(0.05, 0.801, 0.05), 2))
WORST_RANGE = (0.02, 0.05)
# The worst-quarter table needs this many pairs in a quarter: on 2-4 pairs it says nothing (every recall 0 or 100%).
MIN_WORST_PAIRS = 5


def threshold_name(t: tuple[float, float]) -> str:
    return f"{t[0]:g}m_{t[1]:g}deg"


@dataclass
class QueryRow:
    query: str
    references: list[str]
    overlap: float
    rot_err_deg: float
    trans_err_m: float
    localized: bool
    method: str


def query_overlaps(dataset: Dataset, pairs_path: Path, groups) -> dict[str, float]:
    """Each query's overlap with its first reference: from PAIRS.overlap, else computed from ground truth."""
    path = overlap_path(pairs_path)
    if path.is_file():
        by_pair = read_overlaps(path)
        return {q: by_pair.get((q, refs[0]), float("nan")) for q, refs in groups.items()}
    out = {}
    for q, refs in groups.items():
        out[q] = float(frame_overlaps([dataset[q]], [dataset[refs[0]]])[0, 0])
    return out


def evaluate_methods(dataset: Dataset, pairs: list[tuple[str, str]], pairs_path: Path, results: dict[str, Path]) -> list[QueryRow]:
    """One row per (method, query of the pairs file); a query without a pose has infinite error."""
    groups = group_by_query(pairs)
    for q in groups:
        if q not in dataset or not dataset[q].has_pose:
            raise DatasetError(dataset.root, f"query {q} has no ground-truth pose in the dataset")
    overlaps = query_overlaps(dataset, pairs_path, groups)
    rows = []
    for method, path in results.items():
        poses = read_results(path)
        if not poses:  # scored 0 on every query: say so, an empty file is more often a mistake than a result
            logger.warning("%s: results file holds no pose: method %s is scored 0 on all %d queries", path, method,
                           len(groups))
        elif not any(q in groups for q in poses):  # another dataset's or another pairs file's results
            example = next(iter(poses))
            raise DatasetError(path, f"none of its {len(poses)} poses is for a query of {pairs_path} (it has "
                               f"{example}; the pairs have {next(iter(groups))}): results of other pairs or another dataset?")
        priors = prior_queries(path)
        runs = [(method, {q: p for q, p in poses.items() if q not in priors})]
        if priors:  # fallback poses never count silently: the method without them, and beside it with them
            runs.append((f"{method} {WITH_PRIORS}", poses))
        rows += [row for name, kept in runs for row in _rows(dataset, groups, overlaps, kept, name)]
    return rows


WITH_PRIORS = "+prior poses"


def prior_queries(results: Path) -> set[str]:
    """Queries whose pose in ``results`` is a fallback (localize --fallback reference-pose), from its records."""
    path = records_path(results)
    if not path.is_file():
        return set()
    priors = set()
    for line in path.read_text(errors="replace").splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict) and rec.get("status") == "prior":
            priors.add(str(rec.get("query")))
    return priors


def _rows(dataset: Dataset, groups, overlaps: dict, poses: dict, method: str) -> list[QueryRow]:
    rows = []
    for q, refs in groups.items():
        if q in poses:
            rot, trans = pose_errors(poses[q], dataset[q].cam_from_world)
            rows.append(QueryRow(q, refs, overlaps[q], rot, trans, True, method))
        else:
            rows.append(QueryRow(q, refs, overlaps[q], float("inf"), float("inf"), False, method))
    return rows


def _correct(rows: list[QueryRow], t) -> np.ndarray:
    return np.array([r.trans_err_m <= t[0] and r.rot_err_deg <= t[1] for r in rows], bool)


def compute_metrics(rows: list[QueryRow], bins=DEFAULT_BINS) -> dict:
    methods = list(dict.fromkeys(r.method for r in rows))
    out: dict = {"thresholds": [list(t) for t in THRESHOLDS], "curve_x": list(CURVE_X), "bins": list(bins), "methods": {},
                 "max_overlap": max((r.overlap for r in rows), default=None)}
    for m in methods:
        mrows = [r for r in rows if r.method == m]
        ov = np.array([r.overlap for r in mrows])
        entry: dict = {"queries": len(mrows), "localized": int(sum(r.localized for r in mrows))}
        for t in THRESHOLDS:
            ok = _correct(mrows, t)
            name = threshold_name(t)
            curve = []
            for x in CURVE_X:
                sel = (ov >= MIN_OVERLAP) & (ov <= x)
                curve.append(float(100 * ok[sel].mean()) if sel.any() else None)
            per_bin = []
            for lo, hi in zip(bins[:-1], bins[1:]):
                sel = (ov >= lo) & (ov < hi)
                per_bin.append({"from": lo, "to": hi, "pairs": int(sel.sum()),
                                "recall": float(100 * ok[sel].mean()) if sel.any() else None})
            entry[name] = {"recall_all": float(100 * ok.mean()) if len(ok) else None, "curve": curve, "bins": per_bin}
        rot = np.array([r.rot_err_deg for r in mrows])
        trans = np.array([r.trans_err_m for r in mrows])
        # failures count as infinite; a median that lands on one is None (more than half the queries failed)
        entry["median_rot_err_deg"] = _finite_or_none(np.median(rot)) if len(rot) else None
        entry["median_trans_err_m"] = _finite_or_none(np.median(trans)) if len(trans) else None
        out["methods"][m] = entry
    out["worst_25"] = worst_quarter(rows, methods)
    return out


def _finite_or_none(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def reported_settings(estimator: str | None) -> tuple[str, ...]:
    """The settings a report names beside a method of this estimator (none for one this install does not know)."""
    return estimator_class(estimator).reported if estimator in ESTIMATORS else ()


def results_sources(dataset: Dataset, pairs_path: Path, results: dict[str, Path], maps: Path | None) -> dict:
    """What made the report: the dataset, the pairs, and per method its results file and, from the file's settings
    (written by localize beside it), the estimator, the weights of its maps and the thresholds it ran with."""
    methods = {}
    for name, path in results.items():
        entry: dict = {"results": str(path)}
        settings = settings_path(path)
        if settings.is_file():
            try:
                recorded = json.loads(settings.read_text())
            except (OSError, ValueError):
                recorded = None
            if not isinstance(recorded, dict):  # unreadable, or not what localize writes: it names no settings
                recorded = {}
            told = ("estimator", "maps_weights_id") + reported_settings(recorded.get("estimator"))
            entry.update({k: recorded[k] for k in told if recorded.get(k) is not None})
        methods[name] = entry
    return {"dataset": str(dataset.root), "pairs": str(pairs_path), "maps": None if maps is None else str(maps),
            "methods": methods}


def worst_quarter(rows: list[QueryRow], methods: list[str], overlap_range=WORST_RANGE, t=THRESHOLDS[0]) -> dict:
    """Fig. 14: for each method, its worst 25% of pairs with overlap in range (by error normalised
    by the threshold), and every method's recall on that subset."""
    by = {m: {r.query: r for r in rows if r.method == m and overlap_range[0] <= r.overlap <= overlap_range[1]} for m in methods}
    common = set.intersection(*(set(v) for v in by.values())) if by else set()
    out = {"overlap_range": list(overlap_range), "threshold": list(t), "pairs": len(common), "subsets": {}}
    if not common:
        return out
    for m in methods:
        score = {q: max(by[m][q].trans_err_m / t[0], by[m][q].rot_err_deg / t[1]) for q in common}
        worst = sorted(common, key=lambda q: (score[q], q), reverse=True)[: max(1, len(common) // 4)]
        out["subsets"][m] = {other: float(100 * _correct([by[other][q] for q in worst], t).mean()) for other in methods}
    return out


def write_per_query(rows: list[QueryRow], path: Path) -> None:
    buffer = io.StringIO()
    w = csv.writer(buffer)
    w.writerow(["query", "references", "overlap", "rot_err_deg", "trans_err_m", "localized", "method"])
    for r in rows:
        w.writerow([r.query, " ".join(r.references), f"{r.overlap:.4f}", f"{r.rot_err_deg:.4f}", f"{r.trans_err_m:.4f}",
                    int(r.localized), r.method])
    write_text_atomic(path, buffer.getvalue())


def plot_curves(metrics: dict, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    x = np.array(metrics["curve_x"])
    # the curve stops where the pairs stop: past the largest overlap it is flat and says nothing
    top = metrics.get("max_overlap")
    shown = x <= (x[x >= top].min() if top is not None and (x >= top).any() else x.max())
    styles = list(zip(("o", "s", "^", "D", "v", "P", "X", "*"), ("-", "--", "-.", ":") * 2))
    for t in THRESHOLDS:
        name = threshold_name(t)
        fig, ax = plt.subplots(figsize=(5.5, 4.2))
        for i, (m, entry) in enumerate(metrics["methods"].items()):
            y = np.array([np.nan if v is None else v for v in entry[name]["curve"]])
            marker, line = styles[i % len(styles)]
            # methods whose curves coincide stay visible: each its own marker and line style, hollow markers
            ax.plot(x[shown], y[shown], marker=marker, linestyle=line, ms=5, mfc="none", label=m)
        ax.set_xlabel("maximum visual overlap x (pairs with overlap 2%..x)")
        ax.set_ylabel("correct poses (%)")
        ax.set_title(f"t < {t[0]:g} m, R < {t[1]:g} deg")
        ax.set_ylim(0, 102)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.18), ncol=3, frameon=False)  # below the axes
        fig.tight_layout()
        path = out_dir / f"recall_{name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def _report_header(source: dict | None) -> list[str]:
    if not source:
        return []
    lines = [f"Dataset `{source['dataset']}`, pairs `{source['pairs']}`"
             + (f", maps `{source['maps']}`." if source.get("maps") else "."), ""]
    for name, entry in source["methods"].items():
        told = ", ".join(f"{k} {v}" for k, v in entry.items() if k != "results")
        lines.append(f"- {name}: `{entry['results']}`" + (f" ({told})" if told else ""))
    return lines + [""]


def _previous_methods(metrics_path: Path) -> set[str]:
    """The methods of the report a folder already holds (none if it holds none, or one that cannot be read)."""
    try:
        return set(json.loads(metrics_path.read_text()).get("methods", {}))
    except (OSError, ValueError, AttributeError):
        return set()


def _md(name: str) -> str:
    """A method's name in a table cell: its pipes escaped (a name is the user's, "a|b" would split the row)."""
    return name.replace("|", "\\|")


def _number(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def write_report(metrics: dict, plots: list[Path], out_dir: Path) -> Path:
    lines = ["# Localization report", ""] + _report_header(metrics.get("source"))
    lines += ["| method | queries | localized | " + " | ".join(f"{t[0]:g} m, {t[1]:g} deg" for t in THRESHOLDS)
              + " | median R (deg) | median t (m) |",
              "|---|---|---|" + "---|" * len(THRESHOLDS) + "---|---|"]
    for m, e in metrics["methods"].items():
        recalls = " | ".join(f"{e[threshold_name(t)]['recall_all']:.1f}%" for t in THRESHOLDS)
        lines.append(f"| {_md(m)} | {e['queries']} | {e['localized']} | {recalls} | {_number(e['median_rot_err_deg'], 2)} | "
                     f"{_number(e['median_trans_err_m'], 3)} |")
    name = threshold_name(THRESHOLDS[0])
    lines += ["", f"Recall at {THRESHOLDS[0][0]:g} m, {THRESHOLDS[0][1]:g} deg by overlap bin:", ""]
    bins = metrics["bins"]
    lines += ["| method | " + " | ".join(f"{lo:.2f}-{hi:.2f}" for lo, hi in zip(bins[:-1], bins[1:])) + " |",
              "|---|" + "---|" * (len(bins) - 1)]
    for m, e in metrics["methods"].items():
        cells = [("-" if b["recall"] is None else f"{b['recall']:.0f}% ({b['pairs']})") for b in e[name]["bins"]]
        lines.append(f"| {_md(m)} | " + " | ".join(cells) + " |")
    wq = metrics["worst_25"]
    if wq["subsets"] and wq["pairs"] // 4 < MIN_WORST_PAIRS:
        lines += ["", f"Worst 25% of each method's pairs with overlap {wq['overlap_range'][0]:.2f}-"
                  f"{wq['overlap_range'][1]:.2f}: not shown, {wq['pairs']} pairs there (a quarter needs {MIN_WORST_PAIRS})."]
    elif wq["subsets"]:
        methods = list(wq["subsets"])
        lines += ["", f"Worst 25% of each method's pairs with overlap {wq['overlap_range'][0]:.2f}-{wq['overlap_range'][1]:.2f} "
                  f"({wq['pairs']} pairs): recall of every method on that subset", "",
                  "| worst of \\ recall of | " + " | ".join(map(_md, methods)) + " |", "|---|" + "---|" * len(methods)]
        for m in methods:
            lines.append(f"| {_md(m)} | " + " | ".join(f"{wq['subsets'][m][o]:.0f}%" for o in methods) + " |")
    hal = metrics.get("hallucination")
    if hal and hal["tasks"]:
        lines += ["", f"Correspondence maps on {hal['pairs']} pairs (the paper's Fig. 3): NRE at the true correspondent "
                  "and argmax error, per task", "",
                  "| task | keypoints | NRE mean | NRE median | uniform ln\\|Omega\\| | argmax error mean / median (px) | random (px) |",
                  "|---|---|---|---|---|---|---|"]
        outpainted = hal.get("outpainted_maps", {})
        for tasks, suffix in ((hal["tasks"], ""), (outpainted.get("tasks", {}), ", outpainted maps")):
            for task in ("identified", "inpainted", "outpainted"):
                t = tasks.get(task)
                if t:
                    lines.append(f"| {task}{suffix} | {t['keypoints']} | {t['nre_mean']:.2f} | {t['nre_median']:.2f} | "
                                 f"{t['uniform_nre']:.2f} | {t['argmax_px_mean']:.1f} / {t['argmax_px_median']:.1f} | "
                                 f"{t['random_px_mean']:.1f} |")
        if outpainted.get("tasks"):
            lines += ["", f"Outpainted maps: each map's uniform part replaced by where the pair's motion (a homography "
                      f"fitted to its confident peaks, on {outpainted['fitted_pairs']} of the {hal['pairs']} pairs) "
                      "puts the keypoint; the pose estimators read the maps as stored."]
    matchers = metrics.get("matcher_correspondences")
    if matchers:
        right = next(iter(matchers.values()))["right_px"]
        lines += ["", "Local matchers on the same pairs, per task of the reference keypoints: share matched, median "
                  f"error of the matches (px) and share of them within {right:g} px of where the keypoint's 3D point "
                  "projects (for an inpainted keypoint that pixel shows the occluder; an outpainted one has no such "
                  "pixel, so its matches are all wrong)", "",
                  "| matcher | task | keypoints | matched | median error (px) | right |", "|---|---|---|---|---|---|"]
        for name, m in matchers.items():
            for task, t in m["tasks"].items():
                if t["keypoints"]:
                    share = "-" if t["matched_share"] is None else f"{100 * t['matched_share']:.1f}%"
                    med = "-" if t["error_px_median"] is None else f"{t['error_px_median']:.1f}"
                    ok = "-" if t["right_share"] is None else f"{100 * t['right_share']:.0f}%"
                    lines.append(f"| {_md(name)} | {task} | {t['keypoints']} | {share} | {med} | {ok} |")
    lines += [""] + [f"![{p.stem}]({p.name})" for p in plots]
    path = out_dir / "report.md"
    return write_text_atomic(path, "\n".join(lines) + "\n")


def hallucination_metrics(dataset: Dataset, pairs: list[tuple[str, str]], maps: Path) -> dict:
    """The paper's Fig. 3 on stored maps: per task (identified / inpainted / outpainted, from the
    ground-truth covisibility), the NRE at the true correspondent against ln|Omega|, and the argmax
    error (query pixels) against a random prediction's; the same for the maps with their uniform part
    outpainted by the pair's own motion (model/outpainting.py) under "outpainted_maps", with the number
    of pairs whose maps gave a fit. Pairs whose query has no depth are skipped."""
    import torch

    from .covisibility import label_keypoints
    from .geometry import relative_pose, warp
    from .model.metrics import MapStatistics
    from .model.outpainting import outpainted_log_maps
    from .model.plane import store_plane
    from .stores.maps import MapsReader

    stats = outpainted_stats = None
    used = fitted = 0
    with MapsReader(maps) as reader:
        plane = store_plane(reader.attrs)
        stride = plane.stride
        missing = sum((q, r) not in reader for q, r in pairs)
        if missing:  # the figures are over fewer pairs than the poses': say so
            logger.warning("%s holds the maps of %d of the %d pairs: the map metrics are over those", maps,
                           len(pairs) - missing, len(pairs))
        for q, r in pairs:
            if (q, r) not in reader or q not in dataset or not dataset[q].has_depth:
                continue
            try:
                pm = reader.read(q, r)
            except DatasetError as err:  # a damaged pair is reported and left out of the figures
                logger.warning("%s", err)
                continue
            ref, query = dataset[r], dataset[q]
            T = relative_pose(query.cam_from_world, ref.cam_from_world)
            kps = pm.keypoints.astype(np.float64)
            uv, z = warp(kps, pm.depth.astype(np.float64), ref.K, query.K, T)
            cells = uv @ pm.K_C[:2, :2].T + pm.K_C[:2, 2]
            cells[~(z > 1e-6)] = np.nan
            # labels at the reference's own resolution: keypoints sit on its pixels
            ix = np.clip(np.rint(kps[:, 0]), 0, ref.image_size[0] - 1)
            iy = np.clip(np.rint(kps[:, 1]), 0, ref.image_size[1] - 1)
            labels = label_keypoints(np.stack([ix, iy], 1), ref.load_depth(), ref.K, query.load_depth(ref.image_size),
                                     query.intrinsics(ref.image_size), T)
            if stats is None:
                stats = MapStatistics(plane, pixel_scale=(1.0 / pm.K_C[0, 0]) / stride)
                outpainted_stats = MapStatistics(plane, pixel_scale=stats.pixel_scale)
            to = lambda a: torch.from_numpy(np.ascontiguousarray(a))[None]  # noqa: E731
            truth = to(cells.astype(np.float32)), to(labels.astype(np.int64)), torch.ones(1, len(kps), dtype=torch.bool)
            log_maps = to(-pm.dense_nll())
            stats.add(log_maps, *truth)
            outpainted, H = outpainted_log_maps(log_maps[0], torch.from_numpy(kps.astype(np.float32)), plane)
            outpainted_stats.add(outpainted[None], *truth)
            used += 1
            fitted += H is not None
    return {"pairs": used, "pairs_without_maps": missing, "tasks": stats.summary() if stats else {},
            "outpainted_maps": {"fitted_pairs": fitted, "tasks": outpainted_stats.summary() if outpainted_stats else {}}}


MATCH_RIGHT_PX = 8.0  # a local match within this many query pixels of the true correspondent is right


def matcher_correspondence_metrics(dataset: Dataset, pairs: list[tuple[str, str]], matches: Path,
                                   features: Path) -> dict:
    """The argmax analysis of the paper's Fig. 3 for a local matcher, on the same pairs: per task of
    the reference keypoints (identified / inpainted / outpainted), the share of them matched and
    the matches' error against the projection of the keypoint's 3D point (query pixels; a match
    there is a right 2D-3D constraint even when an occluder is what it shows). An outpainted
    keypoint projects outside the image: a local matcher can only match it wrongly. Pairs
    without matches in the file, or whose query has no depth, are skipped."""
    from .covisibility import Label, label_keypoints
    from .geometry import relative_pose, warp
    from .stores.matches import read_keypoints, read_matches

    counts = {label: 0 for label in Label}
    errors: dict = {label: [] for label in Label}
    used = 0
    for q, r in pairs:
        if q not in dataset or r not in dataset or not dataset[q].has_depth or not dataset[r].has_depth:
            continue
        try:
            kq, kr, _ = read_matches(matches, features, q, r)
            all_kr = read_keypoints(features, r)
        except DatasetError:
            continue  # not matched (a failed pair): nothing to measure
        ref, query = dataset[r], dataset[q]
        T = relative_pose(query.cam_from_world, ref.cam_from_world)
        depth = ref.load_depth()
        # every reference keypoint labelled once, at its pixel; a matched one is looked up by position
        ix = np.clip(np.rint(all_kr[:, 0]), 0, ref.image_size[0] - 1).astype(int)
        iy = np.clip(np.rint(all_kr[:, 1]), 0, ref.image_size[1] - 1).astype(int)
        d = depth[iy, ix]
        valid = np.isfinite(d) & (d > 0)
        labels = np.full(len(all_kr), -1)
        if valid.any():
            labels[valid] = label_keypoints(np.stack([ix, iy], 1)[valid].astype(np.float64), depth, ref.K,
                                            query.load_depth(ref.image_size), query.intrinsics(ref.image_size), T)
        for label in Label:
            counts[label] += int((labels == label).sum())
        row = {tuple(p): i for i, p in enumerate(all_kr)}
        matched = np.array([row[tuple(p)] for p in kr], int).reshape(-1)  # each match's reference keypoint
        keep = valid[matched]
        matched, kq = matched[keep], kq[keep]
        if len(matched):
            uv, z = warp(all_kr[matched].astype(np.float64), d[matched], ref.K, query.K, T)
            err = np.linalg.norm(uv - kq, axis=1)
            err[~(z > 1e-6)] = np.inf  # behind the query camera: no correspondent at all
            for label in Label:
                errors[label].append(err[labels[matched] == label])
        used += 1
    tasks = {}
    for label in Label:
        err = np.concatenate(errors[label]) if errors[label] else np.zeros(0)
        tasks[label.name.lower()] = {
            "keypoints": counts[label],
            "matched": int(err.size),
            "matched_share": float(err.size / counts[label]) if counts[label] else None,
            "error_px_median": float(np.median(err)) if err.size else None,
            "right_share": float((err <= MATCH_RIGHT_PX).mean()) if err.size else None,
        }
    return {"pairs": used, "right_px": MATCH_RIGHT_PX, "tasks": tasks}


@dataclass(frozen=True)
class EvaluateOptions:
    maps: Path | None = None  # maps.h5: also the per-task correspondence-map metrics (the paper's Fig. 3)
    matches: dict[str, Path] = field(default_factory=dict)  # name -> a local matcher's matches.h5 (features beside)


def evaluate(dataset: Dataset, pairs_path: str | Path, results: dict[str, Path], output_dir: str | Path,
             options: EvaluateOptions = EvaluateOptions()) -> dict:
    """The evaluate stage: every method's ``results`` on the pairs of ``pairs_path``, side by side, into
    the report folder ``output_dir`` (report.md, metrics.json, plots); returns the metrics."""
    from .naming import features_path_for
    from .stores.hdf5 import open_hdf5
    from .stores.pairs import read_pairs

    matchers = {name: (Path(path), features_path_for(path)) for name, path in options.matches.items()}
    for name, files in matchers.items():
        for needed in files:
            with open_hdf5(needed, f"the matches of {name}"):  # missing, unreadable or not HDF5: one line, before any work
                pass
    return run_evaluation(dataset, read_pairs(pairs_path), Path(pairs_path), results, Path(output_dir), options.maps, matchers)


def run_evaluation(dataset: Dataset, pairs: list[tuple[str, str]], pairs_path: Path, results: dict[str, Path], out_dir: Path,
                   maps: Path | None = None, matches: dict[str, tuple[Path, Path]] | None = None) -> dict:
    """``matches``: method name -> (matches.h5, features.h5) of local matchers, for their per-task
    correspondence metrics beside NeurHal's maps."""
    from .stores.lock import OutputLock

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    lock = OutputLock(out_dir / "report")  # one evaluate per folder: two would interleave their files
    try:
        return _evaluate_into(dataset, pairs, Path(pairs_path), results, out_dir, maps, matches)
    finally:
        lock.release()


def _evaluate_into(dataset, pairs, pairs_path: Path, results, out_dir: Path, maps, matches) -> dict:
    previous = _previous_methods(out_dir / "metrics.json")
    if previous and not previous <= set(results):  # a rerun that drops methods of the report it replaces says so
        logger.warning("%s held the report of %s; it is replaced by this one's (%s)", out_dir, ", ".join(sorted(previous)),
                       ", ".join(results))
    rows = evaluate_methods(dataset, pairs, Path(pairs_path), results)
    metrics = compute_metrics(rows)
    metrics["source"] = results_sources(dataset, Path(pairs_path), results, maps)
    if maps is not None:
        metrics["hallucination"] = hallucination_metrics(dataset, pairs, Path(maps))
    if matches:
        metrics["matcher_correspondences"] = {name: matcher_correspondence_metrics(dataset, pairs, Path(m), Path(f))
                                              for name, (m, f) in matches.items()}
    write_per_query(rows, out_dir / "per_query.csv")
    write_text_atomic(out_dir / "metrics.json", json.dumps(metrics, indent=1))
    plots = plot_curves(metrics, out_dir)
    write_report(metrics, plots, out_dir)
    return metrics
