"""Results files: COLMAP/hloc poses ``name qw qx qy qz tx ty tz`` (cam_from_world) and one JSON record
per query beside them (RESULTS.jsonl). Appended a line at a time and fsynced, so a kill loses at
most the line being written, which a resumed run drops."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np

from ..errors import DatasetError, OtherSettingsError, StoreWriteError
from ..geometry import make_pose, qvec_to_rotmat, rotmat_to_qvec
from ..naming import records_path, settings_path
from .atomic import write_text_atomic
from .hdf5 import HDF5_SIGNATURE
from .lock import OutputLock

# Settings added in a later version, with the value that gives the earlier behaviour: a settings file
# written before one existed was made with that value, and resumes with it.
LATER_SETTINGS = {"min_confident_support": 0, "min_confident_share": 0.0, "hallucination_weight": 1.0,
                  "divide_shared_prior": False, "argmax_agreement": False}

logger = logging.getLogger(__name__)


def pose_vector(cam_from_world: np.ndarray) -> list[float]:
    """qw qx qy qz tx ty tz, the results file's order."""
    return [float(v) for v in (*rotmat_to_qvec(cam_from_world[:3, :3]), *cam_from_world[:3, 3])]


def format_pose_line(name: str, cam_from_world: np.ndarray) -> str:
    return f"{name} " + " ".join(f"{v:.10g}" for v in pose_vector(cam_from_world))




def _results_text(path: Path) -> str:
    """The text of a results file; a binary file (a store given where results are expected) is one clear error."""
    data = path.read_bytes()
    try:
        if b"\0" in data:  # valid UTF-8 can still be binary
            raise ValueError
        return data.decode("utf-8-sig")
    except ValueError:  # UnicodeDecodeError included
        kind = "an HDF5 file (maps.h5 or matches.h5?)" if data.startswith(HDF5_SIGNATURE) else "a binary file"
        raise DatasetError(path, f"is not a results text but {kind}: results come from localize "
                           "('name qw qx qy qz tx ty tz' per line)") from None


