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

from ..errors import DatasetError, MissingInputError, OtherSettingsError, StoreWriteError
from ..naming import features_path_for, names_to_pair, names_to_pair_old
from .hdf5 import open_hdf5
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
    One writer per matches.h5 and per features.h5 (a lock beside each). ``settings`` say what writes the features
    (a matcher's: matcher, keypoint budget, resize; an import's: importer and the one matches file that indexes
    them) and are stored on the features file: a run that would extend, or an import that would replace, features
    made with other settings is refused, since some matches would then index another keypoint list."""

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
            for kind, path in self.paths.items():
                refuse_non_hdf5_output(path, kind)
            if settings is not None:  # on the finished file, before any .partial is made of it
                (check_features_replaceable if fresh else check_extendable)(self.paths["features"], settings)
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
        """Refuse extending features (a resumed .partial) made with other settings; record this run's."""
        f = self.files["features"]
        _refuse_other_settings(self.paths["features"], f, settings)
        if len(f) and not recorded_settings(f):
            return  # a matcher's file from before settings were recorded: extended as before
        f.attrs.update({k: str(v) for k, v in settings.items()})  # a new file's, or keys a ready matcher's run left out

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


# What a features file records of what wrote it (its root attributes); other attributes are not ours to judge.
SETTING_KEYS = ("importer", "matches", "matcher", "max_keypoints", "resize", "turned")
UNRECORDED_IMPORT = "unrecorded"  # the importer of a file from before imports recorded theirs


def import_settings(importer: str, matches: str | Path) -> dict[str, str]:
    """An import's settings: its keypoints are built for one matches file, so that file is its identity (resolved:
    two stores of one name in two folders are two owners)."""
    return {"importer": importer, "matches": str(Path(matches).resolve())}


def recorded_settings(f: h5py.File) -> dict[str, str]:
    """The settings recorded on an open features file; a file from before imports recorded theirs whose features
    have no descriptors (only imports write none) is named an import of unknown matches."""
    stored = {k: str(f.attrs[k]) for k in SETTING_KEYS if k in f.attrs}
    if not stored and _descriptor_rows(f) == 0:
        stored = {"importer": UNRECORDED_IMPORT}
    return stored


def _descriptor_rows(f: h5py.File) -> int | None:
    """The descriptor size (D of D x N) of the first image holding descriptors (None: no image has any)."""

    def rows(key: str, obj) -> int | None:
        if key.endswith("descriptors") and isinstance(obj, h5py.Dataset) and obj.ndim == 2:
            return obj.shape[0]
        return None  # go on: h5py stops at the first value that is not None

    return f.visititems(rows)


def describe_settings(settings: dict) -> str:
    """Settings as a message names them: "import hloc for the matches in M", "matcher sift, max_keypoints 2048, ..."."""
    if settings.get("importer") == UNRECORDED_IMPORT:
        return "an import of an earlier neurhal-loc (which matches index its features is not recorded)"
    if "importer" in settings:
        return f"import {settings['importer']} for the matches in {settings.get('matches')}"
    ordered = sorted(settings, key=lambda k: SETTING_KEYS.index(k) if k in SETTING_KEYS else len(SETTING_KEYS))
    return ", ".join(f"{k} {settings[k]}" for k in ordered)


def _settings_difference(stored: dict[str, str], settings: dict) -> str | None:
    """How a run's settings differ from a file's (None: the same): a differing value names the key, a file of an
    import or of a matcher the other kind wrote names both whole."""
    if ("importer" in stored) != ("importer" in settings):
        return f"{describe_settings(stored)}, this run has {describe_settings(settings)}"
    for key, value in settings.items():  # only the run's keys: a run given a ready matcher records resize alone
        if key in stored and stored[key] != str(value):
            return f"{key} {stored[key]}, this run has {value}"
    return None


def check_extendable(features: Path, settings: dict) -> None:
    """A run extends a features file only if what wrote it had the run's settings (an unrecorded matcher's file: as
    before settings were recorded)."""
    if features.exists():
        with h5py.File(features, "r") as f:
            _refuse_other_settings(features, f, settings)


def _refuse_other_settings(path: Path, f: h5py.File, settings: dict) -> None:
    stored = recorded_settings(f)
    problem = _settings_difference(stored, settings) if stored else None
    if problem:
        raise OtherSettingsError(path, f"was made with {problem}: its matches would index another keypoint list",
                                 "use another --output or --features")


