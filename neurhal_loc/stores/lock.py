"""One writer per output: an exclusive advisory lock in a file beside it (OUTPUT.lock), which the kernel
drops when its holder dies, so a killed run never leaves a stale lock. The lock file is opened as every
file beside an output is (newfile.open_nofollow): a symbolic link planted there is refused, never followed
and its target overwritten."""

from __future__ import annotations

import errno
import fcntl
import os
from pathlib import Path

from ..errors import DatasetError
from ..naming import lock_path
from .newfile import open_nofollow


class OutputLock:
    """Held from construction to ``release()``; a second writer of the same output gets a DatasetError
    naming the holder's pid."""

    def __init__(self, output: str | Path):
        self.output = Path(output)
        self.path = lock_path(output)
        try:
            # not cleared first as a temporary file is: a second writer must find the holder's lock file
            self.fd = open_nofollow(self.path, os.O_RDWR | os.O_CREAT, "a lock file")
        except OSError as exc:
            raise DatasetError(self.path, f"cannot be created ({exc.strerror}): is the folder writable?") from None
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(self.fd, 64, 0).decode(errors="replace").strip() or "unknown"
            os.close(self.fd)
            raise DatasetError(self.output, f"is being written by another process (pid {holder}); wait for it or use "
                               "another --output") from None
        try:
            os.ftruncate(self.fd, 0)
            os.pwrite(self.fd, str(os.getpid()).encode(), 0)  # for the message of a second writer
        except OSError as exc:  # a full disk: the lock holds without the pid; say so rather than fail
            if exc.errno != errno.ENOSPC:
                self.release()
                raise DatasetError(self.path, f"cannot be written ({exc.strerror})") from None

    def release(self) -> None:
        if self.fd is not None:
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None
