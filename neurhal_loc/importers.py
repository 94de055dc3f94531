"""Other tools' matches into our matches.h5 (hloc layout) for our pairs: SuperPoint+SuperGlue
``match_pairs.py`` outputs, LoFTR dumps, and hloc's own features.h5 + matches.h5.

Keypoints are collected per image across pairs; points within ``merge_px`` of one already known
are the same keypoint (LoFTR's dense matches become per-image keypoints this way). Coordinates
given in a resized image are mapped back with the pixel-centre convention. Every pair of ours
without matches, every file that names no pair of ours, and every coordinate outside the image
is counted and reported with examples, never dropped silently. Every array is checked (shape, type, lengths
that agree, indices within the other image's keypoints, finite points) as it is read, so that a malformed file is
one DatasetError naming it and the pair before anything is written.
"""

from __future__ import annotations

import logging
import os
import pickle
import zipfile
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from .data.dataset import Dataset
from .errors import DatasetError
from .geometry import Size, scale_intrinsics
from .plain_data import load_npy_plain
from .stores.hdf5 import check_readable, open_hdf5
from .stores.matches import FeatureMatchWriter, find_pair, import_settings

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

    def __init__(self, references: Dataset, queries: Dataset, merge_px: float, importer: str):
        self.refs, self.queries, self.importer = references, queries, importer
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
        # replace a finished one. The features record which import made them for which matches file,
        # so that no other store's features are replaced (nor extended by a matcher).
        writer = FeatureMatchWriter(features, output, fresh=True, settings=import_settings(self.importer, output))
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


def _kind(array: np.ndarray) -> str:
    return {"f": "floats", "U": "strings", "S": "strings", "O": "objects", "b": "booleans", "c": "complex numbers"}.get(
        array.dtype.kind, str(array.dtype))


def _shape(array: np.ndarray) -> str:
    return "a single value (0-d)" if array.ndim == 0 else f"shape {array.shape}"


def _vector(path: Path, where: str, name: str, values) -> np.ndarray:
    a = np.asarray(values)
    if a.ndim != 1:
        raise DatasetError(path, f"{where}: {name} is {_shape(a)}, expected one value per keypoint (N,)")
    return a


def _indices(path: Path, where: str, name: str, values, length: int, targets: int) -> np.ndarray:
    """Match indices into the other image's ``targets`` keypoints, one per keypoint of ``length``; -1 unmatched.
    Every float array is refused, integral values or not: a float index is exact only within its mantissa
    (float16: 2048), and casting it truncates (-0.3 becomes keypoint 0)."""
    a = _vector(path, where, name, values)
    if a.dtype.kind not in "iu":
        raise DatasetError(path, f"{where}: {name} holds {_kind(a)}, expected integer keypoint indices")
    if len(a) != length:
        raise DatasetError(path, f"{where}: {name} has {len(a)} entries for {length} keypoints")
    bad = (a < -1) | (a >= targets)
    if bad.any():
        raise DatasetError(path, f"{where}: {name} holds {int(bad.sum())} indices outside -1..{targets - 1} "
                           f"(e.g. {a[bad][0]}): the other image has {targets} keypoints")
    return a.astype(np.int64)


def _scores(path: Path, where: str, name: str, values, length: int) -> np.ndarray:
    a = _vector(path, where, name, values)
    if a.dtype.kind not in "iuf":
        raise DatasetError(path, f"{where}: {name} holds {_kind(a)}, expected numbers")
    if len(a) != length:
        raise DatasetError(path, f"{where}: {name} has {len(a)} entries for {length} matches")
    if not np.isfinite(a).all():
        raise DatasetError(path, f"{where}: {name} holds {int((~np.isfinite(a)).sum())} NaN or infinite values")
    return a.astype(np.float32)


def _points(path: Path, where: str, name: str, values, length: int | None = None) -> np.ndarray:
    """(N, 2) finite pixel coordinates (x, y); ``length``: the N the other arrays of the entry have."""
    a = np.asarray(values)
    if a.dtype.kind not in "iuf":
        raise DatasetError(path, f"{where}: {name} holds {_kind(a)}, expected pixel coordinates")
    if a.ndim != 2 or a.shape[1] != 2:
        raise DatasetError(path, f"{where}: {name} is {_shape(a)}, expected (N, 2) pixel coordinates (x, y)")
    if length is not None and len(a) != length:
        raise DatasetError(path, f"{where}: {name} has {len(a)} points, the other image's {length}")
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        raise DatasetError(path, f"{where}: {name} holds {int(bad.sum())} NaN or infinite points "
                           f"(e.g. row {int(np.nonzero(bad)[0][0])})")
    return a.astype(np.float64)


