"""Free space before an HDF5 write. HDF5 buffers its writes and, when the disk fills, reports the
failure from object deallocators where h5py can only print it: the file then claims data it does not
hold, and the interpreter may crash at exit. So a store checks that its next item fits before writing
it, with room for the chunks HDF5 rewrites and its metadata, and stops cleanly when it does not."""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import StoreWriteError

# Beyond an item's own bytes: for a maps store, the partly filled chunks HDF5 rewrites elsewhere in the
# file (well under 0.5 MB over its datasets at maps.py's chunk sizes) and its metadata cache; for a features/matches
# store (small contiguous datasets per image or pair), its metadata.
CHUNKED_MARGIN_BYTES = 2 << 20
CONTIGUOUS_MARGIN_BYTES = 128 << 10


def free_bytes(path: Path) -> int:
    folder = path.parent if path.parent != Path("") else Path(".")
    st = os.statvfs(folder)
    return st.f_bavail * st.f_frsize


def ensure_room(path: Path, item_bytes: int, safe: str, margin: int = CHUNKED_MARGIN_BYTES) -> None:
    """StoreWriteError unless ``item_bytes`` plus the HDF5 ``margin`` fit beside ``path``; ``safe`` says
    what the user keeps (e.g. "the 12 pairs stored before are safe")."""
    needed, free = item_bytes + margin, free_bytes(Path(path))
    if free < needed:
        raise StoreWriteError(path, f"needs about {needed / 1e6:.1f} MB for its next item and {free / 1e6:.1f} MB are free; "
                              f"{safe}: free space and rerun the same command to resume")