def read_results(path: str | Path) -> dict[str, np.ndarray]:
    """name -> cam_from_world from a results file; a malformed line is an error naming its number."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, "missing results file")
    poses, first_line = {}, {}
    for lineno, line in enumerate(_results_text(path).splitlines(), 1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        try:
            if len(parts) != 8:
                raise ValueError
            q = np.array([float(v) for v in parts[1:5]])
            t = np.array([float(v) for v in parts[5:8]])
        except ValueError:
            raise DatasetError(path, f"line {lineno} is not 'name qw qx qy qz tx ty tz': {line!r}") from None
        if not np.all(np.isfinite(np.r_[q, t])):
            raise DatasetError(path, f"line {lineno} holds a value that is not a finite number: {line!r}")
        if np.linalg.norm(q) < 1e-9:
            raise DatasetError(path, f"line {lineno} has a zero quaternion, which is no rotation: {line!r}")
        if parts[0] in first_line:  # which pose is meant? localize never writes a query twice
            raise DatasetError(path, f"line {lineno} gives query {parts[0]} a second pose (the first is on line "
                               f"{first_line[parts[0]]})")
        first_line[parts[0]] = lineno
        poses[parts[0]] = make_pose(qvec_to_rotmat(q), t)
    return poses


def _drop_partial_last_line(path: Path) -> None:
    if not path.exists() or path.stat().st_size == 0:
        return
    data = path.read_bytes()
    if not data.endswith(b"\n"):
        path.write_bytes(data[: data.rfind(b"\n") + 1])


def _read_records(path: Path) -> tuple[dict[str, dict], list[int]]:
    """(query -> record, numbers of the lines that are not a record)."""
    done, bad = {}, []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            done[str(rec["query"])] = rec
        except (ValueError, KeyError, TypeError):
            bad.append(lineno)
    return done, bad


class ResultsWriter:
    """Appends per-query results; ``done`` holds the queries already recorded (for resuming). One writer
    per results file (a lock beside it). ``settings`` (everything that changes a pose: estimator, inputs,
    thresholds) are kept in RESULTS.settings.json; resuming with any of them different is refused."""

    def __init__(self, path: str | Path, settings: dict | None = None):
        self.path = Path(path)
        if self.path.is_dir():
            raise DatasetError(self.path, "is a folder; --output names the results file (e.g. results.txt)")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = OutputLock(self.path)
        try:
            self._open(settings)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __enter__(self) -> "ResultsWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _check_settings(self, settings: dict) -> None:
        path = settings_path(self.path)
        if path.is_file() and self.done:  # a settings file beside no results (they were deleted) binds nothing
            try:
                stored = json.loads(path.read_text())
            except ValueError:
                raise DatasetError(path, "is not JSON: it records the settings of the results beside it") from None
            if not isinstance(stored, dict):
                raise DatasetError(path, "is not a JSON object: it records the settings of the results beside it")
            # this run's settings only: one it does not record (another estimator's, or one removed) cannot change
            # its poses. The estimator first, so results of another estimator are refused naming it.
            for key in sorted(settings, key=lambda k: (k != "estimator", k)):
                made_with = stored.get(key, LATER_SETTINGS.get(key))
                if made_with != settings.get(key):
                    raise OtherSettingsError(self.path, f"holds results made with {key} = {made_with!r}, this run has "
                                             f"{settings.get(key)!r}; resuming would mix them", "use another --output")
            return
        write_text_atomic(path, json.dumps(settings, indent=1, sort_keys=True))

    def _open(self, settings: dict | None) -> None:
        self.records = records_path(self.path)
        if self.path.exists() and not self.records.exists() and self.path.read_text(errors="replace").strip():
            raise DatasetError(self.path, f"holds poses but no {self.records.name} beside it, so it was not written by "
                               "neurhal-loc localize (or its records were deleted): use another --output")
        for p in (self.path, self.records):
            _drop_partial_last_line(p)
        self.done: dict[str, dict] = {}
        if self.records.exists():
            self.done, bad = _read_records(self.records)
            if bad:
                # a damaged line loses only its query, which is redone: keep the rest, drop the damage
                logger.warning("%s: lines %s are not JSON records; their queries will be redone", self.records,
                               ", ".join(map(str, bad[:10])) + (" ..." if len(bad) > 10 else ""))
                write_text_atomic(self.records, "".join(json.dumps(rec) + "\n" for rec in self.done.values()))
        # a pose line without its record (killed between the two writes) is rewritten on resume
        if self.path.exists():
            text = self.path.read_text()
            lines = [line for line in text.splitlines() if line.split() and line.split()[0] in self.done]
            kept = "".join(line + "\n" for line in lines)
            if kept != text:  # atomically: a kill while rewriting must not lose the recorded poses
                write_text_atomic(self.path, kept)
        else:
            self.path.touch()  # a run whose queries all fail still leaves an (empty) results file
        self.records.touch()  # from the start, so a pose line always has its records file beside it
        if settings is not None:
            self._check_settings(settings)

    def add(self, record: dict, cam_from_world: np.ndarray | None) -> None:
        if cam_from_world is not None:
            self._append(self.path, format_pose_line(record["query"], cam_from_world))
        self._append(self.records, json.dumps(record))
        self.done[record["query"]] = record

    def _append(self, path: Path, line: str) -> None:
        try:
            self._write_line(path, line)
        except OSError as exc:  # disk full, quota, I/O error: earlier lines are fsynced and safe
            raise StoreWriteError(path, f"cannot be written ({exc}); the {len(self.done)} queries recorded before are safe: "
                                  "free space and rerun the same command to resume") from None

    @staticmethod
    def _write_line(path: Path, line: str) -> None:
        with path.open("a") as f:
            f.write(line + "\n")
            f.flush()
            os.fsync(f.fileno())
