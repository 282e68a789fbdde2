"""One writer per run or dataset directory: an advisory ``flock`` on the directory itself.

The lock is held on an open file descriptor of the directory, so the kernel
drops it when the process ends however it ends (``kill -9`` included): there is
no stale lock file to clean up, and nothing is added to the directory. A
second ``omg train --out RUN`` (or ``omg data build`` of the same dataset)
fails at once with :class:`~omg_core.errors.RunLockedError` instead of
writing into the same files. The holder's pid and command are kept in
memory only; the message names the directory.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

from omg_core.errors import RunLockedError

__all__ = ["DirectoryLock", "locked_directory"]

try:  # POSIX; elsewhere the lock is a no-op (documented in docs/reliability.md)
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]


class DirectoryLock:
    """An exclusive, non-blocking lock on ``path`` (a directory that must exist), held until :meth:`release`."""

    def __init__(self, path: str | os.PathLike, *, what: str = "directory") -> None:
        self.path = Path(path)
        self.what = what
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> DirectoryLock:
        if self._fd is not None or fcntl is None:
            return self
        fd = os.open(self.path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | getattr(os, "O_CLOEXEC", 0))
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise RunLockedError(
                f"{self.path}: another omg process is writing this {self.what} right now; wait for it to finish "
                "(or stop it), or choose another --out"
            ) from None
        except OSError:  # a filesystem without flock (some network mounts): go on unlocked
            os.close(fd)
            return self
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._fd)  # closing the descriptor releases the flock
            self._fd = None

    def __enter__(self) -> DirectoryLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:  # pragma: no cover - a safety net; callers release explicitly
        self.release()


@contextlib.contextmanager
def locked_directory(path: str | os.PathLike, *, what: str = "directory") -> Iterator[DirectoryLock]:
    """Create ``path`` if needed and hold its lock for the ``with`` block."""
    Path(path).mkdir(parents=True, exist_ok=True)
    with DirectoryLock(path, what=what) as lock:
        yield lock
