"""Content hashes: ``SHA256SUMS`` files for checkpoints and model directories, verified once per process.

A checkpoint or model directory written by omg carries ``SHA256SUMS`` (the
format of ``sha256sum``, so ``sha256sum -c SHA256SUMS`` checks it too), listing
every other file in it. It is written last, inside the staging directory, so
a directory either has a complete list or none. Loading verifies it: a
bit-flipped weight, a truncated copy or an edited config is a
:class:`~omg_core.errors.CheckpointCorruptError` naming the file, not a model
that silently computes something else. Directories written before hashes
existed (no ``SHA256SUMS``) load as before.

A file that verified once is not hashed again in the same process while its
size, mtime and inode stay the same (:func:`verified_once`).
"""

from __future__ import annotations

import hashlib
import os
import re
import threading
from collections.abc import Iterable
from pathlib import Path

from omg_core.errors import CheckpointCorruptError

__all__ = [
    "CHECKSUMS_NAME",
    "file_record",
    "file_sha256",
    "quick_sha256",
    "verified_once",
    "verify_checksums",
    "write_checksums",
]

CHECKSUMS_NAME = "SHA256SUMS"
_LINE = re.compile(r"^([0-9a-f]{64}) [ *](.+)$")
_VERIFIED: set[tuple[str, int, int, int, str]] = set()
_LOCK = threading.Lock()
_QUICK_BYTES = 1 << 20


def file_sha256(path: str | os.PathLike, chunk: int = 1 << 22) -> str:
    """Hex SHA-256 of a file's bytes, read in 4 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def quick_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of (size, first MiB, last MiB): catches truncation and most damage without reading everything."""
    size = os.stat(path).st_size
    digest = hashlib.sha256(str(size).encode("ascii"))
    with open(path, "rb") as handle:
        digest.update(handle.read(_QUICK_BYTES))
        if size > _QUICK_BYTES:
            handle.seek(max(_QUICK_BYTES, size - _QUICK_BYTES))
            digest.update(handle.read(_QUICK_BYTES))
    return digest.hexdigest()


def file_record(path: str | os.PathLike) -> dict[str, int | str]:
    """Size, full and quick SHA-256 of one file, as dataset manifests and ``executed/index.json`` list it."""
    return {"size": os.stat(path).st_size, "sha256": file_sha256(path), "quick_sha256": quick_sha256(path)}


def _identity(path: Path, sha256: str) -> tuple[str, int, int, int, str]:
    info = path.stat()
    return (str(path.resolve()), info.st_size, info.st_mtime_ns, info.st_ino, sha256)


def verified_once(path: str | os.PathLike, sha256: str) -> bool:
    """Does ``path`` hash to ``sha256``? Hashed at most once per process while the file is unchanged."""
    path = Path(path)
    key = _identity(path, sha256)
    with _LOCK:
        if key in _VERIFIED:
            return True
    if file_sha256(path) != sha256:
        return False
    with _LOCK:
        _VERIFIED.add(key)
    return True


def write_checksums(directory: str | os.PathLike, names: Iterable[str] | None = None) -> Path:
    """Write ``directory/SHA256SUMS`` for ``names`` (default: every file below, sorted; POSIX relative paths)."""
    from omg_core.fileio import write_text_atomic

    root = Path(directory)
    if names is None:
        names = sorted(
            path.relative_to(root).as_posix()
            for path in root.rglob("*")
            if path.is_file() and not path.is_symlink() and path.name != CHECKSUMS_NAME
        )
    lines = [f"{file_sha256(root / name)}  {name}\n" for name in sorted(names)]
    return write_text_atomic(root / CHECKSUMS_NAME, "".join(lines))


def read_checksums(directory: str | os.PathLike) -> dict[str, str] | None:
    """``{relative path: sha256}`` of ``directory/SHA256SUMS``; None when the directory has none (older omg)."""
    root = Path(directory)
    path = root / CHECKSUMS_NAME
    if not path.is_file():
        return None
    try:
        text = path.read_bytes()[: 1 << 20].decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise CheckpointCorruptError(f"{path}: unreadable checksum list ({exc})") from None
    entries: dict[str, str] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        match = _LINE.match(line)
        name = match.group(2) if match else ""
        if not match or name.startswith("/") or ".." in Path(name).parts:
            raise CheckpointCorruptError(f"{path}: line {number} is not '<sha256>  <relative path>'")
        entries[name] = match.group(1)
    return entries


def verify_checksums(directory: str | os.PathLike, *, what: str = "checkpoint") -> bool:
    """Check every file listed in ``directory/SHA256SUMS``; False when there is no list (nothing to check).

    Raises :class:`CheckpointCorruptError` naming the first file that is missing or differs.
    """
    root = Path(directory)
    entries = read_checksums(root)
    if entries is None:
        return False
    for name, expected in entries.items():
        path = root / name
        if not path.is_file():
            raise CheckpointCorruptError(f"{path}: missing (listed in {CHECKSUMS_NAME}: the {what} is incomplete)")
        if not verified_once(path, expected):
            raise CheckpointCorruptError(
                f"{path}: content differs from its hash in {root / CHECKSUMS_NAME} (damaged or edited {what})"
            )
    return True
