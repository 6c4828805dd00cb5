"""One run at a time per output folder: a second run gets a clear error, not a corrupt store."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["RunLock", "RunLockedError"]


class RunLockedError(RuntimeError):
    """Another process holds the output folder."""


class RunLock:
    """Exclusive, non-blocking ``flock`` on ``<out>/.datasetequity.lock``.

    The kernel drops the lock when its holder exits, however it exits (SIGKILL too), so a
    killed run never leaves a stale lock behind.
    """

    def __init__(self, folder):
        self.path = Path(folder) / ".datasetequity.lock"
        self._fd: int | None = None

    def __enter__(self) -> "RunLock":
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise RunLockedError(
                f"another datasetequity run (pid {holder}) is using {self.path.parent}; "
                "wait for it to finish or choose another --out"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        self._fd = fd
        return self

    def __exit__(self, *exc) -> None:
        import fcntl

        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None
