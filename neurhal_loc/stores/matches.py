"""features.h5 / matches.h5 in hloc's layout, so that hloc's own files read and ours read in hloc.

features.h5: a group per image name with keypoints (N, 2, OpenCV pixel convention), scores (N,),
descriptors (D, N), image_size (w, h). matches.h5: a group per pair, keyed as hloc's
names_to_pair, with matches0 (N0,) int32 (-1 unmatched; hloc's int16 overflows past 32k keypoints)
and matching_scores0 (N0,) float16. A run writes into FILE.partial and renames it onto FILE when it
ends, so a killed run never corrupts a finished store, and the partial file resumes the run.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import h5py
import numpy as np

from ..errors import DatasetError, StoreWriteError
from ..naming import names_to_pair, names_to_pair_old
from .lock import OutputLock
from .newfile import clear, create_new, keep_if_ours
from .space import CONTIGUOUS_MARGIN_BYTES, ensure_room


def _group(f: h5py.File, name: str) -> h5py.Group:
    g = f
    for part in name.split("/"):
        g = g.require_group(part)
    return g


class FeatureMatchWriter:
    """Writes features and matches of a matching run; ``close(complete=True)`` publishes both files.
    One writer per matches.h5 and per features.h5 (a lock beside each). ``settings`` (matcher, keypoint budget, resize) are
    stored on the features file: a run that would extend files made with other settings is refused,
    since its matches would index another keypoint list."""

    def __init__(self, features: str | Path, matches: str | Path, fresh: bool = False, settings: dict | None = None):
        """``fresh``: build the pair of files anew (a finished one is replaced only by ``close(complete=True)``);
        otherwise resume a ``.partial`` run, or extend the finished files."""
        self.paths = {"features": Path(features), "matches": Path(matches)}
        self.partial = {k: Path(str(p) + ".partial") for k, p in self.paths.items()}
        self.files = {}
        self._locks = []
        try:
            for path in self.paths.values():  # both files: before any .partial is touched
                path.parent.mkdir(parents=True, exist_ok=True)
                self._locks.append(OutputLock(path))
            if fresh or not self._open_partials(fresh):
                # a partial file that a kill left unreadable: both start again from the finished store, or
                # the readable one would list pairs whose keypoints are gone
                self._open_partials(fresh, restart=True)
            if settings is not None:
                self._check_settings(settings)
        except BaseException:
            self.close(complete=False)
            raise

    def _open_partials(self, fresh: bool, restart: bool = False) -> bool:
        """Open both .partial files (resumed, or copies of the finished files); False if one is unreadable."""
        for f in self.files.values():
            f.close()
        self.files = {}
        for kind, path in self.paths.items():
            part = self.partial[kind]
            if fresh or restart:
                clear(part)
            if not keep_if_ours(part) and not fresh and path.exists():  # a link there is removed, never written through
                self._copy_finished(path, part)  # extend a finished store
            try:
                self.files[kind] = h5py.File(part, "a")
            except OSError:
                if restart:
                    raise
                return False
        return True

    @staticmethod
    def _copy_finished(path: Path, part: Path) -> None:
        safe = f"{path} as it was before this run is untouched"
        ensure_room(part, path.stat().st_size, safe, CONTIGUOUS_MARGIN_BYTES)
        try:
            with create_new(part, binary=True) as f:
                f.write(path.read_bytes())
        except OSError as exc:  # a full disk between the check and the copy
            part.unlink(missing_ok=True)
            raise StoreWriteError(part, f"cannot be written ({exc.strerror or exc}); {safe}: free space and rerun the "
                                  "same command to resume") from None

    def _check_settings(self, settings: dict) -> None:
        attrs = self.files["features"].attrs
        stored = {k: attrs[k] for k in settings if k in attrs}
        for key, value in settings.items():
            if key in stored and str(stored[key]) != str(value):
                raise DatasetError(self.paths["features"], f"was made with {key} {stored[key]}, this run has {value}: "
                                   "its matches would index another keypoint list; use another --output")
        if not stored and len(self.files["features"]):  # files from before settings were recorded
            return
        for key, value in settings.items():
            attrs[key] = str(value)

    def has_features(self, name: str) -> bool:
        return name in self.files["features"] and "keypoints" in self.files["features"][name]

    def has_pair(self, q: str, r: str) -> bool:
        key = names_to_pair(q, r)
        return key in self.files["matches"] and "matches0" in self.files["matches"][key]

    def write_features(self, name: str, keypoints: np.ndarray, scores: np.ndarray, descriptors: np.ndarray,
                       image_size: tuple[int, int]) -> None:
        ensure_room(self.partial["features"], 4 * (keypoints.size + scores.size + descriptors.size),
                    f"{self.paths['features']} as it was before this run is untouched", CONTIGUOUS_MARGIN_BYTES)
        with self._reporting_write_errors("features"):
            self._write_features(name, keypoints, scores, descriptors, image_size)

    def write_matches(self, q: str, r: str, matches0: np.ndarray, scores0: np.ndarray) -> None:
        ensure_room(self.partial["matches"], 6 * len(matches0), f"{self.paths['matches']} as it was before this run is untouched",
                    CONTIGUOUS_MARGIN_BYTES)
        with self._reporting_write_errors("matches"):
            self._write_matches(q, r, matches0, scores0)

    @contextlib.contextmanager
    def _reporting_write_errors(self, kind: str):
        try:
            yield
        except OSError as exc:  # disk full, quota, I/O error
            raise StoreWriteError(self.partial[kind], f"cannot be written ({exc}); {self.paths[kind]} as it was before this "
                                  "run is untouched: free space and rerun the same command to resume") from None

    def _write_features(self, name, keypoints, scores, descriptors, image_size) -> None:
        g = _group(self.files["features"], name)
        for key in list(g):
            del g[key]
        g.create_dataset("keypoints", data=keypoints.astype(np.float32))
        g.create_dataset("scores", data=scores.astype(np.float32))
        g.create_dataset("descriptors", data=descriptors.T.astype(np.float32))
        g.create_dataset("image_size", data=np.array(image_size, np.int32))
        self.files["features"].flush()

    def _write_matches(self, q, r, matches0, scores0) -> None:
        g = _group(self.files["matches"], names_to_pair(q, r))
        for key in list(g):
            del g[key]
        g.create_dataset("matching_scores0", data=scores0.astype(np.float16))
        g.create_dataset("matches0", data=matches0.astype(np.int32))  # last: its presence marks the pair done
        self.files["matches"].flush()

    def close(self, complete: bool = True) -> None:
        try:
            for kind, f in self.files.items():
                f.close()
                if complete:
                    os.replace(self.partial[kind], self.paths[kind])
        finally:
            self.files = {}
            for lock in self._locks:
                lock.release()
            self._locks = []


def read_keypoints(features: str | Path, name: str) -> np.ndarray:
    with h5py.File(features, "r") as f:
        if name not in f:
            raise DatasetError(features, f"has no features for image {name}")
        return f[name]["keypoints"][()]


def find_pair(matches: h5py.File, q: str, r: str) -> tuple[str, bool] | None:
    """(key, reversed) of a pair in a matches file, trying both orders and hloc's old key form."""
    for key, rev in [(names_to_pair(q, r), False), (names_to_pair(r, q), True),
                     (names_to_pair_old(q, r), False), (names_to_pair_old(r, q), True)]:
        if key in matches and "matches0" in matches[key]:
            return key, rev
    return None


