"""One writer per output: an exclusive advisory lock in a file beside it (OUTPUT.lock), which the kernel
drops when its holder dies, so a killed run never leaves a stale lock. The lock file is opened as every
file beside an output is (newfile.open_nofollow): a symbolic link planted there is refused, never followed
and its target overwritten. A run that ends removes its lock file, while it still holds the lock; a writer
that opened the file just before is then holding a lock on a removed file, sees that, and opens the new one."""

from __future__ import annotations

import errno
import fcntl
import os
import socket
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
        for _ in range(100):  # another writer can remove the file between our open and our lock at most a few times
            self.fd = self._lock_file()
            if self._still_at_path():
                break
            os.close(self.fd)  # its holder removed it as it ended: lock the file now at the path
        else:
            raise DatasetError(self.path, "was removed and made again 100 times while it was being locked")
        try:
            os.ftruncate(self.fd, 0)
            # "PID HOST": for the message of a second writer, and for readers to tell a live writer (writer_is_live)
            os.pwrite(self.fd, f"{os.getpid()} {socket.gethostname()}".encode(), 0)
        except OSError as exc:  # a full disk: the lock holds without the pid; say so rather than fail
            if exc.errno != errno.ENOSPC:
                self.release()
                raise DatasetError(self.path, f"cannot be written ({exc.strerror})") from None

    def _lock_file(self) -> int:
        """The lock file opened (made if need be) and locked: its descriptor."""
        try:
            # not cleared first as a temporary file is: a second writer must find the holder's lock file
            fd = open_nofollow(self.path, os.O_RDWR | os.O_CREAT, "a lock file")
        except OSError as exc:
            raise DatasetError(self.path, f"cannot be created ({exc.strerror}): is the folder writable?") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid, host = _holder(fd)
            os.close(fd)
            where = f" on {host}" if host and host != socket.gethostname() else ""
            raise DatasetError(self.output, f"is being written by another process (pid {pid or 'unknown'}{where}); wait "
                               "for it or use another --output") from None
        return fd

    def _still_at_path(self) -> bool:
        """Whether the locked file is the one at the lock's path (not one its last holder removed)."""
        try:
            at_path = os.stat(self.path, follow_symlinks=False)
        except FileNotFoundError:
            return False
        mine = os.fstat(self.fd)
        return (at_path.st_dev, at_path.st_ino) == (mine.st_dev, mine.st_ino)

    def release(self) -> None:
        if self.fd is not None:
            try:
                os.unlink(self.path)  # while locked: whoever locks the old file after this sees it gone
            except OSError:
                pass  # a read-only or vanished folder: the lock file stays, as harmless as before
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None


def writer_is_live(output: str | Path) -> bool:
    """Whether a writer holds OUTPUT's lock now, tested without taking it (a reader holding it even for a moment
    could make a writer starting then fail): the lock file is there and names a running process of this machine, or
    a process of another one (whose pids cannot be asked here). A writer that ends removes its lock file and a
    killed one leaves the pid of a process gone. A lock file without a pid
    (a writer that has just made it, or one on a full disk) counts as live."""
    try:
        fd = os.open(lock_path(output), os.O_RDONLY | os.O_NOFOLLOW)
    except OSError:
        return False  # no lock file, or a planted link that no writer can lock
    try:
        pid, host = _holder(fd)
    finally:
        os.close(fd)
    if host and host != socket.gethostname():
        return True  # a writer on another machine (shards on a shared file system): its pid says nothing here
    return not pid.isdigit() or _running(int(pid))


def _holder(fd: int) -> tuple[str, str]:
    """(pid, host) a lock file names; host is "" in a lock file of an earlier version (the pid alone)."""
    pid, _, host = os.pread(fd, 320, 0).decode(errors="replace").strip().partition(" ")
    return pid, host.strip()


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True
