"""maps.h5: NeurHal correspondence maps per pair, compact and crash-safe.

Layout (format "neurhal-loc maps", version 1). All datasets are created up front and only grow,
so the file is written in HDF5's SWMR mode, whose ordered metadata writes keep it readable
after a kill at any moment:

    /pairs       (P,)  index: key (hloc's names_to_pair "query/reference", '/' in names -> '-'),
                       query, reference, first keypoint row, keypoint count
    /K_C         (P, 3, 3)  query-image pixel -> map cell, per pair (query images may differ in size)
    /keypoints   (K, 2)  source keypoints, reference-image pixels (OpenCV convention)
    /depth       (K,)    their depth (metres)
    /cell_start  (K,)    first row of each keypoint's cells in /cells_*
    /cell_count  (K,)
    /cells_index (M,)    flat plane cell (y * W + x) of the stored cells
    /cells_nll   (M,)    their negative log-likelihood, uint8 in steps of ln|Omega| / 255
    attrs: format, version, plane_size (W, H), log_omega, max_cells, weights_id, model_config, gamma, network_size,
           grid_cell, keypoint_layout, precision, device_kind, rotation_search, prune_below, localize_defaults

Each keypoint keeps only the cells whose NLL is below the truncation ln|Omega| by at least half a
quantisation step (those are all the NRE estimator reads: truncated cells cost ln|Omega| anyway), at
most ``max_cells`` of them, the most likely first. A pair is committed when its /pairs row is written,
after its data: rows past the last committed pair are a half-written pair and are overwritten on resume.
"""

from __future__ import annotations

import json
import logging
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from ..errors import DatasetError, OtherSettingsError, StoreWriteError
from ..naming import names_to_pair, shard_files, shards_dir
from .hdf5 import HDF5_SIGNATURE
from .lock import OutputLock, writer_is_live
from .newfile import create_new_hdf5
from .space import ensure_room

logger = logging.getLogger(__name__)

FORMAT = "neurhal-loc maps"
VERSION = 1
NAME_BYTES = 256
PAIR_DTYPE = np.dtype([("key", f"S{2 * NAME_BYTES + 1}"), ("query", f"S{NAME_BYTES}"), ("reference", f"S{NAME_BYTES}"),
                       ("start", "<i8"), ("count", "<i4")])
# Settings a resumed run must share with the file, or mixing would corrupt the results.
SETTINGS = ("weights_id", "gamma", "network_size", "plane_size", "max_cells", "grid_cell", "keypoint_layout", "precision",
            "device_kind", "rotation_search", "prune_below")
# Settings recorded only since a later version, with the value a store written before then was made with,
# so that it resumes only with that value; None where it is not known (the store is resumed as it is).
LATER_SETTINGS = {"precision": None, "device_kind": None, "rotation_search": False, "prune_below": 0.0,
                  "keypoint_layout": "grid"}


def settings_differences(stored: dict, settings: dict, labels: tuple[str, str] = ("file", "now")) -> str:
    """The SETTINGS a store's attributes ``stored`` and ``settings`` disagree on, as "name: file x, now y; ..."
    (``labels`` name the two sides), or "" where they agree. A setting either side lacks is what stores were made
    with before it was recorded (LATER_SETTINGS), and one not known there (None) is not compared."""
    unknown = {k for k in LATER_SETTINGS if LATER_SETTINGS[k] is None and (k not in stored or k not in settings)}
    made_with = {k: stored.get(k, LATER_SETTINGS.get(k)) for k in SETTINGS}
    now = {k: settings.get(k, LATER_SETTINGS.get(k)) for k in SETTINGS}
    return "; ".join(f"{k}: {labels[0]} {made_with[k]!r}, {labels[1]} {now[k]!r}" for k in SETTINGS
                     if k not in unknown and made_with[k] != now[k])


def check_same_settings(path: Path, stored: dict, settings: dict) -> None:
    """OtherSettingsError naming ``path`` and every setting that differs, where a store made with ``stored`` cannot
    be resumed with ``settings``."""
    detail = settings_differences(stored, settings)
    if detail:
        raise OtherSettingsError(path, f"was written with other settings ({detail})")


