"""Every file and directory omg writes goes through here: atomic, checked first, never over what is not ours.

- :func:`atomic_write` (and the ``write_*_atomic`` helpers): a temporary sibling,
  flushed and fsynced, moved over the target with one ``os.replace``; readers
  see the old file or the new one, never half of one. Disk full becomes
  :class:`~omg_core.errors.DiskFullError` and the target is untouched.
- :func:`staged_directory`: the same for a directory (a checkpoint, a model
  export): built in a hidden sibling, swapped in with renames.
- :func:`check_output_file`: an output path is writable *before* the work that
  fills it starts (a probe file is created and removed).
- :func:`check_replaceable`: ``--overwrite`` only replaces a directory that
  carries omg's own marker and is not an input of the same command.
- :func:`save_safetensors`: safetensors bytes with a canonical header (sorted
  keys), so the same tensors give the same file byte for byte.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import uuid
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import IO, Any

from omg_core.errors import DiskFullError, OutputPathError, OverwriteRefusedError, disk_full

__all__ = [
    "atomic_path",
    "atomic_write",
    "canonical_safetensors",
    "check_output_file",
    "check_replaceable",
    "fsync_directory",
    "preallocate",
    "replace_directory",
    "save_safetensors",
    "staged_directory",
    "write_bytes_atomic",
    "write_json_atomic",
    "write_npy_atomic",
    "write_text_atomic",
]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def fsync_directory(path: str | os.PathLike) -> None:
    """Make a rename inside ``path`` durable (best effort: some filesystems refuse directory fsync)."""
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, *, mode: int | None = None) -> Iterator[IO[bytes]]:
    """Open a temporary file next to ``path`` for binary writing; on success it replaces ``path``.

    The data is flushed and fsynced, then moved into place with ``os.replace``,
    so readers never see a half-written file. On any error (disk full
    included, raised as :class:`DiskFullError`) the temporary file is removed
    and ``path`` is left as it was. The file gets ``mode`` (default: 0666 less
    the umask, as ``open`` would give it; ``mkstemp`` alone gives 0600).
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise_disk_full(exc, path)
        raise
    try:
        with os.fdopen(fd, "wb") as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp_name, (0o666 & ~_umask()) if mode is None else mode)
        os.replace(tmp_name, path)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp_name)
        full = disk_full(exc, path)
        if full is not None and full is not exc:
            raise full from exc
        raise


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """For writers that need a file *name* (encoders, exporters): yield a temporary path that replaces ``path``.

    The temporary file has ``path``'s suffix (writers pick the format by it);
    on error it is removed and ``path`` is untouched.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}")
        os.close(fd)
    except OSError as exc:
        raise_disk_full(exc, path)
        raise
    try:
        yield Path(tmp_name)
        with open(tmp_name, "rb+") as handle:
            os.fsync(handle.fileno())
        os.chmod(tmp_name, 0o666 & ~_umask())
        os.replace(tmp_name, path)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp_name)
        raise_disk_full(exc, path)
        raise


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    with atomic_write(path) as handle:
        handle.write(data)
    return Path(path)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: str | os.PathLike, data: Any, *, indent: int | None = 1, sort_keys: bool = False) -> Path:
    """JSON (UTF-8, no NaN, trailing newline), atomically."""
    text = json.dumps(data, indent=indent, sort_keys=sort_keys, allow_nan=False, ensure_ascii=False) + "\n"
    return write_text_atomic(path, text)


def write_npy_atomic(path: str | os.PathLike, array: Any) -> Path:
    import numpy as np

    with atomic_write(path) as handle:
        np.save(handle, np.ascontiguousarray(array), allow_pickle=False)
    return Path(path)


def preallocate(fd: int, size: int, path: object) -> None:
    """Reserve ``size`` bytes for a file that will be written through a memory map.

    A full disk then fails here with :class:`DiskFullError` instead of killing
    the process with SIGBUS when a mapped page cannot be backed.
    """
    if size <= 0 or not hasattr(os, "posix_fallocate"):
        return
    try:
        os.posix_fallocate(fd, 0, size)
    except OSError as exc:
        full = disk_full(exc, path)
        if full is not None:
            raise full from exc
        # EINVAL / EOPNOTSUPP: the filesystem cannot preallocate; the mapped writes go ahead unprotected


# --------------------------------------------------------------------------- safetensors


def canonical_safetensors(payload: bytes) -> bytes:
    """``payload`` (a safetensors file) with its JSON header re-written with sorted keys, same length.

    The safetensors writer keeps tensor entries and ``__metadata__`` in a hash
    map, so two saves of the same tensors can order the header differently;
    this makes the bytes a function of the content.
    """
    length = int.from_bytes(payload[:8], "little")
    header = json.loads(payload[8 : 8 + length])
    if "__metadata__" in header and isinstance(header["__metadata__"], dict):
        header["__metadata__"] = dict(sorted(header["__metadata__"].items()))
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode("utf-8")
    if len(text) > length:  # cannot happen for the writer's compact JSON; keep its bytes rather than fail
        return payload
    return payload[:8] + text + b" " * (length - len(text)) + payload[8 + length :]


def save_safetensors(tensors: Mapping[str, Any], path: str | os.PathLike, metadata: Mapping[str, str] | None = None) -> Path:
    """Write torch ``tensors`` as a safetensors file, atomically and byte-reproducibly."""
    from safetensors.torch import save

    payload = save(dict(tensors), metadata=dict(metadata) if metadata else None)
    return write_bytes_atomic(path, canonical_safetensors(payload))


# --------------------------------------------------------------------------- directories


def replace_directory(
    staging: Path,
    target: Path,
    *,
    is_ours: Callable[[Path], bool] | None = None,
    error: type[OverwriteRefusedError] = OverwriteRefusedError,
) -> None:
    """Move the finished ``staging`` directory to ``target``; an existing target is swapped out, then removed.

    ``is_ours(target)`` must hold for an existing, non-empty target (it carries
    our marker), otherwise :class:`OverwriteRefusedError`. A crash between the
    two renames leaves the old target under a hidden ``.NAME.old-*`` sibling,
    never a missing or mixed one without a copy.
    """
    if target.exists() or target.is_symlink():
        if target.is_dir() and not target.is_symlink():
            if any(target.iterdir()) and is_ours is not None and not is_ours(target):
                raise error(
                    f"{target}: exists and is not an omg checkpoint or dataset (no marker file); refusing to replace it"
                )
        elif is_ours is not None:
            raise error(f"{target}: exists and is not a directory; refusing to replace it")
        retired = target.with_name(f".{target.name}.old-{uuid.uuid4().hex[:8]}")
        os.replace(target, retired)
        os.replace(staging, target)
        fsync_directory(target.parent)
        shutil.rmtree(retired, ignore_errors=True)
    else:
        os.replace(staging, target)
        fsync_directory(target.parent)


@contextlib.contextmanager
def staged_directory(
    target: str | os.PathLike,
    *,
    is_ours: Callable[[Path], bool] | None = None,
    suffix: str = ".partial",
    error: type[OverwriteRefusedError] = OverwriteRefusedError,
) -> Iterator[Path]:
    """Yield a hidden empty sibling of ``target`` to fill; on success it becomes ``target`` (see replace_directory).

    On error the sibling is removed and ``target`` is untouched (disk full as
    :class:`DiskFullError`). Files created inside get normal permissions.
    """
    target = Path(target)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=suffix, dir=target.parent))
    except OSError as exc:
        raise_disk_full(exc, target)
        raise
    try:
        yield staging
        staging.chmod(0o777 & ~_umask())
        replace_directory(staging, target, is_ours=is_ours, error=error)
    except BaseException as exc:
        shutil.rmtree(staging, ignore_errors=True)
        full = disk_full(exc, target)
        if full is not None and full is not exc:
            raise full from exc
        raise


# --------------------------------------------------------------------------- checks before work


def check_output_file(path: str | os.PathLike, *, what: str = "output", suffixes: Iterable[str] = ()) -> Path:
    """Fail now, not after the work, if ``path`` cannot be written: creates its folder and a probe file there.

    Raises :class:`OutputPathError` naming the path and the reason (a folder on
    the way is a file, the folder is read-only or full, ``path`` is a directory,
    the suffix is not one of ``suffixes``).
    """
    path = Path(path)
    allowed = tuple(suffix.lower() for suffix in suffixes)
    if allowed and path.suffix.lower() not in allowed:
        raise OutputPathError(f"{what} {path}: expected a {' / '.join(allowed)} file, got suffix {path.suffix!r}")
    if path.is_dir():
        raise OutputPathError(f"{what} {path}: is a directory; give a file name")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".probe")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        full = disk_full(exc, path)
        if full is not None:
            raise full from exc
        reason = exc.strerror or str(exc)
        blocked = next((p for p in (path.parent, *path.parent.parents) if p.exists() and not p.is_dir()), None)
        if blocked is not None:
            reason = f"{blocked} is a file, not a folder"
        raise OutputPathError(f"{what} {path}: cannot write there ({reason}); nothing was generated") from None
    return path


def _inside(child: Path, parent: Path) -> bool:
    return child == parent or parent in child.parents


def check_replaceable(
    out: str | os.PathLike,
    *,
    overwrite: bool,
    is_ours: Callable[[Path], bool],
    inputs: Iterable[str | os.PathLike] = (),
    what: str = "directory",
    error: type[OverwriteRefusedError] = OverwriteRefusedError,
) -> None:
    """May ``out`` be written? It must not exist, or ``overwrite`` is set and it is ours and no input.

    ``is_ours(out)`` says whether ``out`` carries omg's marker (a dataset
    manifest, a run file). An ``out`` that is or contains one of ``inputs`` is
    refused even with ``overwrite`` (and even when it does not exist yet):
    replacing it would delete what the command reads.
    """
    out = Path(out)
    resolved = out.resolve()
    for source in inputs:
        source_path = Path(source).resolve()
        if _inside(source_path, resolved):  # replacing out would delete the input
            relation = "is" if source_path == resolved else "contains"
            raise error(
                f"--out {out} {relation} the input {source}; choose an --out that is not one of the command's "
                "inputs (nor a folder holding one)"
            )
    if not (out.exists() or out.is_symlink()):
        return
    if not overwrite:
        raise error(f"{out}: already exists (pass --overwrite to replace it)")
    empty_dir = out.is_dir() and not out.is_symlink() and not any(out.iterdir())
    if not empty_dir and not (out.is_dir() and not out.is_symlink() and is_ours(out)):
        raise error(
            f"{out}: exists and is not an omg {what} (no marker file); --overwrite only replaces what omg wrote. "
            "Move or delete it yourself, or choose another --out"
        )


def raise_disk_full(exc: BaseException, path: object) -> None:
    """Re-raise ``exc`` as :class:`DiskFullError` when it is one (for code outside the helpers above)."""
    full = disk_full(exc, path)
    if full is not None and full is not exc:
        raise full from exc


__all__ += ["raise_disk_full", "DiskFullError"]
