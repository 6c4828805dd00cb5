"""One run at a time per output folder: a second run gets a clear error, not a corrupt store."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["RunLock", "RunLockedError", "detach_from_parent"]

# Lock descriptors this process holds: a forked child (a decode worker) closes its copies, so
# that only this process's own life decides when the lock is released.
_HELD: set[int] = set()
_HOLDER = {"pid": None}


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

        folder = self.path.parent
        if folder.exists() and not folder.is_dir():
            raise NotADirectoryError(f"the output folder {str(folder)!r} (--out) is a file; expected a folder to write the run into")
        for parent in folder.parents:
            if parent.exists():
                if not parent.is_dir():
                    raise NotADirectoryError(f"the output folder {str(folder)!r} (--out) is inside {str(parent)!r}, which is a file")
                break
        folder.mkdir(parents=True, exist_ok=True)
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
        _HELD.add(fd)
        _HOLDER["pid"] = os.getpid()
        return self

    def __exit__(self, *exc) -> None:
        import fcntl

        if self._fd is not None:
            _HELD.discard(self._fd)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def detach_from_parent() -> None:
    """Run first in a forked helper process (a DataLoader decode worker).

    - Closes the inherited copies of the parent's lock descriptors: a ``flock`` lasts while
      any descriptor of it is open, so a worker orphaned by a ``kill -9`` of its parent kept
      the output folder locked for seconds after.
    - Asks the kernel to kill it when its parent dies (Linux ``PR_SET_PDEATHSIG``).
    - Ignores SIGINT and SIGTERM: Ctrl-C, ``scancel`` and systemd signal the whole process
      group, and the parent stops the run in order (finishing its batch, keeping what was
      embedded) and then ends its workers itself.
    """
    import signal

    for fd in list(_HELD):
        try:
            os.close(fd)
        except OSError:
            pass
    _HELD.clear()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    parent = _HOLDER["pid"]
    if parent is not None and os.getppid() != parent:  # the parent died before the death signal was armed
        os._exit(0)
