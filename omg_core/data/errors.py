"""Errors of the data pipeline (all :class:`~omg_core.errors.OMGError`, shown by the CLI as one line)."""

from __future__ import annotations

from omg_core.errors import OMGError, OverwriteRefusedError

__all__ = ["ClipRejected", "DatasetError", "DatasetIncompleteError", "DatasetOverwriteError", "SourceError"]


class DatasetError(OMGError, ValueError):
    """A dataset directory is missing, malformed, or does not match its manifest."""


class DatasetIncompleteError(DatasetError):
    """The dataset was not (fully) built: no manifest, or a file it lists is missing or changed."""


class DatasetOverwriteError(DatasetError, OverwriteRefusedError):
    """``--out`` exists and may not be replaced: no ``--overwrite``, not an omg dataset, or an input of the build."""


class SourceError(OMGError, ValueError):
    """A source (folder, LeRobot root, captions file) cannot be read as a whole.

    Problems confined to one clip are not errors: the clip is rejected and the
    build report says why (see :class:`ClipRejected`).
    """


class ClipRejected(OMGError, ValueError):
    """One clip fails validation; the build records it in the report and goes on.

    ``kind`` is a short machine-readable reason (``non_finite``, ``joint_limit``,
    ``timestamp_gap``, ``broken_link``, ...); ``frame`` / ``column`` locate it
    when known.
    """

    def __init__(
        self,
        kind: str,
        message: str,
        *,
        frame: int | None = None,
        line: int | None = None,
        column: str | None = None,
    ) -> None:
        super().__init__(message)
        self.kind = kind
        self.message = message
        self.frame = frame
        self.line = line
        self.column = column
