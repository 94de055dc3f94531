"""HDF5 files as the stores meet them: the signature that tells one from any other file, and the one way to open an
input HDF5 file that gives one line naming it (missing, a folder, unreadable, not HDF5) instead of h5py's error."""

from __future__ import annotations

from pathlib import Path

import h5py

from ..errors import DatasetError

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"  # the first bytes of maps.h5, matches.h5 and features.h5


def open_hdf5(path: str | Path, what: str, advice: str = "") -> h5py.File:
    """``path`` opened read-only as HDF5, else one DatasetError naming it: missing, a folder, unreadable (its
    permissions), or not an HDF5 file (text, another format)."""
    path = Path(path)
    tail = f"; {advice}" if advice else ""
    check_readable(path, what, tail)  # the OS's reason first: h5py says 'file signature not found' for an unreadable file
    try:
        return h5py.File(path, "r")
    except OSError:
        raise DatasetError(path, f"is not an HDF5 file ({what}){tail}") from None


def check_readable(path: Path, what: str, tail: str = "") -> None:
    """One DatasetError naming ``path`` if it is missing, a folder or unreadable (its permissions)."""
    try:
        with open(path, "rb"):
            pass
    except FileNotFoundError:
        raise DatasetError(path, f"missing ({what})") from None
    except IsADirectoryError:
        raise DatasetError(path, f"is a folder, not {what}{tail}") from None
    except PermissionError as exc:
        raise DatasetError(path, f"cannot be read ({exc.strerror}): {what}{tail}") from None
