"""Small text outputs (pairs files, reports, metrics) written whole or not at all: into a file beside
the target, fsynced, then renamed onto it, so a kill or a full disk never leaves half a file that
reads as a shorter, valid one (half a pairs file is a smaller evaluation set, silently). The file beside
it is created as every temporary file is (newfile.create_new): a link planted there is never followed."""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import StoreWriteError
from .newfile import create_new


def write_text_atomic(path: str | Path, text: str) -> Path:
    path = Path(path)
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