def read_matches(matches_path: str | Path, features_path: str | Path, q: str, r: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(query keypoints (M, 2), reference keypoints (M, 2), scores (M,)) of a pair's matches, in either order."""
    with h5py.File(matches_path, "r") as m:
        found = find_pair(m, q, r)
        if found is None:
            raise DatasetError(matches_path, f"has no matches for pair {q} {r}")
        key, rev = found
        matches0 = m[key]["matches0"][()].astype(np.int64)
        scores = m[key]["matching_scores0"][()].astype(np.float32) if "matching_scores0" in m[key] else np.ones(len(matches0))
    first, second = (r, q) if rev else (q, r)
    k0, k1 = read_keypoints(features_path, first), read_keypoints(features_path, second)
    valid = np.nonzero(matches0 > -1)[0]
    if len(matches0) > len(k0) or (len(valid) and matches0[valid].max() >= len(k1)):
        raise DatasetError(matches_path, f"pair {key} indexes keypoints that {first} or {second} do not have in {features_path}")
    a, b, s = k0[valid], k1[matches0[valid]], scores[valid]
    return (b, a, s) if rev else (a, b, s)


def check_match_store(matches_path: str | Path, features_path: str | Path) -> None:
    """A clear error before any work unless both files exist and open as HDF5."""
    for path, what in ((Path(matches_path), "matches file"), (Path(features_path), "features file of the matches")):
        if not path.is_file():
            raise DatasetError(path, f"missing {what}")
        try:
            with h5py.File(path, "r"):
                pass
        except OSError as exc:
            raise DatasetError(path, f"is not a readable HDF5 {what} ({exc})") from None
