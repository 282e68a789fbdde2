"""Exceptions users see. The CLI prints these as one-line messages (no traceback) and exits with status 2.

One class per kind of user mistake, so callers (and tests) can tell them apart;
every message names the file, field or option and what was expected. Set
``OMG_DEBUG=1`` to get the traceback as well.
"""

from __future__ import annotations

import errno


class OMGError(Exception):
    """Base class for errors caused by user input (files, configs, arguments)."""


class MotionFormatError(OMGError, ValueError):
    """A motion file has the wrong layout or values; the message names file, frame and column."""


class CheckpointError(OMGError, ValueError):
    """A checkpoint directory is missing, truncated, or does not match its config."""


class CheckpointCorruptError(CheckpointError):
    """A checkpoint's files do not match the content hashes written with it (bit rot, a partial copy, an edit)."""


class PluginError(OMGError):
    """A plugin failed to load or registered an invalid modality."""


class ConfigError(OMGError, ValueError):
    """A configuration file or option is invalid."""


class LimitExceededError(OMGError, ValueError):
    """An input is larger than a documented bound (see :mod:`omg_core.limits` and docs/limits.md).

    ``limit`` is the bound's name, ``env`` the environment variable that raises it.
    """

    def __init__(self, message: str, *, limit: str = "", env: str = "") -> None:
        super().__init__(message)
        self.limit = limit
        self.env = env


class InputFileError(OMGError, ValueError):
    """An input path is missing, not a regular file (a device, a FIFO, a directory) or cannot be read."""


class OutputPathError(OMGError, ValueError):
    """An output path cannot be written (its folder is a file, read-only, ...); checked before any work."""


class OverwriteRefusedError(OMGError, ValueError):
    """``--overwrite`` names something omg did not create, or an input of the same command."""


class CheckpointOverwriteError(CheckpointError, OverwriteRefusedError):
    """A save would replace a directory that is not an omg checkpoint."""


class RunLockedError(OMGError, RuntimeError):
    """Another omg process is writing the same run or dataset directory."""


class ResumeMismatchError(OMGError, ValueError):
    """``--resume`` with data or modalities other than the run started with (``--force-resume`` overrides)."""


class UntrustedFileError(OMGError, ValueError):
    """A path escapes the folder it must stay in, or a file needs a loader that could run code (pickle)."""


class DiskFullError(OMGError, OSError):
    """The disk (or quota) filled up while writing; what was there before is untouched."""


DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})


def disk_full(exc: BaseException, path: object) -> DiskFullError | None:
    """A :class:`DiskFullError` for ``exc`` when it is an out-of-space ``OSError``, else None."""
    if isinstance(exc, DiskFullError):
        return exc
    if isinstance(exc, OSError) and exc.errno in DISK_FULL_ERRNOS:
        error = DiskFullError(
            f"{path}: no space left on the device while writing ({exc.strerror}); nothing was replaced, "
            "free some space and run the command again"
        )
        error.errno = exc.errno
        return error
    return None
