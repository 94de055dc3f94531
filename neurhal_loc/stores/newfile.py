"""The one way to open a file a run creates beside its outputs (a temporary file renamed onto its output, a
store's recovery copy, a lock): never through a symbolic link. A link planted where such a file goes would
otherwise be followed and its target overwritten (issue 32: P.partial, maps.h5.recover, ...).

A new file first removes whatever is at its path (a link itself, never its target; a leftover of a killed
run; a hard link, which only loses a name) and is then created exclusively (O_CREAT | O_EXCL, which never
follows a link): a link planted between the two is refused, not followed. Removing rather than truncating
is what keeps a hard-linked target intact too.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path
from typing import IO

import h5py

from ..errors import DatasetError

NEW_FILE_FLAGS = os.O_WRONLY | os.O_CREAT | os.O_EXCL


def open_nofollow(path: str | Path, flags: int, what: str) -> int:
    """``os.open`` that refuses a symbolic link at ``path`` (a DatasetError naming it); ``what`` names the file
    in that message ("a lock file")."""
    try:
        return os.open(path, flags | os.O_NOFOLLOW, 0o644)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise DatasetError(path, f"is a symbolic link; {what} is never followed: remove it") from None
        if exc.errno == errno.EEXIST:  # O_EXCL: something was planted after it was cleared
            raise _planted(path, what) from None
        raise


def _planted(path: str | Path, what: str) -> DatasetError:
    return DatasetError(path, f"appeared while {what} was being created there (a link planted by another process?); "
                        "it is never followed: remove it and rerun")


def clear(path: str | Path) -> Path:
    """Remove what is at ``path``, the entry itself (a link, never its target); a folder there is refused."""
    path = Path(path)
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
    except IsADirectoryError:
        raise DatasetError(path, "is a folder where neurhal-loc writes a temporary file: remove it") from None
    except PermissionError as exc:  # another user's file in a shared (sticky) folder
        raise DatasetError(path, f"is where neurhal-loc writes a temporary file and cannot be removed ({exc.strerror}): "
                           "remove it") from None
    return path


def create_new(path: str | Path, binary: bool = False) -> IO:
    """A new, empty file at ``path``, ours alone, open for writing (text without newline translation)."""
    fd = open_nofollow(clear(path), NEW_FILE_FLAGS, "a temporary file")
    return os.fdopen(fd, "wb") if binary else os.fdopen(fd, "w", newline="")


def create_new_hdf5(path: str | Path, **kwargs) -> h5py.File:
    """A new HDF5 file at ``path``: h5py's mode "x" is HDF5's O_CREAT | O_EXCL, so it too never follows a link."""
    try:
        return h5py.File(clear(path), "x", **kwargs)
    except FileExistsError:
        raise _planted(path, "a temporary file") from None


def keep_if_ours(path: str | Path) -> bool:
    """Whether ``path`` holds a file to resume (a plain file of this user with no other name); anything else
    there, a link above all, is not ours to write into: it is removed (the entry itself) and False returned."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return False
    if stat.S_ISREG(st.st_mode) and st.st_nlink == 1 and st.st_uid == os.geteuid():
        return True
    clear(path)
    return False
