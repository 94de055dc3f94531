"""The pairs stage: which references each query is matched with, written as a pairs file
(stores/pairs.py): exhaustive, by pose prior, and by ground-truth visual overlap bins (evaluation sets)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .covisibility import DEFAULT_BINS, frame_overlaps
from .data.dataset import Dataset
from .data.frame import Frame
from .errors import DatasetError, UsageError
from .geometry import camera_center
from .options import setting
from .stores.pairs import Pair

logger = logging.getLogger(__name__)

# Overlap sampling scores every query against every reference; of a longer sequence, keep every
# n-th frame so that about this many remain (consecutive video frames overlap almost fully anyway).
OVERLAP_MAX_FRAMES = 800


@dataclass(frozen=True)
class Selection:
    """Which frames of the datasets become queries and references, for every pairs command."""

    query_prefix: tuple[str, ...] = setting((), "Keep queries whose name starts with this (repeatable).", kind="multiple")
    reference_prefix: tuple[str, ...] = setting((), "Keep references whose name starts with this (repeatable).", kind="multiple")
    query_list: Path | None = setting(None, "File of query names, one per line.", kind="path")
    reference_list: Path | None = setting(None, "File of reference names, one per line.", kind="path")
    frame_step: int = setting(1, "Keep every n-th selected query and reference (video frames next to each other "
                              "overlap almost fully).", low=1)


@dataclass(frozen=True)
class PosePairsOptions:
    top_k: int = setting(10, "References per query.", low=1)
    max_angle: float = setting(60.0, "Optical-axis angle limit (degrees).", low=0.0)


@dataclass(frozen=True)
class OverlapPairsOptions:
    total: int = setting(2500, "Pairs to sample (each query used once).", low=1)
    bins: tuple[float, ...] = setting(DEFAULT_BINS, "Overlap bin edges.", kind="floats", metavar="EDGES")
    seed: int = setting(0, "Random seed of the sampling.")
    exclude: Path | None = setting(None, "Pairs never to sample: a dataset check-poses report (its inconsistent pairs) "
                                   "or a pairs file.", kind="path")
    max_frame_gap: int | None = setting(None, "Only pairs at most this many frames apart in the dataset's order (a "
                                        "sequence whose tracking drifts on revisits).", low=1)

    def __post_init__(self) -> None:
        if len(self.bins) < 2 or any(b <= a for a, b in zip(self.bins, self.bins[1:])):
            raise UsageError(f"overlap bin edges must be increasing, at least two; got {','.join(map(str, self.bins))}")


def read_name_list(path: Path) -> list[str]:
    """The first word of each line of a name list (blank lines and # comments skipped)."""
    from .data.io import read_text

    if not Path(path).is_file():
        raise DatasetError(path, "missing name list")
    return [line.split()[0] for line in read_text(Path(path)).splitlines() if line.strip() and not line.startswith("#")]


def select_frames(references: Dataset, queries: Dataset, selection: Selection = Selection()) -> tuple[list[Frame], list[Frame]]:
    """(query frames, reference frames) that ``selection`` keeps; an empty side is a DatasetError."""
    s = selection
    qnames = select_names(queries.names, s.query_prefix, read_name_list(s.query_list) if s.query_list else None)
    rnames = select_names(references.names, s.reference_prefix, read_name_list(s.reference_list) if s.reference_list else None)
    if not qnames:
        raise DatasetError(queries.root, "no query left after the prefix/list selection")
    if not rnames:
        raise DatasetError(references.root, "no reference left after the prefix/list selection")
    return [queries[n] for n in qnames[:: s.frame_step]], [references[n] for n in rnames[:: s.frame_step]]


def pairs_beyond_frame_gap(sequence: Dataset, queries: Sequence[Frame], references: Sequence[Frame], gap: int) -> set[Pair]:
    """The (query, reference) pairs more than ``gap`` frames apart in ``sequence``'s order."""
    position = {n: i for i, n in enumerate(sequence.names)}
    return {(q.name, r.name) for q in queries for r in references if abs(position[q.name] - position[r.name]) > gap}


def overlap_exclusions(options: OverlapPairsOptions, sequence: Dataset | None, queries: Sequence[Frame],
                       references: Sequence[Frame]) -> set[Pair]:
    """The pairs ``pairs overlap`` must not sample: those flagged in ``options.exclude``, and those more than
    ``options.max_frame_gap`` frames apart in ``sequence`` (None: queries and references from two datasets)."""
    excluded: set[Pair] = set()
    if options.exclude is not None:
        from .pose_check import read_flagged

        excluded = read_flagged(options.exclude)
    if options.max_frame_gap is not None:
        if sequence is None:
            raise UsageError("--max-frame-gap needs queries and references from one sequence (no --queries)")
        excluded |= pairs_beyond_frame_gap(sequence, queries, references, options.max_frame_gap)
    return excluded


def overlap_frame_step(frames: int) -> int:
    """The smallest step that keeps at most about OVERLAP_MAX_FRAMES of ``frames``."""
    return max(1, -(-frames // OVERLAP_MAX_FRAMES))


def select_names(names: Sequence[str], prefixes: Sequence[str] = (), listed: Sequence[str] | None = None) -> list[str]:
    """Names that start with one of ``prefixes`` (all if none) and, if ``listed`` is given, appear in it."""
    keep = [n for n in names if not prefixes or any(n.startswith(p) for p in prefixes)]
    if listed is not None:
        wanted = set(listed)
        keep = [n for n in keep if n in wanted]
    return keep


def exhaustive_pairs(queries: Sequence[str], references: Sequence[str]) -> list[Pair]:
    """Every query with every reference, without self-pairs."""
    return [(q, r) for q in queries for r in references if q != r]


def pose_pairs(queries: Sequence[Frame], references: Sequence[Frame], top_k: int = 10, max_angle_deg: float = 60.0) -> list[Pair]:
    """For each query with a pose prior, the ``top_k`` references nearest by camera centre whose optical
    axis is within ``max_angle_deg`` of the query's."""
    refs = [r for r in references if r.has_pose]
    if not refs:
        return []
    centres = np.stack([camera_center(r.cam_from_world) for r in refs])
    axes = np.stack([r.cam_from_world[2, :3] for r in refs])  # optical axis in world = third row of R
    pairs = []
    cos_limit = np.cos(np.radians(max_angle_deg))
    for q in queries:
        if not q.has_pose:
            raise DatasetError(q.color_path, "query has no pose prior, which 'pairs poses' needs")
        dist = np.linalg.norm(centres - camera_center(q.cam_from_world), axis=1)
        ok = (axes @ q.cam_from_world[2, :3] >= cos_limit) & np.array([r.name != q.name for r in refs])
        order = [i for i in np.argsort(dist, kind="stable") if ok[i]][:top_k]
        pairs += [(q.name, refs[i].name) for i in order]
    return pairs


def overlap_bin_pairs(
    queries: Sequence[Frame],
    references: Sequence[Frame],
    total: int,
    bins: Sequence[float] = DEFAULT_BINS,
    seed: int = 0,
    overlaps: np.ndarray | None = None,
    exclude: frozenset[Pair] | set[Pair] = frozenset(),
) -> tuple[list[Pair], list[float]]:
    """An evaluation set of up to ``total`` pairs, near-uniform over the overlap ``bins``, each query
    used once, none of the pairs in ``exclude`` (such as those ``dataset check-poses`` flags). Bins are
    filled round-robin so a bin short of pairs leaves room to the others."""
    rng = np.random.default_rng(seed)
    overlaps = frame_overlaps(queries, references) if overlaps is None else overlaps
    qn = [q.name for q in queries]
    rn = [r.name for r in references]
    candidates = []
    for lo, hi in zip(bins[:-1], bins[1:]):
        qi, ri = np.nonzero((overlaps >= lo) & (overlaps < hi))
        keep = np.array([qn[a] != rn[b] and (qn[a], rn[b]) not in exclude for a, b in zip(qi, ri)], bool) if len(qi) else np.zeros(0, bool)
        order = rng.permutation(int(keep.sum()))
        candidates.append(list(zip(qi[keep][order], ri[keep][order])))
    used: set[int] = set()
    chosen: list[tuple[int, int]] = []
    cursors = [0] * len(candidates)
    while len(chosen) < total:
        progressed = False
        for b, cand in enumerate(candidates):
            while cursors[b] < len(cand) and cand[cursors[b]][0] in used:
                cursors[b] += 1
            if cursors[b] < len(cand) and len(chosen) < total:
                a, r = cand[cursors[b]]
                used.add(a)
                chosen.append((a, r))
                progressed = True
        if not progressed:
            break
    pairs = [(qn[a], rn[r]) for a, r in chosen]
    return pairs, [float(overlaps[a, r]) for a, r in chosen]


PAIR_KINDS = ("exhaustive", "poses", "retrieval", "overlap")
OVERLAP_WARN_PAIRS = 1_000_000  # scoring more than this many takes minutes: say how to thin them
# NeurHal match's seconds a pair on 2 CPU cores at 640x480 with the shipped weights and match's defaults
# (benchmarks/bench_match.py, TUM frames: 1.06 s float32, bfloat16 the same), and how it grows with the frame's
# pixels (0.23 s at 384x288, 0.49 s at 480x360: about pixels^1.5).
MATCH_SECONDS_AT_640 = 1.06
MATCH_PIXEL_EXPONENT = 1.5
SHOW_ESTIMATE_ABOVE_S = 120.0


MATCH_NETWORK_HEIGHT = 480  # the shipped weights' network height: frames taller run at it, at their aspect


def match_minutes(pairs: int, frame_size: tuple[int, int]) -> float:
    """About how many minutes NeurHal ``match`` takes for ``pairs`` pairs of ``frame_size`` frames on 2 CPU cores."""
    from .geometry import default_network_size

    w, h = default_network_size(frame_size, None, 8, MATCH_NETWORK_HEIGHT)
    return pairs * MATCH_SECONDS_AT_640 * (w * h / (640 * 480)) ** MATCH_PIXEL_EXPONENT / 60


@dataclass
class PairsSummary:
    """What ``make_pairs`` wrote, for the command line to print."""

    kind: str
    pairs: int
    queries: int
    references: int
    excluded: int = 0  # overlap: pairs never sampled (--exclude, --max-frame-gap)
    wanted: int | None = None  # overlap: the total asked for
    bin_counts: list[int] | None = None  # overlap: pairs written per bin
    frame_size: tuple[int, int] | None = None  # the queries' (width, height), for match's time estimate

    def lines(self, output: Path) -> list[str]:
        from .naming import overlap_path

        if self.kind != "overlap":
            per = f" ({self.queries} queries x {self.references} references)" if self.kind == "exhaustive" else f" for {self.queries} queries"
            return [f"wrote {self.pairs} pairs{per} to {output}", *self.estimate()]
        out = [f"wrote {self.pairs} pairs to {output} (their overlaps to {overlap_path(output)})", *self.estimate()]
        if self.excluded:
            out.insert(0, f"excluded {self.excluded} pairs (flagged by --exclude, or beyond --max-frame-gap)")
        if self.pairs < self.wanted:
            out.append(f"warning: only {self.pairs} of {self.wanted} pairs: the dataset has too few queries with pairs in "
                       "these bins (each query is used once)")
        return out


    def estimate(self) -> list[str]:
        """A line saying what NeurHal match will cost for these pairs, when that is more than a couple of minutes."""
        if self.frame_size is None or match_minutes(self.pairs, self.frame_size) * 60 < SHOW_ESTIMATE_ABOVE_S:
            return []
        hint = " (pass a smaller --total)" if self.kind == "overlap" else ""
        return [f"NeurHal match takes about {match_minutes(self.pairs, self.frame_size):.0f} min for these on 2 CPU cores "
                f"at {self.frame_size[0]}x{self.frame_size[1]}, about {MATCH_SECONDS_AT_640:g} s a 640x480 pair{hint}"]


def make_pairs(kind: str, references: Dataset, queries: Dataset | None, output: str | Path,
               selection: Selection = Selection(), options=None) -> PairsSummary:
    """The pairs stage: write the pairs file ``output`` of ``kind`` (PAIR_KINDS) between the selected frames
    of ``queries`` (None: the references' own frames) and ``references``; ``options`` is the kind's options
    (PosePairsOptions, RetrievalOptions, OverlapPairsOptions; default values when None)."""
    from .data.dataset import require_distinct_names
    from .stores.pairs import check_pairs_output, write_pairs

    if kind not in PAIR_KINDS:
        raise UsageError(f"pairs kind must be one of {', '.join(PAIR_KINDS)}, got {kind!r}")
    check_pairs_output(output)  # before any work: an existing file of another kind is never replaced
    if queries is not None:
        require_distinct_names(references, queries)
    query_frames, reference_frames = select_frames(references, queries or references, selection)
    summary = PairsSummary(kind, 0, len(query_frames), len(reference_frames),
                           frame_size=query_frames[0].image_size if query_frames else None)
    overlaps = None
    if kind == "exhaustive":
        result = exhaustive_pairs([q.name for q in query_frames], [r.name for r in reference_frames])
    elif kind == "poses":
        options = options or PosePairsOptions()
        result = pose_pairs(query_frames, reference_frames, options.top_k, options.max_angle)
    elif kind == "retrieval":
        from .retrieval import RetrievalOptions, retrieval_pairs

        o = options or RetrievalOptions()
        result = retrieval_pairs(query_frames, reference_frames, o.top_k, o.clusters, o.cache, o.seed)
    else:
        o = options or OverlapPairsOptions()
        excluded = overlap_exclusions(o, None if queries is not None else references, query_frames, reference_frames)
        if len(query_frames) * len(reference_frames) > OVERLAP_WARN_PAIRS:
            extra = overlap_frame_step(max(len(query_frames), len(reference_frames)))
            logger.warning("scoring %d x %d pairs takes a while (about 2,000 pairs/s on 2 cores); --frame-step %d would score %d",
                           len(query_frames), len(reference_frames), extra * selection.frame_step,
                           -(-len(query_frames) // extra) * -(-len(reference_frames) // extra))
        result, overlaps = overlap_bin_pairs(query_frames, reference_frames, o.total, o.bins, o.seed, exclude=excluded)
        summary.excluded, summary.wanted = len(excluded), o.total
        summary.bin_counts = np.histogram(overlaps, o.bins)[0].tolist()
    write_pairs(output, result, overlaps)
    summary.pairs = len(result)
    return summary
