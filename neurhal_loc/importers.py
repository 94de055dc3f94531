"""Other tools' matches into our matches.h5 (hloc layout) for our pairs: SuperPoint+SuperGlue
``match_pairs.py`` outputs, LoFTR dumps, and hloc's own features.h5 + matches.h5.

Keypoints are collected per image across pairs; points within ``merge_px`` of one already known
are the same keypoint (LoFTR's dense matches become per-image keypoints this way). Coordinates
given in a resized image are mapped back with the pixel-centre convention. Every pair of ours
without matches, every file that names no pair of ours, and every coordinate outside the image
is counted and reported with examples, never dropped silently.
"""

from __future__ import annotations

import logging
import pickle
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from .data.dataset import Dataset
from .errors import DatasetError
from .geometry import Size, scale_intrinsics
from .plain_data import load_npy_plain
from .stores.matches import FeatureMatchWriter, find_pair

logger = logging.getLogger(__name__)


@dataclass
class ImportReport:
    imported: int = 0
    missing_pairs: list[str] = field(default_factory=list)  # our pairs with nothing to import
    unmatched_files: list[str] = field(default_factory=list)  # their entries that name no pair of ours
    out_of_image: dict[str, int] = field(default_factory=dict)  # pair -> points outside the image (dropped)

    def lines(self, examples: int = 3) -> list[str]:
        out = [f"{self.imported} pairs imported"]
        if self.missing_pairs:
            out.append(f"{len(self.missing_pairs)} pairs have no matches to import, e.g. {', '.join(self.missing_pairs[:examples])}")
        if self.unmatched_files:
            out.append(f"{len(self.unmatched_files)} entries name no pair of the pairs file, e.g. {', '.join(self.unmatched_files[:examples])}")
        if self.out_of_image:
            total = sum(self.out_of_image.values())
            ex = ", ".join(f"{k} ({v})" for k, v in list(self.out_of_image.items())[:examples])
            out.append(f"{total} matched points fall outside their image and were dropped, in {len(self.out_of_image)} pairs, e.g. {ex}")
        return out


class KeypointRegistry:
    """Per-image keypoints gathered across pairs; near-duplicates (within merge_px) share an index."""

    def __init__(self, merge_px: float = 0.5):
        self.merge_px = merge_px
        self.points: dict[str, list[np.ndarray]] = defaultdict(list)
        self.cells: dict[str, dict[tuple[int, int], int]] = defaultdict(dict)

    def indices(self, name: str, pts: np.ndarray) -> np.ndarray:
        out = np.empty(len(pts), np.int64)
        cells, store = self.cells[name], self.points[name]
        for i, p in enumerate(pts):
            key = (int(np.floor(p[0] / self.merge_px)), int(np.floor(p[1] / self.merge_px)))
            found = None
            for dx in (-1, 0, 1):
                for dy in (-1, 0, 1):
                    j = cells.get((key[0] + dx, key[1] + dy))
                    if j is not None and np.abs(store[j] - p).max() <= self.merge_px:
                        found = j
                        break
                if found is not None:
                    break
            if found is None:
                found = len(store)
                store.append(np.asarray(p, np.float32))
                cells[key] = found
            out[i] = found
        return out

    def keypoints(self, name: str) -> np.ndarray:
        return np.array(self.points[name], np.float32).reshape(-1, 2)


def _to_image(pts: np.ndarray, seen_size: Size | None, image_size: Size) -> np.ndarray:
    if seen_size is None or tuple(seen_size) == tuple(image_size):
        return pts.astype(np.float64)
    T = scale_intrinsics(np.eye(3), seen_size, image_size)
    return pts @ T[:2, :2].T + T[:2, 2]


def _inside(pts: np.ndarray, size: Size) -> np.ndarray:
    return (pts[:, 0] >= -0.5) & (pts[:, 0] < size[0] - 0.5) & (pts[:, 1] >= -0.5) & (pts[:, 1] < size[1] - 0.5)


