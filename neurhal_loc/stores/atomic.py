"""Small text outputs (pairs files, reports, metrics) written whole or not at all: into a file beside
the target, fsynced, then renamed onto it, so a kill or a full disk never leaves half a file that
reads as a shorter, valid one (half a pairs file is a smaller evaluation set, silently). The file beside
it is created as every temporary file is (newfile.create_new): a link planted there is never followed.

A text output given its ``kind`` replaces an existing file only if that file is of the same kind (a pairs
file replaces a pairs file): an HDF5 store, a localize results file, or any text that does not read as that
kind is refused with one line naming it (issue 32: ``pairs overlap --output maps.h5`` replaced the store).
An empty file holds nothing to lose and is replaced."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

from ..errors import DatasetError, StoreWriteError
from ..naming import records_path
from .hdf5 import HDF5_SIGNATURE
from .newfile import create_new


@dataclass(frozen=True)
class TextKind:
    """A kind of text output: its name in messages ("a pairs file") and why a text is not of it (None: it is)."""

    name: str
    problem: Callable[[str], str | None]


def write_text_atomic(path: str | Path, text: str, kind: TextKind | None = None) -> Path:
    path = Path(path)
    if kind is not None:
        check_replaceable(path, kind)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    try:
        with create_new(tmp) as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise StoreWriteError(path, f"cannot be written ({exc.strerror or exc}); any earlier version is untouched") from None
    return path


def check_replaceable(path: str | Path, kind: TextKind) -> None:
    """A DatasetError naming ``path`` and what it holds unless writing ``kind`` there loses nothing but an earlier
    file of that kind. Stages call it before any work, and write_text_atomic again as it writes."""
    path = Path(path)
    what = foreign_content(path, kind)
    if what is not None:
        raise DatasetError(path, f"{what}; it is not replaced by {kind.name}: give another --output, or remove it first")


def foreign_content(path: Path, kind: TextKind) -> str | None:
    """What the existing file at ``path`` is ("is an HDF5 file ..."), unless it is missing, empty or of ``kind``."""
    if not path.is_file():  # missing (a folder is refused where it is written)
        return None
    with path.open("rb") as f:  # a store can be large: its first bytes say what it is
        if f.read(len(HDF5_SIGNATURE)) == HDF5_SIGNATURE:
            return "is an HDF5 file (a maps, matches or features store?)"
    data = path.read_bytes()
    if _holds_records(records_path(path)):
        return f"is a localize results file (its records are in {records_path(path).name} beside it)"
    if _are_records(data.splitlines()):
        return "is the records file of localize results (a JSON record per query)"
    if not data.strip():
        return None
    try:
        if b"\0" in data:  # valid UTF-8 can still be binary
            raise ValueError
        text = data.decode("utf-8-sig")
    except ValueError:  # UnicodeDecodeError included
        return "is a binary file"
    why = kind.problem(text)
    return None if why is None else f"does not read as {kind.name} ({why})"


def _holds_records(path: Path) -> bool:
    """Whether ``path`` is a results records file (read up to its first record only)."""
    if not path.is_file():
        return False
    with path.open("rb") as f:
        return _are_records(f)


def _are_records(lines: Iterable[bytes]) -> bool:
    """Whether the first non-blank line is a JSON object with a "query": a localize record."""
    for line in lines:
        if line.strip():
            try:
                record = json.loads(line)
            except ValueError:
                return False
            return isinstance(record, dict) and "query" in record
    return False


def columns_problem(text: str, fits: Callable[[list[str]], bool], expected: str) -> str | None:
    """None if every line of ``text`` (blank lines and '#' comments aside) ``fits`` as its columns, else the first
    other line's number and ``expected`` ("'query reference'")."""
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if parts and not parts[0].startswith("#") and not fits(parts):
            return f"line {lineno} is not {expected}"
    return None