@dataclass
class PairMaps:
    key: str
    query: str
    reference: str
    keypoints: np.ndarray  # (N, 2)
    depth: np.ndarray  # (N,)
    K_C: np.ndarray  # (3, 3)
    plane_size: tuple[int, int]
    log_omega: float
    cells_index: list[np.ndarray]  # per keypoint
    cells_nll: list[np.ndarray]

    def dense_nll(self) -> np.ndarray:
        """(N, H, W) float32 truncated NLL maps: cells not stored read as ln|Omega|."""
        W, H = self.plane_size
        N = len(self.keypoints)
        out = np.full(N * H * W, self.log_omega, dtype=np.float32)
        counts = [len(i) for i in self.cells_index]
        if sum(counts):
            rows = np.repeat(np.arange(N, dtype=np.int64), counts)
            out[rows * (H * W) + np.concatenate(self.cells_index)] = np.concatenate(self.cells_nll)
        return out.reshape(N, H, W)


@dataclass
class EncodedPair:
    """One pair's maps as the store keeps them; computed by a worker so only this crosses processes."""

    keypoints: np.ndarray  # (N, 2) float32
    depth: np.ndarray  # (N,) float32
    K_C: np.ndarray  # (3, 3)
    cells_index: list[np.ndarray]  # per keypoint, uint32
    cells_nll: list[np.ndarray]  # per keypoint, uint8


def encode_pair(keypoints: np.ndarray, depth: np.ndarray, K_C: np.ndarray, nll: np.ndarray, log_omega: float,
                max_cells: int) -> EncodedPair:
    """From dense (N, H, W) NLL maps."""
    indices, values = sparsify(nll, log_omega, max_cells)
    return EncodedPair(keypoints.astype(np.float32), depth.astype(np.float32), np.asarray(K_C, np.float64), indices, values)


def encode_top_cells(keypoints: np.ndarray, depth: np.ndarray, K_C: np.ndarray, index: np.ndarray, nll: np.ndarray,
                     log_omega: float, cut: bool) -> EncodedPair:
    """From each keypoint's most likely cells, already ranked: flat plane indices (N, k) and their NLL (N, k),
    ascending along each row (NeurHal.top_cells); ``cut``: the rows are the first k of longer ones."""
    indices, values = _kept_cells(index, nll, log_omega, cut)
    return EncodedPair(keypoints.astype(np.float32), depth.astype(np.float32), np.asarray(K_C, np.float64), indices, values)


