"""Pairs files ("query reference" per line, hloc's convention) and the ways to make them:
exhaustive, by pose prior, and by ground-truth visual overlap bins (evaluation sets)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import numpy as np

from .covisibility import covisibility_ratios, load_for_covisibility, overlap_cell, overlap_matrix
from .data.frame import Frame
from .errors import DatasetError
from .geometry import camera_center
from .naming import overlap_path
from .stores.atomic import write_text_atomic

logger = logging.getLogger(__name__)

Pair = tuple[str, str]

# Overlap bins of the evaluation sets: 2%-80% as the paper's 2,500-pair test sets.
DEFAULT_BINS = (0.02, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
# Overlap sampling scores every query against every reference; of a longer sequence, keep every
# n-th frame so that about this many remain (consecutive video frames overlap almost fully anyway).
OVERLAP_MAX_FRAMES = 800
OVERLAP_DEPTH_SIZE_WIDTH = 160  # overlaps are scored at this depth width (same result as full size within 0.01)


def overlap_frame_step(frames: int) -> int:
    """The smallest step that keeps at most about OVERLAP_MAX_FRAMES of ``frames``."""
    return max(1, -(-frames // OVERLAP_MAX_FRAMES))


def write_pairs(path: str | Path, pairs: Sequence[Pair], overlaps: Sequence[float] | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for q, r in pairs:
        if " " in q or " " in r:
            raise DatasetError(path, f"image names with spaces cannot go in a pairs file: {q!r} {r!r}")
    # The overlaps of an earlier file go first: a failure between the two writes leaves pairs without
    # overlaps (evaluate then computes them), never beside another file's.
    overlap_path(path).unlink(missing_ok=True)
    write_text_atomic(path, "".join(f"{q} {r}\n" for q, r in pairs))
    if overlaps is not None:
        write_text_atomic(overlap_path(path), "".join(f"{q} {r} {o:.4f}\n" for (q, r), o in zip(pairs, overlaps)))
    return path


def read_pairs(path: str | Path) -> list[Pair]:
    """Pairs from a pairs file; '#' comments and blank lines are skipped, anything else malformed is an error."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "missing pairs file")
    pairs, same = [], []
    try:
        text = path.read_text(encoding="utf-8-sig")  # an editor's byte-order mark is not part of the first name
    except UnicodeDecodeError as exc:
        raise DatasetError(path, f"is not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) != 2:
            raise DatasetError(path, f"line {lineno} is not 'query reference': {line!r}")
        if parts[0] == parts[1]:  # its ground truth would be its own pose: a 100% score that means nothing
            same.append(lineno)
            continue
        pairs.append((parts[0], parts[1]))
    if same:
        logger.warning("%s: skipped %d pair(s) whose reference is the query itself (line %s)", path, len(same),
                       ", ".join(map(str, same[:10])) + (" ..." if len(same) > 10 else ""))
    if not pairs:
        raise DatasetError(path, "pairs file is empty" + (" once pairs of a frame with itself are skipped" if same else ""))
    return pairs


def read_overlaps(path: str | Path) -> dict[Pair, float]:
    """(query, reference) -> overlap from a PAIRS.overlap file."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "missing overlap file (written by 'pairs overlap' beside the pairs file)")
    out = {}
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            out[(parts[0], parts[1])] = float(parts[2])
        except (IndexError, ValueError):
            raise DatasetError(path, f"line {lineno} is not 'query reference overlap': {line!r}") from None
    return out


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


def frame_overlaps(queries: Sequence[Frame], references: Sequence[Frame]) -> np.ndarray:
    """(Q, R) visual overlap (min of both covisibility ratios) of every query-reference pair."""
    frames = list({f.name: f for f in [*queries, *references]}.values())
    index = {f.name: i for i, f in enumerate(frames)}
    w, h = frames[0].image_size
    size = (OVERLAP_DEPTH_SIZE_WIDTH, max(1, round(h * OVERLAP_DEPTH_SIZE_WIDTH / w)))
    overlap = overlap_matrix(covisibility_ratios(*load_for_covisibility(frames, size), cell=overlap_cell(size[0])))
    qi = [index[q.name] for q in queries]
    ri = [index[r.name] for r in references]
    return overlap[np.ix_(qi, ri)]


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