def _check_pair(references, queries, q, r):
    if q not in queries or r not in references:
        raise DatasetError(references.root, f"pair {q} {r} names an image that is not in the dataset")


SUPERGLUE_RESIZE = (640, 480)  # match_pairs.py's default --resize


def import_superglue(npz_dir: Path, pairs: list[tuple[str, str]], references: Dataset, queries: Dataset, output: Path,
                     features: Path, resize: Size | None = SUPERGLUE_RESIZE, merge_px: float = 0.5) -> ImportReport:
    """``<stem0>_<stem1>_matches.npz`` (keypoints0, keypoints1, matches, match_confidence) as
    match_pairs.py writes them, coordinates in the image resized to ``resize`` (None: not resized)."""
    npz_dir = Path(npz_dir)
    files = _npz_files(npz_dir)
    sink = _MatchSink(references, queries, merge_px, "superglue")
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
        k0, k1, m, c = _superglue_arrays(files[name], f"pair {q} {r}")
        valid = m > -1
        first, second = (r, q) if rev else (q, r)
        p0 = _to_image(k0[valid], resize, (queries[first] if first in queries else references[first]).image_size)
        p1 = _to_image(k1[m[valid]], resize, (references[second] if second in references else queries[second]).image_size)
        pq, pr = (p1, p0) if rev else (p0, p1)
        sink.add(q, r, pq, pr, c[valid])
    sink.report.unmatched_files = sorted(set(files) - used)
    return sink.write(Path(output), Path(features))


def _npz_files(npz_dir: Path) -> dict[str, Path]:
    if not npz_dir.exists():
        raise DatasetError(npz_dir, "missing folder (match_pairs.py's --output_dir)")
    if not npz_dir.is_dir():
        raise DatasetError(npz_dir, "is a file: give the folder that holds the *_matches.npz files")
    try:
        os.listdir(npz_dir)  # glob says nothing of a folder it cannot list
        files = {p.name: p for p in npz_dir.glob("*_matches.npz")}
    except PermissionError as exc:
        raise DatasetError(npz_dir, f"cannot be read ({exc.strerror})") from None
    except OSError:
        files = {}
    if not files:
        raise DatasetError(npz_dir, "holds no *_matches.npz file")
    return files


def _superglue_arrays(path: Path, where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(keypoints0, keypoints1, matches, match_confidence) of one match_pairs.py file, each checked."""
    check_readable(path, "a SuperGlue matches file")
    try:
        with np.load(path) as data:
            k0, k1, m, c = data["keypoints0"], data["keypoints1"], data["matches"], data["match_confidence"]
    except (KeyError, ValueError, OSError, EOFError, IndexError, TypeError, AttributeError, zipfile.BadZipFile) as exc:
        raise DatasetError(path, f"is not a SuperGlue matches file ({exc or type(exc).__name__})") from None
    k0, k1 = _points(path, where, "keypoints0", k0), _points(path, where, "keypoints1", k1)
    m = _indices(path, where, "matches", m, len(k0), len(k1))
    return k0, k1, m, _scores(path, where, "match_confidence", c, len(m))


def import_loftr(npy_path: Path, pairs: list[tuple[str, str]], references: Dataset, queries: Dataset, output: Path,
                 features: Path, resize: Size | None = None, merge_px: float = 1.0) -> ImportReport:
    """LoFTR's ``test.py --dump_dir`` file (a pickled list of dicts with pair_names, mkpts0_f, mkpts1_f,
    mconf); pair names are matched to ours exactly, else by their unique path suffix."""
    npy_path = Path(npy_path)
    entries = _loftr_entries(npy_path)
    ours = {(q, r) for q, r in pairs}
    names = {n for p in pairs for n in p}

    def resolve(name: str) -> str | None:
        if name in names:
            return name
        hits = [n for n in names if name.endswith("/" + n) or n.endswith("/" + name) or n == Path(name).name]
        return hits[0] if len(hits) == 1 else None

    sink = _MatchSink(references, queries, merge_px, "loftr")
    found = set()
    for i, e in enumerate(entries):
        a, b = _loftr_names(npy_path, i, e)
        qa, rb = resolve(a), resolve(b)
        if (qa, rb) in ours:
            q, r, key_q, key_r = qa, rb, "mkpts0_f", "mkpts1_f"
        elif (rb, qa) in ours:
            q, r, key_q, key_r = rb, qa, "mkpts1_f", "mkpts0_f"
        else:
            sink.report.unmatched_files.append(f"{a} {b}")
            continue
        _check_pair(references, queries, q, r)
        where = f"entry {i}, pair {q} {r}"
        pq_raw = _points(npy_path, where, key_q, e[key_q])
        pr_raw = _points(npy_path, where, key_r, e[key_r], len(pq_raw))
        conf = _scores(npy_path, where, "mconf", e["mconf"], len(pq_raw))
        pq = _to_image(pq_raw, resize, queries[q].image_size)
        pr = _to_image(pr_raw, resize, references[r].image_size)
        sink.add(q, r, pq, pr, conf)
        found.add((q, r))
    sink.report.missing_pairs = [f"{q} {r}" for q, r in pairs if (q, r) not in found]
    return sink.write(Path(output), Path(features))


def _loftr_names(npy_path: Path, i: int, entry) -> tuple[str, str]:
    """An entry's two image names (a batch of one gives them as one-element lists); its arrays are there."""
    try:
        a, b = entry["pair_names"]
        for key in ("mkpts0_f", "mkpts1_f", "mconf"):
            entry[key]
    except (KeyError, TypeError, ValueError, IndexError):
        raise DatasetError(npy_path, f"entry {i} lacks pair_names / mkpts0_f / mkpts1_f / mconf") from None
    a, b = (a[0] if isinstance(a, (list, tuple)) else a), (b[0] if isinstance(b, (list, tuple)) else b)
    return str(a), str(b)