def check_features_replaceable(features: Path, settings: dict) -> None:
    """An import replaces a features file whole: refused unless no other matches can index it. It may when it holds
    no features, when the matches recorded as its owner are the ones the import replaces too, or are gone (a moved
    folder, a removed store), or when it is the import's own default features file and records no owner (an import
    of an earlier neurhal-loc)."""
    if not features.exists():
        return
    with h5py.File(features, "r") as f:
        stored = recorded_settings(f)
        owner = stored.get("matches")
        if not len(f) or owner == settings.get("matches") or (owner is not None and not Path(owner).exists()):
            return
        own_default = "matches" in settings and features.resolve() == features_path_for(settings["matches"]).resolve()
        if own_default and stored.get("importer") == UNRECORDED_IMPORT:
            return
    owner = describe_settings(stored) if stored else "a matcher or another tool (descriptors, no settings recorded)"
    raise DatasetError(features, f"holds features written by {owner}, which other matches index; this run "
                       f"({describe_settings(settings)}) would replace them: use another --features (or remove the file "
                       "if no matches use it)")


def refuse_non_hdf5_output(path: Path, kind: str) -> None:
    """An existing output that is not HDF5 (notes, another tool's file) is never extended or replaced."""
    if not path.exists():
        return
    flag = "--features" if kind == "features" else "--output"
    with open_hdf5(path, f"the {kind} file to write", f"neurhal-loc never replaces it: use another {flag}"):
        pass


def read_keypoints(features: str | Path, name: str) -> np.ndarray:
    with h5py.File(features, "r") as f:
        if name not in f:
            raise DatasetError(features, f"has no features for image {name}")
        return f[name]["keypoints"][()]


def find_pair(matches: h5py.File, q: str, r: str) -> tuple[str, bool] | None:
    """(key, reversed) of a pair in a matches file, trying both orders and hloc's old key form."""
    for key, rev in [(names_to_pair(q, r), False), (names_to_pair(r, q), True),
                     (names_to_pair_old(q, r), False), (names_to_pair_old(r, q), True)]:
        if isinstance(matches.get(key), h5py.Group) and "matches0" in matches[key]:  # a dataset there is no pair
            return key, rev
    return None


def read_matches(matches_path: str | Path, features_path: str | Path, q: str, r: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(query keypoints (M, 2), reference keypoints (M, 2), scores (M,)) of a pair's matches, in either order.
    A pair not in the store is a MissingInputError; matches that index keypoints the features lack (the features
    file of another run) a DatasetError: bad input, final."""
    with h5py.File(matches_path, "r") as m:
        found = find_pair(m, q, r)
        if found is None:
            raise MissingInputError(matches_path, f"has no matches for pair {q} {r}")  # not yet: a match run may add them
        key, rev = found
        matches0 = m[key]["matches0"][()].astype(np.int64)
        scores = m[key]["matching_scores0"][()].astype(np.float32) if "matching_scores0" in m[key] else np.ones(len(matches0))
    first, second = (r, q) if rev else (q, r)
    k0, k1 = read_keypoints(features_path, first), read_keypoints(features_path, second)
    valid = np.nonzero(matches0 > -1)[0]
    if len(matches0) > len(k0) or (len(valid) and matches0[valid].max() >= len(k1)):
        top = int(matches0[valid].max()) if len(valid) else -1
        raise DatasetError(matches_path, f"pair {key} indexes keypoints that {features_path} does not hold ({first}: "
                           f"{len(matches0)} matches for {len(k0)} keypoints; {second}: index {top} of {len(k1)}): "
                           "matches of another features file?")
    a, b, s = k0[valid], k1[matches0[valid]], scores[valid]
    return (b, a, s) if rev else (a, b, s)


def check_match_store(matches_path: str | Path, features_path: str | Path) -> None:
    """A clear error before any work unless both files exist and open as HDF5."""
    for path, what in ((Path(matches_path), "matches file"), (Path(features_path), "features file of the matches")):
        if not path.is_file():
            raise DatasetError(path, f"missing {what}")
        with open_hdf5(path, f"a {what}"):  # unreadable or not HDF5: one line too
            pass