class _MatchSink:
    """Collects pair matches as point lists, then writes features and matches in hloc's layout."""

    def __init__(self, references: Dataset, queries: Dataset, merge_px: float):
        self.refs, self.queries = references, queries
        self.registry = KeypointRegistry(merge_px)
        self.pairs: dict[tuple[str, str], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.report = ImportReport()

    def add(self, q: str, r: str, pq: np.ndarray, pr: np.ndarray, scores: np.ndarray) -> None:
        ok = _inside(pq, self.queries[q].image_size) & _inside(pr, self.refs[r].image_size)
        if (~ok).any():
            self.report.out_of_image[f"{q} {r}"] = int((~ok).sum())
        iq = self.registry.indices(q, pq[ok])
        ir = self.registry.indices(r, pr[ok])
        self.pairs[(q, r)] = (iq, ir, scores[ok])
        self.report.imported += 1

    def write(self, output: Path, features: Path) -> ImportReport:
        # Built anew and published whole: rewriting an image's keypoints into an existing file would
        # break the matches other pairs already hold against them, and a half-done import must not
        # replace a finished one.
        writer = FeatureMatchWriter(features, output, fresh=True)
        complete = False
        try:
            for name in list(self.registry.points):
                frame = self.queries[name] if name in self.queries else self.refs[name]
                kps = self.registry.keypoints(name)
                writer.write_features(name, kps, np.ones(len(kps)), np.zeros((len(kps), 0)), frame.image_size)
            for (q, r), (iq, ir, s) in self.pairs.items():
                matches0 = np.full(len(self.registry.points[q]), -1, np.int32)
                scores0 = np.zeros(len(matches0), np.float32)
                matches0[iq] = ir
                scores0[iq] = s
                writer.write_matches(q, r, matches0, scores0)
            complete = True
        finally:
            writer.close(complete=complete)
        return self.report


def _check_pair(references, queries, q, r):
    if q not in queries or r not in references:
        raise DatasetError(references.root, f"pair {q} {r} names an image that is not in the dataset")


SUPERGLUE_RESIZE = (640, 480)  # match_pairs.py's default --resize


def import_superglue(npz_dir: Path, pairs: list[tuple[str, str]], references: Dataset, queries: Dataset, output: Path,
                     features: Path, resize: Size | None = SUPERGLUE_RESIZE, merge_px: float = 0.5) -> ImportReport:
    """``<stem0>_<stem1>_matches.npz`` (keypoints0, keypoints1, matches, match_confidence) as
    match_pairs.py writes them, coordinates in the image resized to ``resize`` (None: not resized)."""
    npz_dir = Path(npz_dir)
    files = {p.name: p for p in npz_dir.glob("*_matches.npz")}
    if not files:
        raise DatasetError(npz_dir, "holds no *_matches.npz file")
    sink = _MatchSink(references, queries, merge_px)
    used = set()
    for q, r in pairs:
        _check_pair(references, queries, q, r)
        name, rev = f"{Path(q).stem}_{Path(r).stem}_matches.npz", False
        if name not in files:
            name, rev = f"{Path(r).stem}_{Path(q).stem}_matches.npz", True
        if name not in files:
            sink.report.missing_pairs.append(f"{q} {r}")
            continue
        used.add(name)
        try:
            data = np.load(files[name])
            k0, k1, m, c = data["keypoints0"], data["keypoints1"], data["matches"], data["match_confidence"]
        except (KeyError, ValueError, OSError) as exc:
            raise DatasetError(files[name], f"is not a SuperGlue matches file ({exc})") from None
        valid = m > -1
        first, second = (r, q) if rev else (q, r)
        p0 = _to_image(k0[valid], resize, (queries[first] if first in queries else references[first]).image_size)
        p1 = _to_image(k1[m[valid]], resize, (references[second] if second in references else queries[second]).image_size)
        pq, pr = (p1, p0) if rev else (p0, p1)
        sink.add(q, r, pq, pr, c[valid].astype(np.float32))
    sink.report.unmatched_files = sorted(set(files) - used)
    return sink.write(Path(output), Path(features))


def import_loftr(npy_path: Path, pairs: list[tuple[str, str]], references: Dataset, queries: Dataset, output: Path,
                 features: Path, resize: Size | None = None, merge_px: float = 1.0) -> ImportReport:
    """LoFTR's ``test.py --dump_dir`` file (a pickled list of dicts with pair_names, mkpts0_f, mkpts1_f,
    mconf); pair names are matched to ours exactly, else by their unique path suffix."""
    npy_path = Path(npy_path)
    try:
        entries = load_npy_plain(npy_path)  # LoFTR pickles its dump: read as plain data only, never as code
    except (ValueError, OSError, EOFError, pickle.UnpicklingError) as exc:
        raise DatasetError(npy_path, f"is not a LoFTR dump ({exc})") from None
    ours = {(q, r) for q, r in pairs}
    names = {n for p in pairs for n in p}

    def resolve(name: str) -> str | None:
        if name in names:
            return name
        hits = [n for n in names if name.endswith("/" + n) or n.endswith("/" + name) or n == Path(name).name]
        return hits[0] if len(hits) == 1 else None

    sink = _MatchSink(references, queries, merge_px)
    found = set()
    for i, e in enumerate(entries):
        try:
            a, b = e["pair_names"]
            m0, m1, conf = np.asarray(e["mkpts0_f"]), np.asarray(e["mkpts1_f"]), np.asarray(e["mconf"])
        except (KeyError, TypeError, ValueError):
            raise DatasetError(npy_path, f"entry {i} lacks pair_names / mkpts0_f / mkpts1_f / mconf") from None
        a, b = (a[0] if isinstance(a, (list, tuple)) else a), (b[0] if isinstance(b, (list, tuple)) else b)
        qa, rb = resolve(str(a)), resolve(str(b))
        if (qa, rb) in ours:
            q, r, pq_raw, pr_raw = qa, rb, m0, m1
        elif (rb, qa) in ours:
            q, r, pq_raw, pr_raw = rb, qa, m1, m0
        else:
            sink.report.unmatched_files.append(f"{a} {b}")
            continue
        _check_pair(references, queries, q, r)
        pq = _to_image(pq_raw, resize, queries[q].image_size)
        pr = _to_image(pr_raw, resize, references[r].image_size)
        sink.add(q, r, pq, pr, conf.astype(np.float32))
        found.add((q, r))
    sink.report.missing_pairs = [f"{q} {r}" for q, r in pairs if (q, r) not in found]
    return sink.write(Path(output), Path(features))


def import_hloc(hloc_features: Path, hloc_matches: Path, pairs: list[tuple[str, str]], references: Dataset,
                queries: Dataset, output: Path, features: Path) -> ImportReport:
    """hloc's features.h5 + matches.h5 (either pair order, old or new keys, int16 or int32)."""
    sink = _MatchSink(references, queries, merge_px=1e-3)
    with h5py.File(hloc_features, "r") as feats, h5py.File(hloc_matches, "r") as matches:
        for q, r in pairs:
            _check_pair(references, queries, q, r)
            hit = find_pair(matches, q, r)
            if hit is None:
                sink.report.missing_pairs.append(f"{q} {r}")
                continue
            key, rev = hit
            first, second = (r, q) if rev else (q, r)
            for name in (first, second):
                if name not in feats:
                    raise DatasetError(hloc_features, f"has no keypoints for {name}")
            m = matches[key]["matches0"][()].astype(np.int64)
            s = matches[key]["matching_scores0"][()].astype(np.float32) if "matching_scores0" in matches[key] else np.ones(len(m))
            k0, k1 = feats[first]["keypoints"][()], feats[second]["keypoints"][()]
            valid = np.nonzero(m > -1)[0]
            p0, p1 = k0[valid].astype(np.float64), k1[m[valid]].astype(np.float64)
            pq, pr = (p1, p0) if rev else (p0, p1)
            sink.add(q, r, pq, pr, s[valid])
    return sink.write(Path(output), Path(features))