def _loftr_entries(npy_path: Path) -> np.ndarray:
    check_readable(npy_path, "a LoFTR dump")
    try:
        entries = load_npy_plain(npy_path)  # LoFTR pickles its dump: read as plain data only, never as code
    except (ValueError, OSError, EOFError, pickle.UnpicklingError) as exc:
        raise DatasetError(npy_path, f"is not a LoFTR dump ({exc})") from None
    if np.ndim(entries) != 1:
        raise DatasetError(npy_path, f"is not a LoFTR dump (an array of {_shape(np.asarray(entries))}, not a list of pairs)")
    return entries


def import_hloc(hloc_features: Path, hloc_matches: Path, pairs: list[tuple[str, str]], references: Dataset,
                queries: Dataset, output: Path, features: Path) -> ImportReport:
    """hloc's features.h5 + matches.h5 (either pair order, old or new keys, int16 or int32)."""
    sink = _MatchSink(references, queries, merge_px=1e-3, importer="hloc")
    hloc_features, hloc_matches = Path(hloc_features), Path(hloc_matches)
    with open_hdf5(hloc_features, "hloc's features file") as feats, open_hdf5(hloc_matches, "hloc's matches file") as matches:
        keypoints = _HlocKeypoints(feats, hloc_features)
        for q, r in pairs:
            _check_pair(references, queries, q, r)
            hit = find_pair(matches, q, r)
            if hit is None:
                sink.report.missing_pairs.append(f"{q} {r}")
                continue
            key, rev = hit
            first, second = (r, q) if rev else (q, r)
            k0, k1 = keypoints[first], keypoints[second]
            m, s = _hloc_matches(hloc_matches, f"pair {q} {r} ({key})", matches[key], len(k0), len(k1))
            valid = np.nonzero(m > -1)[0]
            p0, p1 = k0[valid], k1[m[valid]]
            pq, pr = (p1, p0) if rev else (p0, p1)
            sink.add(q, r, pq, pr, s[valid])
    return sink.write(Path(output), Path(features))


class _HlocKeypoints:
    """Each image's keypoints from hloc's features file, read and checked once."""

    def __init__(self, feats: h5py.File, path: Path):
        self.feats, self.path, self.cache = feats, path, {}

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self.cache:
            group = self.feats.get(name)
            if not isinstance(group, h5py.Group) or "keypoints" not in group:
                raise DatasetError(self.path, f"has no keypoints for {name}")
            where = f"image {name}"
            self.cache[name] = _points(self.path, where, "keypoints", _h5_array(self.path, where, group, "keypoints"))
        return self.cache[name]


def _hloc_matches(path: Path, where: str, group: h5py.Group, length: int, targets: int) -> tuple[np.ndarray, np.ndarray]:
    """(matches0, scores) of one pair, checked against its images' keypoint counts; no scores: all 1."""
    m = _indices(path, where, "matches0", _h5_array(path, where, group, "matches0"), length, targets)
    if "matching_scores0" not in group:
        return m, np.ones(len(m), np.float32)
    return m, _scores(path, where, "matching_scores0", _h5_array(path, where, group, "matching_scores0"), len(m))


def _h5_array(path: Path, where: str, group: h5py.Group, key: str) -> np.ndarray:
    obj = group.get(key)
    if not isinstance(obj, h5py.Dataset):
        raise DatasetError(path, f"{where}: {key} is not an array")
    try:
        return np.asarray(obj[()])
    except (OSError, TypeError, ValueError) as exc:  # a damaged chunk, a type numpy cannot hold
        raise DatasetError(path, f"{where}: {key} cannot be read ({exc})") from None
