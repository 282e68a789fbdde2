"""``omg data verify``: every check a dataset can be put through, reported file by file."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omg_core.data.errors import DatasetError
from omg_core.errors import OMGError

__all__ = ["VerifyReport", "verify_dataset"]


@dataclass
class VerifyReport:
    """What :func:`verify_dataset` checked and found."""

    path: str
    ok: bool
    files: int = 0
    bytes: int = 0
    seconds: float = 0.0
    fingerprint: str | None = None
    problems: list[str] = field(default_factory=list)
    checks: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "ok": self.ok,
            "files": self.files,
            "bytes": self.bytes,
            "seconds": self.seconds,
            "fingerprint": self.fingerprint,
            "problems": self.problems,
            "checks": self.checks,
        }


def verify_dataset(root: str | os.PathLike[str]) -> VerifyReport:
    """Re-hash every file (no per-process cache), validate manifest, clips, segments, shards and the normalizer.

    Never raises for a damaged dataset: the problems are listed in the report
    (``ok`` False). Raises :class:`DatasetError` only when ``root`` is not a directory.
    """
    from omg_core.data.store import DatasetStore
    from omg_core.integrity import file_sha256

    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: no such dataset directory")
    begin = time.perf_counter()
    report = VerifyReport(path=str(root), ok=False)
    try:
        store = DatasetStore.open(root, verify="none")  # schema, confinement, clip and segment bounds
    except OMGError as exc:
        report.problems.append(str(exc))
        report.seconds = time.perf_counter() - begin
        return report
    report.checks += ["manifest schema and digest", "file names confined to the dataset", "clip rows inside shards",
                      "segments inside clips"]
    for name, record in store.manifest["files"].items():
        path = root / name
        report.files += 1
        size = path.stat().st_size
        report.bytes += size
        if size != record["size"]:
            report.problems.append(f"{path}: {size} bytes, the manifest says {record['size']}")
        elif file_sha256(path) != record["sha256"]:
            report.problems.append(f"{path}: SHA-256 differs from the manifest (file changed or damaged)")
    report.checks.append("size and SHA-256 of every file")
    try:
        store.normalizer  # noqa: B018  (loads and validates normalizer.safetensors)
        report.checks.append("normalizer readable and consistent")
    except OMGError as exc:
        report.problems.append(str(exc))
    report.fingerprint = store.fingerprint()
    report.ok = not report.problems
    report.seconds = time.perf_counter() - begin
    return report