def sparsify(nll: np.ndarray, log_omega: float, max_cells: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per keypoint of (N, H, W) NLL maps: the cells the store keeps (_kept_cells) among the ``max_cells`` most
    likely, most likely first."""
    flat = nll.reshape(len(nll), -1)
    k = min(max_cells, flat.shape[1])
    top = np.argpartition(flat, k - 1, axis=1)[:, :k]
    top = np.take_along_axis(top, np.argsort(np.take_along_axis(flat, top, 1), axis=1, kind="stable"), 1)
    return _kept_cells(top, np.take_along_axis(flat, top, 1), log_omega, k < flat.shape[1])


def _kept_cells(index: np.ndarray, nll: np.ndarray, log_omega: float, cut: bool) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Rows of ranked cells (N, k), NLL ascending -> per keypoint the cells kept, their NLL quantised to uint8 in
    steps of ln|Omega| / 255. A cell that rounds to 255 reads back as ln|Omega|, the truncation, where a cell not
    stored reads too, and weighs nothing in NRE: it is not stored (off the image, the shipped maps' every cell).
    A ``cut`` row of two or more cells whose NLL are all equal keeps none: it is a flat map (a keypoint that pruning
    let go is exactly uniform over the image), and its first k cells are an arbitrary few of many equal ones (the
    ranking's ties: the image's top rows), which read back as more likely than the rest of the image would pull NRE
    there. (A row of one cell cannot show that it is flat: with --max-cells 1 it is kept.)"""
    quantised = np.clip(np.rint(nll / log_omega * 255), 0, 255).astype(np.uint8)
    counts = (quantised < 255).sum(1)  # a prefix of each row: the quantisation is monotone
    if cut and quantised.shape[1] > 1:
        counts[nll[:, 0] == nll[:, -1]] = 0
    index = index.astype(np.uint32)
    return [index[n, :c] for n, c in enumerate(counts)], [quantised[n, :c] for n, c in enumerate(counts)]


# HDF5 chunk sizes. Every pair is flushed as it is written (finished work is never lost), and a compressed chunk
# rewritten larger moves, leaving its old place unused: small chunks leak little (a HoloLens store of 91 pairs:
# 13.6 MB with chunks of 65,536 cells and 4,096 keypoints, 7.7 MB with these, 5.4 MB of data).
CELL_CHUNK = 1 << 13
KEYPOINT_CHUNK = 1 << 10


def _create_layout(f: h5py.File, attrs: dict) -> None:
    f.create_dataset("pairs", (0,), maxshape=(None,), dtype=PAIR_DTYPE, chunks=(64,))
    f.create_dataset("K_C", (0, 3, 3), maxshape=(None, 3, 3), dtype="f8", chunks=(64, 3, 3))
    f.create_dataset("keypoints", (0, 2), maxshape=(None, 2), dtype="f4", chunks=(KEYPOINT_CHUNK, 2), compression="gzip", shuffle=True)
    f.create_dataset("depth", (0,), maxshape=(None,), dtype="f4", chunks=(KEYPOINT_CHUNK,))
    f.create_dataset("cell_start", (0,), maxshape=(None,), dtype="i8", chunks=(KEYPOINT_CHUNK,), compression="gzip", shuffle=True)
    f.create_dataset("cell_count", (0,), maxshape=(None,), dtype="i4", chunks=(KEYPOINT_CHUNK,), compression="gzip", shuffle=True)
    f.create_dataset("cells_index", (0,), maxshape=(None,), dtype="u4", chunks=(CELL_CHUNK,), compression="gzip", shuffle=True)
    f.create_dataset("cells_nll", (0,), maxshape=(None,), dtype="u1", chunks=(CELL_CHUNK,), compression="gzip", shuffle=True)
    f.attrs["format"] = FORMAT
    f.attrs["version"] = VERSION
    for key, value in attrs.items():
        f.attrs[key] = json.dumps(value)


READ_ADVICE = "match again into another --output"
RESUME_ADVICE = "move it away or pass another --output"
SHARD_ADVICE = "move it out of the shards folder: the next match run redoes its pairs"


def _read_attrs(f: h5py.File, path: Path, advice: str = READ_ADVICE) -> dict:
    """The store's settings; a file whose settings match did not write is one DatasetError ending in ``advice``."""
    if f.attrs.get("format") != FORMAT:
        raise DatasetError(path, "is not a neurhal-loc maps store")
    version = f.attrs.get("version")
    try:
        number = int(version)
    except (TypeError, ValueError):
        raise DatasetError(path, f"has no readable maps format version ({version!r}): it is damaged; {advice}") from None
    if number != VERSION:
        newer = "; a newer neurhal-loc reads it" if number > VERSION else ""
        raise OtherSettingsError(path, f"is maps format version {version}, this neurhal-loc reads version {VERSION}"
                                 f"{newer}", advice)
    attrs = {}
    for key, value in f.attrs.items():
        if key in ("format", "version"):
            continue
        try:  # every setting is written as JSON (_create_layout); anything else was not written by match
            attrs[key] = json.loads(value)
        except (TypeError, ValueError):
            raise DatasetError(path, f"setting {key!r} is not what match writes ({str(value)[:60]!r}): the file is "
                                     f"damaged; {advice}") from None
    return attrs


@dataclass(frozen=True)
class Superblock:
    """What an HDF5 v2/v3 superblock says, read before HDF5 opens the file."""

    flags: int  # file consistency flags: set while a writer has the file open, and left set by a killed one
    end: int  # end-of-file address: the file's size at its last flush
    whole: bool = True  # False: cut inside the superblock, so ``end`` is only the superblock's own size


def read_superblock(path: Path) -> Superblock | None:
    """The v2/v3 superblock at the file's start, where the maps writer puts it; None for another version or no
    HDF5 signature there (HDF5 then judges the file). Layout: signature (8 bytes), version, size of offsets,
    size of lengths, flags, then base, extension and end-of-file addresses."""
    with open(path, "rb") as fh:
        head = fh.read(12)
        if len(head) < 12 or head[:8] != HDF5_SIGNATURE or head[8] not in (2, 3) or head[9] not in (4, 8):
            return None
        width = head[9]
        addresses = fh.read(3 * width)
    if len(addresses) < 3 * width:  # cut inside the superblock itself: at least the superblock is missing
        return Superblock(head[11], 12 + 4 * width + 4, whole=False)
    base, _, eof = struct.unpack("<3" + ("Q" if width == 8 else "I"), addresses)
    return Superblock(head[11], base + eof)


def _check_size(path: Path, verb: str, advice: str) -> Superblock | None:
    """Refuse a file shorter than its superblock says, in one line. Only for a file no writer is extending:
    a live SWMR writer's file may be mid-extension."""
    try:
        size = path.stat().st_size
        block = read_superblock(path)
    except OSError as exc:
        raise DatasetError(path, f"cannot be {verb} ({exc.strerror})") from None
    if block is not None and size < block.end:
        of = f"of {block.end}" if block.whole else f"of at least {block.end}"
        raise DatasetError(path, f"is damaged and cannot be {verb} (truncated: {size} bytes {of}); {advice}")
    return block


def _open_h5(path: Path, swmr: bool, advice: str) -> h5py.File:
    try:
        return h5py.File(path, "r", libver="latest", swmr=True) if swmr else h5py.File(path, "r")
    except OSError as exc:
        raise DatasetError(path, open_problem(path, exc, "opened as HDF5", advice)) from None


def open_problem(path: Path, exc: OSError, verb: str, advice: str) -> str:
    """Why HDF5 could not open ``path``, in a user's words: another process holds it (HDF5's file lock: nothing is
    wrong with it), it is not HDF5 at all, or it is damaged."""
    if "unable to lock file" in str(exc):
        return "is open in another process (a localize, evaluate or maps show reading it, or a match writing it): rerun once it ends"
    try:
        with open(path, "rb") as fh:
            foreign = fh.read(len(HDF5_SIGNATURE)) != HDF5_SIGNATURE
    except OSError:
        foreign = False
    if foreign:
        return "is not an HDF5 maps store" + ("; neurhal-loc never replaces it: use another --output" if verb == "resumed" else "")
    return f"is damaged and cannot be {verb} ({exc}); {advice}"


def _open_at_rest(path: Path, advice: str = READ_ADVICE) -> h5py.File:
    """Open a file no writer is writing. Its size is checked first, and SWMR is used only for a killed writer's
    file (HDF5's open-for-write flag left set, which only an SWMR read ignores): an SWMR read of a damaged file
    retries for ever, where a plain open reports it at once."""
    block = _check_size(path, "read", advice)
    return _open_h5(path, block is not None and block.flags != 0, advice)


def _open_committed(path: Path, at_rest: bool = False, advice: str = READ_ADVICE) -> h5py.File:
    """Open for reading what is committed: in SWMR mode while a writer is live, else as ``_open_at_rest``.
    ``at_rest``: the caller holds the file's lock, so no writer is live whatever the lock file says."""
    if not at_rest and writer_is_live(path):
        return _open_h5(path, True, advice)
    return _open_at_rest(path, advice)


def _committed_sizes(f: h5py.File) -> tuple[int, int, int]:
    """(pairs, keypoints, cells) covered by committed pairs."""
    pairs = f["pairs"]
    n = pairs.shape[0]
    if n == 0:
        return 0, 0, 0
    last = pairs[n - 1]
    k_end = int(last["start"]) + int(last["count"])
    if k_end == 0:
        return n, 0, 0
    c_end = int(f["cell_start"][k_end - 1]) + int(f["cell_count"][k_end - 1])
    return n, k_end, c_end


def _recover(path: Path) -> None:
    """Rewrite a store whose writer died: committed pairs into a fresh file (never through a link planted
    where it goes), swapped in atomically."""
    tmp = Path(str(path) + ".recover")
    with _open_at_rest(path, RESUME_ADVICE) as src:  # our caller holds the lock
        attrs = _read_attrs(src, path, RESUME_ADVICE)
        n, k, c = _committed_sizes(src)
        dst = create_new_hdf5(tmp, libver="latest")
        try:
            with dst:
                _copy_committed(src, dst, attrs, (n, k, c))
        except BaseException:
            tmp.unlink(missing_ok=True)  # a damaged source: no half copy left beside it
            raise
    os.replace(tmp, path)


def _copy_committed(src: h5py.File, dst: h5py.File, attrs: dict, sizes: tuple[int, int, int]) -> None:
    n, k, c = sizes
    _create_layout(dst, attrs)
    for name, size in [("pairs", n), ("K_C", n), ("keypoints", k), ("depth", k), ("cell_start", k),
                       ("cell_count", k), ("cells_index", c), ("cells_nll", c)]:
        dst[name].resize(size, axis=0)
        if size:
            dst[name][:] = src[name][:size]


def _drop_half_written(f: h5py.File) -> None:
    """Rows past the last committed pair are a pair whose writer died mid-way: they are overwritten."""
    n, k, c = _committed_sizes(f)
    for name, size in [("K_C", n), ("keypoints", k), ("depth", k), ("cell_start", k), ("cell_count", k),
                       ("cells_index", c), ("cells_nll", c)]:
        f[name].resize(size, axis=0)


class MapsWriter:
    """Single writer of a maps store; refuses a second writer and settings that differ from the file's."""

    def __init__(self, path: str | Path, settings: dict):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = OutputLock(self.path)
        try:
            self._open(settings)
        except BaseException:
            self._lock.release()
            raise

    def _open(self, settings: dict) -> None:
        if self.path.exists():
            f = self._resume(settings)
        else:
            f = h5py.File(self.path, "w", libver="latest")
            _create_layout(f, settings)
        self.attrs = _read_attrs(f, self.path)
        self.keys = {row.decode() for row in f["pairs"]["key"][:]} if f["pairs"].shape[0] else set()
        f.swmr_mode = True
        self.f = f

    def _resume(self, settings: dict) -> h5py.File:
        """The existing store opened to append to, its settings checked and a half-written pair dropped; a
        damaged store is one line (we hold the lock: no writer is extending it, so its size must be whole)."""
        block = _check_size(self.path, "resumed", RESUME_ADVICE)
        try:
            f = self._open_for_append(block)
        except OSError as exc:
            raise DatasetError(self.path, open_problem(self.path, exc, "resumed", RESUME_ADVICE)) from None
        try:
            self._check_settings(f, settings)
            _drop_half_written(f)
            return f
        except OSError as exc:
            f.close()
            raise DatasetError(self.path, f"is damaged and cannot be resumed ({exc}); {RESUME_ADVICE}") from None
        except BaseException:
            f.close()
            raise

    def _open_for_append(self, block: Superblock | None) -> h5py.File:
        try:
            return h5py.File(self.path, "a", libver="latest")
        except OSError:
            if block is None or not block.flags:
                raise  # not a killed writer's file: damaged
            _recover(self.path)  # the previous writer died: its lock is gone but HDF5's flag stays
            return h5py.File(self.path, "a", libver="latest")

    def _check_settings(self, f: h5py.File, settings: dict) -> None:
        check_same_settings(self.path, _read_attrs(f, self.path, RESUME_ADVICE), settings)

    def __contains__(self, pair: tuple[str, str]) -> bool:
        return names_to_pair(*pair) in self.keys

    def write(self, query: str, reference: str, keypoints: np.ndarray, depth: np.ndarray, K_C: np.ndarray,
              nll: np.ndarray) -> None:
        """Append one pair from its dense (N, H, W) NLL maps."""
        self.write_encoded(query, reference, encode_pair(keypoints, depth, K_C, nll, float(self.attrs["log_omega"]),
                                                         int(self.attrs["max_cells"])))

    def write_encoded(self, query: str, reference: str, pair: EncodedPair) -> None:
        """Append one pair: data first, then its /pairs row (the commit), each flushed."""
        if len(query.encode()) > NAME_BYTES or len(reference.encode()) > NAME_BYTES:
            raise DatasetError(self.path, f"image names longer than {NAME_BYTES} bytes cannot be stored: {query!r} {reference!r}")
        key = names_to_pair(query, reference)
        if key in self.keys:
            raise ValueError(f"pair {key} is already in {self.path}")
        item_bytes = sum(a.nbytes for a in (*pair.cells_index, *pair.cells_nll, pair.keypoints, pair.depth)) + 12 * len(pair.keypoints)
        ensure_room(self.path, item_bytes, f"the {len(self.keys)} pairs stored before are safe")
        try:
            self._append(key, query, reference, pair)
        except OSError as exc:  # disk full, quota, I/O error: what was committed stays readable
            raise StoreWriteError(self.path, f"cannot be written ({exc}); the {len(self.keys)} pairs stored before are safe: "
                               "free space and rerun the same command to resume") from None
        self.keys.add(key)

    def _append(self, key: str, query: str, reference: str, pair: EncodedPair) -> None:
        f = self.f
        indices, values, keypoints = pair.cells_index, pair.cells_nll, pair.keypoints
        counts = np.array([len(i) for i in indices], np.int32)
        n, k, c = f["pairs"].shape[0], f["keypoints"].shape[0], f["cells_index"].shape[0]
        starts = c + np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        total = int(counts.sum())
        for name, data in [("keypoints", keypoints), ("depth", pair.depth),
                           ("cell_start", starts), ("cell_count", counts)]:
            f[name].resize(k + len(data), axis=0)
            f[name][k:] = data
        for name, data in [("cells_index", np.concatenate(indices) if total else np.zeros(0, np.uint32)),
                           ("cells_nll", np.concatenate(values) if total else np.zeros(0, np.uint8))]:
            f[name].resize(c + total, axis=0)
            if total:
                f[name][c:] = data
        f["K_C"].resize(n + 1, axis=0)
        f["K_C"][n] = pair.K_C
        f.flush()
        row = np.array([(key.encode(), query.encode(), reference.encode(), k, len(keypoints))], dtype=PAIR_DTYPE)
        f["pairs"].resize(n + 1, axis=0)
        f["pairs"][n] = row[0]
        f.flush()

    def close(self) -> None:
        if getattr(self, "f", None) is not None:
            self.f.close()
            self.f = None
        self._lock.release()

    def __enter__(self) -> "MapsWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_warned: set[str] = set()


def _warn_once(message: str) -> None:
    """A warning once per process: localize opens the store in each worker."""
    if message not in _warned:
        _warned.add(message)
        logger.warning("%s", message)


def _read_index(path: Path, at_rest: bool, advice: str) -> tuple[h5py.File, dict, np.ndarray]:
    """A store file opened, with its attributes and committed /pairs rows; a damaged file is one DatasetError."""
    f = _open_committed(path, at_rest, advice)
    try:
        attrs = _read_attrs(f, path, advice)
        n, _, _ = _committed_sizes(f)
        return f, attrs, f["pairs"][:n]
    except (OSError, KeyError) as exc:  # damaged after it was written (KeyError: a dataset is gone)
        f.close()
        raise DatasetError(path, f"is damaged and cannot be read ({exc}); {advice}") from None
    except BaseException:
        f.close()
        raise


class MapsReader:
    """Reads pairs from a maps store without loading the file; works on a store whose writer was
    killed. A store's shards (``MAPS.shards/*.h5``, from ``match --sharded``) are read with it as one
    store; a pair found in several files is read from the first, and a damaged shard is left out with a
    warning naming it. A file is read in SWMR mode only while its writer is live: otherwise its size is
    checked against its superblock first, so that a truncated file is one line at once (an SWMR read of
    it retries for ever)."""

    def __init__(self, path: str | Path, shards_locked: bool = False, warn: bool = True):
        """``shards_locked``: the caller holds the shards' locks, so no writer of theirs is live. ``warn``: log
        each damaged shard left out (else the caller reads ``damaged``)."""
        self.path = Path(path)
        main = [self.path] if self.path.is_file() else []
        shards = shard_files(self.path)
        if not main and not shards:
            raise DatasetError(self.path, "missing maps store")
        self.files, self._rows, self.index = [], [], {}
        self.damaged: list[DatasetError] = []  # shards left out, each with what is wrong with it
        try:
            for p in main:
                self._add(*_read_index(p, False, READ_ADVICE))
            for p in shards:
                self._add_shard(p, shards_locked)
            if not self.files:
                raise self.damaged[0]
        except BaseException:
            self.close()
            raise
        for err in self.damaged if warn else []:
            _warn_once(f"{err} (its pairs are left out)")

    def _add_shard(self, path: Path, at_rest: bool) -> None:
        try:
            index = _read_index(path, at_rest, SHARD_ADVICE)
        except DatasetError as err:
            self.damaged.append(err)  # one damaged shard costs its own pairs, not the whole store
            return
        self._add(*index)  # a shard of other settings is still refused: it must not be mixed in

    def _add(self, f: h5py.File, attrs: dict, rows: np.ndarray) -> None:
        self.files.append(f)  # first, so that close() closes it
        if len(self.files) == 1:
            self.attrs = attrs
        elif detail := settings_differences(attrs, self.attrs, ("this file", "that one")):
            raise DatasetError(f.filename, f"was written with other settings than {self.files[0].filename} ({detail})")
        for i, r in enumerate(rows):
            self.index.setdefault(r["key"].decode(), (len(self.files) - 1, i))
        self._rows.append(rows)

    def __len__(self) -> int:
        return len(self.index)

    @property
    def pairs(self) -> list[tuple[str, str]]:
        out = []
        for fi, i in self.index.values():
            row = self._rows[fi][i]
            out.append((row["query"].decode(), row["reference"].decode()))
        return out

    def __contains__(self, pair: tuple[str, str]) -> bool:
        return names_to_pair(*pair) in self.index

    def read(self, query: str, reference: str) -> PairMaps:
        key = names_to_pair(query, reference)
        if key not in self.index:
            raise DatasetError(self.path, f"has no maps for pair {query} {reference}")
        fi, i = self.index[key]
        try:
            return self._read_row(fi, i, key)
        except OSError as exc:  # a file truncated or damaged after it was written
            raise DatasetError(self.files[fi].filename, f"is damaged: the maps of pair {query} {reference} cannot be read "
                               f"({exc}); match them again into another --output") from None

    def _read_row(self, fi: int, i: int, key: str) -> PairMaps:
        f, row = self.files[fi], self._rows[fi][i]
        k0, k1 = int(row["start"]), int(row["start"]) + int(row["count"])
        starts = f["cell_start"][k0:k1]
        counts = f["cell_count"][k0:k1]
        c0 = int(starts[0]) if len(starts) else 0
        c1 = int(starts[-1] + counts[-1]) if len(starts) else 0
        idx = f["cells_index"][c0:c1]
        nll_q = f["cells_nll"][c0:c1]
        log_omega = float(self.attrs["log_omega"])
        cells_index, cells_nll = [], []
        for s, n in zip(starts - c0, counts):
            cells_index.append(idx[s : s + n])
            cells_nll.append(nll_q[s : s + n].astype(np.float32) * (log_omega / 255))
        return PairMaps(key, row["query"].decode(), row["reference"].decode(), f["keypoints"][k0:k1],
                        f["depth"][k0:k1], f["K_C"][i], tuple(self.attrs["plane_size"]), log_omega,
                        cells_index, cells_nll)

    def encoded(self, query: str, reference: str) -> EncodedPair:
        """A pair exactly as stored (uint8 NLL), to copy it into another store without loss."""
        pm = self.read(query, reference)
        step = float(self.attrs["log_omega"]) / 255
        return EncodedPair(pm.keypoints, pm.depth, pm.K_C, pm.cells_index,
                           [np.rint(v / step).astype(np.uint8) for v in pm.cells_nll])

    def read_batch(self, pairs: list[tuple[str, str]]) -> list[PairMaps]:
        return [self.read(q, r) for q, r in pairs]

    def close(self) -> None:
        for f in self.files:
            f.close()
        self.files = []

    def __enter__(self) -> "MapsReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _refuse_damaged_shards(reader: MapsReader) -> None:
    """Merging removes the shards: while one is damaged nothing is merged, so that no pair is lost unseen."""
    if reader.damaged:
        err = reader.damaged[0]
        raise DatasetError(err.path, f"{err.problem}; nothing was merged (no shard is removed while one is damaged)")


def merge_shards(path: str | Path) -> tuple[int, int]:
    """Copy a store's shards into the store file itself, then remove them; (pairs copied, shard files
    removed). Resumable: a killed merge leaves the shards in place and the rerun goes on."""
    path = Path(path)
    shards = shard_files(path)
    if not shards:
        with MapsReader(path):  # a missing or damaged store is one line, not "0 pairs copied"
            return 0, 0
    locks = []
    try:
        for shard in shards:  # a shard that a match run is still writing is refused, not merged
            locks.append(OutputLock(shard))
        with MapsReader(path, shards_locked=True, warn=False) as reader:
            _refuse_damaged_shards(reader)
            settings = dict(reader.attrs)
            with MapsWriter(path, settings) as writer:
                copied = 0
                for q, r in reader.pairs:
                    if (q, r) not in writer:
                        writer.write_encoded(q, r, reader.encoded(q, r))
                        copied += 1
        for shard in shards:
            shard.unlink()
    finally:
        for lock in locks:
            lock.release()
    for lock in locks:
        lock.path.unlink(missing_ok=True)
    try:
        shards_dir(path).rmdir()
    except OSError:
        pass  # something else in it: leave it
    return copied, len(shards)
