"""The demo: a synthetic scene (or the user's dataset) through every stage, NeurHal against SIFT
and the identity baseline, with a report and a qualitative figure. Each stage resumes, so a rerun
only does what is missing."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from .data import load_dataset
from .data.synthetic import SceneConfig, render_scene
from .errors import OtherSettingsError
from .localization import LocalizeOptions, localize
from .matching import MatchOptions, match_pairs, match_pairs_local
from .model.precision import resolve_precision
from .naming import features_path_for
from .matchers import MatcherSpec
from .pairs import overlap_bin_pairs, overlap_frame_step
from .stores.pairs import read_pairs, write_pairs
from .options import setting

DEMO_BINS = (0.02, 0.1, 0.2, 0.3, 0.4, 0.5)  # the low-overlap range where hallucination matters
MATCHER_NAMES = {"sift": "SIFT", "xfeat": "XFeat", "disk-lightglue": "DISK+LightGlue"}


@dataclass(frozen=True)
class DemoConfig:
    frames: int = setting(40, "Synthetic scene frames.", low=2)
    size: tuple[int, int] = setting((320, 240), "Synthetic scene resolution.", kind="size")
    pair_count: int = setting(30, "Query/reference pairs to sample.", low=1)
    seed: int = 0
    p3p_iterations: int = 2000


def run_demo(out: Path, dataset: Path | None = None, weights: Path | None = None, config: DemoConfig | None = None,
             say: Callable[[str], None] = print, layout: str | None = None, intrinsics=None) -> dict:
    """Every stage on ``dataset`` (read with ``layout`` and ``intrinsics`` when given), or on a synthetic
    scene rendered into OUT/scene."""
    config = config or DemoConfig()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if dataset is None:
        dataset = out / "scene"
        if not (dataset / "scene.json").is_file():
            say(f"rendering a synthetic scene ({config.frames} frames, {config.size[0]}x{config.size[1]}) into {dataset}")
            render_scene(dataset, config.seed, SceneConfig(frames=config.frames, width=config.size[0], height=config.size[1]))
    ds = load_dataset(dataset, layout, intrinsics)
    pairs_path = out / "pairs.txt"
    if not pairs_path.exists():
        say(f"sampling {config.pair_count} pairs with overlap {DEMO_BINS[0]:.0%}-{DEMO_BINS[-1]:.0%}")
        frames = ds.frames[::overlap_frame_step(len(ds.frames))]  # a user's long sequence: a manageable share
        pairs, overlaps = overlap_bin_pairs(frames, frames, config.pair_count, DEMO_BINS, config.seed)
        write_pairs(pairs_path, pairs, overlaps)
    return compare_methods(ds, out, pairs_path, weights, ("sift",), config.p3p_iterations, say)


def compare_methods(ds, out: Path, pairs_path: Path, weights: Path | None = None, matchers: tuple[str, ...] = ("sift",),
                    p3p_iterations: int = 5000, say: Callable[[str], None] = print) -> dict:
    """NeurHal (NRE and LO-RANSAC on its argmax), the local ``matchers`` (LO-RANSAC), NRE over NeurHal's
    maps and one matcher's matches (XFeat if given, else the last) and ``auto`` on both, and the identity
    pose on one pairs file, then the evaluation; every stage resumes."""
    try:
        return _compare_methods(ds, Path(out), pairs_path, weights, matchers, p3p_iterations, say)
    except OtherSettingsError as err:  # the user chose none of these settings: "the same settings" is no advice
        raise OtherSettingsError(err.path, err.made_with, f"{out} was made with other settings (another neurhal-loc "
                                 "version, other weights or options, another machine's precision, or it was moved); "
                                 "remove it or give another output folder") from None


def _compare_methods(ds, out: Path, pairs_path: Path, weights: Path | None, matchers: tuple[str, ...],
                     p3p_iterations: int, say: Callable[[str], None]) -> dict:
    from .evaluation import run_evaluation  # plotting libraries: only when the demo runs
    from .plots import pair_figure
    from .stores.maps import MapsReader

    pairs = read_pairs(pairs_path)
    maps = out / "maps.h5"
    precision = resolve_precision("auto", "cpu")
    note = " (native on this CPU: the figures may differ from float32 ones by a query or two)" \
        if precision == "bf16" else ""
    say(f"match: NeurHal maps for {len(pairs)} pairs, on cpu in {precision}{note}")
    say(_done(match_pairs(ds, ds, pairs, maps, MatchOptions(weights=weights)), "pairs"))
    runs = [("NeurHal+NRE", LocalizeOptions("nre", p3p_iterations, maps=maps)),
            ("NeurHal+LO-RANSAC", LocalizeOptions("lo-ransac", maps=maps))]
    matcher_files = {}
    for name in matchers:
        say(f"match: {MATCHER_NAMES[name]} for {len(pairs)} pairs")
        matches = out / f"matches-{name}.h5"
        say(_done(match_pairs_local(ds, ds, pairs, matches, _local_matcher(name)), "pairs"))
        runs.append((f"{MATCHER_NAMES[name]}+LO-RANSAC", LocalizeOptions("lo-ransac", matches=matches)))
        matcher_files[MATCHER_NAMES[name]] = (matches, features_path_for(matches))
    if matchers:  # the fused estimators beside their parts, on XFeat (whose noise the match maps use) if given
        name = "xfeat" if "xfeat" in matchers else matchers[-1]
        matches = out / f"matches-{name}.h5"
        runs += [(f"NeurHal+{MATCHER_NAMES[name]} NRE", LocalizeOptions("nre", p3p_iterations, matches=matches, maps=maps)),
                 (f"auto NeurHal+{MATCHER_NAMES[name]}", LocalizeOptions("auto", p3p_iterations, matches=matches, maps=maps))]
    runs.append(("identity", LocalizeOptions("identity")))
    results = {}
    for name, options in runs:
        say(f"localize: {name}")
        path = out / f"results-{name.lower().replace('+', '-').replace(' ', '-')}.txt"
        summary = localize(ds, ds, pairs, path, options)
        say(_done(summary, "queries") + (f", {summary.localized} posed" if summary.localized + len(summary.failed) else ""))
        results[name] = path
    say("evaluate")
    metrics = run_evaluation(ds, pairs, pairs_path, results, out / "report", maps=maps, matches=matcher_files)
    with MapsReader(maps) as reader:
        q, r = reader.pairs[0]
        figure = pair_figure(reader.read(q, r), ds[r], ds[q], out / "report" / "qualitative.png")
    return {"metrics": metrics, "report": out / "report" / "report.md", "figure": figure, "results": results}


def _done(summary, unit: str) -> str:
    """A stage's progress line: how many it did, in how long, at what rate, and how many were done before."""
    done = getattr(summary, "done", None)
    if done is None:  # localize counts what it posed and what failed
        done = summary.localized + len(summary.failed)
    before = f"; {summary.skipped} done before" if summary.skipped else ""
    if not done:
        return f"  nothing to do{before}"
    return f"  {done} {unit} in {summary.seconds:.1f} s ({done / max(summary.seconds, 1e-9):.2f} a second){before}"


def _local_matcher(name: str):
    return MatcherSpec(name).build()
