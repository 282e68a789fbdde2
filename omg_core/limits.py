"""Bounds on everything a user hands omg, in one place (documented in docs/limits.md).

Every input has a bound, checked *before* memory is allocated or work starts:
an ``.npz`` header that claims 10^12 frames, a 4 MB zip bomb that inflates to
gigabytes, ``/dev/zero`` given as a motion file, ``--seconds 1e9``. Exceeding a
bound raises :class:`~omg_core.errors.LimitExceededError`, whose one-line
message names the input, the bound and the environment variable that raises
it, e.g.::

    error: song.wav: 7200.0 s of audio is more than the limit of 3600 s (audio_seconds);
    raise it with OMG_MAX_AUDIO_SECONDS=... (see docs/limits.md)

The readers here (:func:`read_bytes`, :func:`load_npz`, :func:`load_npy`)
are what every loader uses: they refuse anything that is not a regular file
(devices, FIFOs, directories), check sizes against the bounds, and never
unpickle (``allow_pickle=False``; object arrays are refused).
"""

from __future__ import annotations

import math
import os
import stat
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from omg_core.errors import ConfigError, InputFileError, LimitExceededError, UntrustedFileError

__all__ = [
    "LIMITS",
    "Limit",
    "check",
    "check_frames",
    "check_image",
    "check_seconds",
    "limit",
    "load_npy",
    "load_npz",
    "read_bytes",
    "read_json",
    "regular_file",
]

_MIB = 1 << 20


@dataclass(frozen=True)
class Limit:
    """A named bound: its default, unit, environment override and what it protects."""

    name: str
    default: float
    unit: str
    help: str

    @property
    def env(self) -> str:
        return f"OMG_MAX_{self.name.upper()}"


LIMITS: dict[str, Limit] = {
    limit.name: limit
    for limit in (
        Limit("generate_seconds", 3600, "s", "motion one `omg generate` / OMG.generate() call produces"),
        Limit("motion_frames", 2_000_000, "frames", "frames of one motion clip, read or resampled (18.5 h at 30 FPS)"),
        Limit("file_bytes", 2048 * _MIB, "bytes", "size of one input file read into memory (CSV, npz, npy, audio)"),
        Limit("decompressed_bytes", 2048 * _MIB, "bytes", "array bytes one .npz / .npy may hold once decompressed"),
        Limit("json_bytes", 256 * _MIB, "bytes", "size of one JSON file (configs, manifests, captions, sidecars)"),
        Limit("audio_seconds", 3600, "s", "length of one audio input"),
        Limit("image_pixels", 40_000_000, "pixels", "pixels of one image input (width x height)"),
    )
}


def limit(name: str) -> float:
    """The current value of bound ``name``: ``$OMG_MAX_<NAME>`` when set, else the default."""
    spec = LIMITS[name]
    text = os.environ.get(spec.env, "").strip()
    if not text:
        return spec.default
    try:
        value = float(text)
    except ValueError:
        raise ConfigError(f"{spec.env}={text!r}: expected a positive number of {spec.unit}") from None
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"{spec.env}={text!r}: expected a positive number of {spec.unit}")
    return value


def _format(value: float, unit: str) -> str:
    if unit == "bytes":
        for size, name in ((1 << 40, "TiB"), (1 << 30, "GiB"), (_MIB, "MiB")):
            if value >= size:
                return f"{value / size:.1f} {name}"
        return f"{int(value)} bytes"
    if unit == "s":
        return f"{value:g} s"
    return f"{int(value)} {unit}" if float(value).is_integer() else f"{value:g} {unit}"


def check(name: str, value: float, what: str) -> None:
    """Raise :class:`LimitExceededError` when ``value`` is above bound ``name`` (or not a finite number)."""
    spec = LIMITS[name]
    bound = limit(name)
    if isinstance(value, float) and not math.isfinite(value):
        raise LimitExceededError(f"{what}: {value} {spec.unit} is not a finite number", limit=name, env=spec.env)
    if value > bound:
        raise LimitExceededError(
            f"{what}: {_format(value, spec.unit)} is more than the limit of {_format(bound, spec.unit)} ({name}); "
            f"raise it with {spec.env}=... (see docs/limits.md)",
            limit=name,
            env=spec.env,
        )


def check_seconds(seconds: float, what: str) -> None:
    check("generate_seconds", float(seconds), what)


def check_frames(frames: int, what: str) -> None:
    check("motion_frames", int(frames), what)


def check_image(width: int, height: int, what: str) -> None:
    check("image_pixels", int(width) * int(height), f"{what} ({width}x{height})")


# --------------------------------------------------------------------------- files


def _kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISFIFO, "a FIFO (named pipe)"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def regular_file(path: str | os.PathLike, what: str = "input") -> int:
    """The size of ``path``, a regular file (symlinks followed); :class:`InputFileError` for anything else."""
    try:
        info = os.stat(path)
    except FileNotFoundError:
        raise InputFileError(f"{path}: cannot read file: no such file ({what})") from None
    except OSError as exc:
        raise InputFileError(f"{path}: cannot read file: {exc.strerror or exc} ({what})") from None
    if not stat.S_ISREG(info.st_mode):
        raise InputFileError(f"{path}: cannot read file: {_kind(info.st_mode)}, not a regular file ({what})")
    return int(info.st_size)


def read_bytes(path: str | os.PathLike, what: str = "input", *, bound: str = "file_bytes") -> bytes:
    """All bytes of the regular file ``path``, at most bound ``bound`` (checked before reading)."""
    size = regular_file(path, what)
    check(bound, size, f"{path}")
    cap = int(limit(bound))
    try:
        with open(path, "rb") as handle:
            data = handle.read(cap + 1)  # a file that grew since stat() still stops at the bound
    except OSError as exc:
        raise InputFileError(f"{path}: cannot read file: {exc.strerror or exc} ({what})") from None
    check(bound, len(data), f"{path}")
    return data


def read_json(path: str | os.PathLike, what: str = "JSON file") -> Any:
    """A JSON document from ``path`` (bounded, UTF-8); :class:`ConfigError` naming the file when it is not JSON."""
    import json

    data = read_bytes(path, what, bound="json_bytes")
    try:
        return json.loads(data.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a UTF-8 text file (undecodable byte at offset {exc.start}); expected {what}")
    except (json.JSONDecodeError, RecursionError) as exc:
        raise ConfigError(f"{path}: not valid JSON ({exc}); expected {what}") from None


# --------------------------------------------------------------------------- numpy


def _npy_header(handle: IO[bytes], where: str) -> tuple[tuple[int, ...], np.dtype, bool, int]:
    """(shape, dtype, fortran_order, header bytes) of the .npy stream at ``handle`` (nothing else is read)."""
    from numpy.lib import format as npy

    try:
        version = npy.read_magic(handle)
        if version == (1, 0):
            shape, fortran, dtype = npy.read_array_header_1_0(handle, max_header_size=10_000)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = npy.read_array_header_2_0(handle, max_header_size=10_000)
        else:
            raise ValueError(f"unsupported .npy version {version}")
    except Exception as exc:  # numpy's header parser raises ValueError, SyntaxError, tokenize.TokenError, ...
        raise InputFileError(f"{where}: not a readable .npy array ({type(exc).__name__}: {exc})") from None
    if dtype.hasobject:
        raise UntrustedFileError(
            f"{where} cannot be loaded without pickle (dtype {dtype} holds Python objects); omg never unpickles"
        )
    if any(int(n) < 0 for n in shape):
        raise InputFileError(f"{where}: negative dimension in shape {shape}")
    return tuple(int(n) for n in shape), dtype, bool(fortran), int(handle.tell())


def _nbytes(shape: tuple[int, ...], dtype: np.dtype) -> int:
    return math.prod(shape) * dtype.itemsize


def _read_array(handle: IO[bytes], shape: tuple[int, ...], dtype: np.dtype, fortran: bool, where: str) -> np.ndarray:
    nbytes = _nbytes(shape, dtype)
    flat = np.empty(math.prod(shape), dtype=dtype)  # the bound was checked: this is the one allocation
    view = memoryview(flat.view(np.uint8) if dtype.itemsize else flat).cast("B") if nbytes else None
    done = 0
    while done < nbytes:
        chunk = handle.read(min(nbytes - done, 1 << 24))
        if not chunk:
            raise InputFileError(f"{where}: truncated array ({done} of {nbytes} bytes for shape {shape})")
        view[done : done + len(chunk)] = chunk  # type: ignore[index]
        done += len(chunk)
    return flat.reshape(shape[::-1]).transpose() if fortran else flat.reshape(shape)


def load_npy(path: str | os.PathLike, what: str = ".npy array", *, mmap: bool = False) -> np.ndarray:
    """A ``.npy`` file: header checked against the file size and bound ``decompressed_bytes`` before loading."""
    size = regular_file(path, what)
    with open(path, "rb") as handle:
        shape, dtype, fortran, header = _npy_header(handle, str(path))
        nbytes = _nbytes(shape, dtype)
        if header + nbytes != size:
            raise InputFileError(
                f"{path}: the header declares {nbytes} bytes of {dtype} {shape}, the file holds {size - header}"
            )
        check("decompressed_bytes", nbytes, f"{path} ({what}, shape {shape})")
        if mmap:
            return np.load(path, mmap_mode="r", allow_pickle=False)
        return _read_array(handle, shape, dtype, fortran, str(path))


def load_npz(path: str | os.PathLike, what: str = ".npz archive") -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` (a zip of .npy), with each member's declared and decompressed size bounded.

    Checked before anything is inflated: the file size (``file_bytes``), every
    member's uncompressed size and the sum over members (``decompressed_bytes``),
    and that each .npy header agrees with its member's size. A zip bomb or a
    header that claims 10^12 rows is refused without allocating it.
    """
    size = regular_file(path, what)
    check("file_bytes", size, str(path))
    if size == 0:
        raise InputFileError(f"{path}: empty file ({what})")
    bound = limit("decompressed_bytes")
    arrays: dict[str, np.ndarray] = {}
    try:
        with zipfile.ZipFile(path) as archive:
            members = archive.infolist()
            total = sum(member.file_size for member in members)
            check("decompressed_bytes", total, f"{path} ({len(members)} member(s) once decompressed)")
            for member in members:
                name = member.filename[:-4] if member.filename.endswith(".npy") else member.filename
                where = f"{path}: array {name!r}"
                with archive.open(member) as handle:
                    shape, dtype, fortran, header = _npy_header(handle, where)
                    nbytes = _nbytes(shape, dtype)
                    if nbytes > bound:
                        check("decompressed_bytes", nbytes, f"{where} (shape {shape})")
                    if header + nbytes != member.file_size:
                        raise InputFileError(
                            f"{where}: the header declares {nbytes} bytes of {dtype} {shape}, the archive member "
                            f"holds {member.file_size - header}"
                        )
                    arrays[name] = _read_array(handle, shape, dtype, fortran, where)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, NotImplementedError, ValueError, OSError) as exc:
        if isinstance(exc, (InputFileError, LimitExceededError, UntrustedFileError)):
            raise
        raise InputFileError(f"{path}: not a readable .npz archive ({type(exc).__name__}: {exc})") from None
    return arrays


def path_confined(path: str | os.PathLike, root: str | os.PathLike, what: str) -> Path:
    """``root / path`` resolved, refusing absolute paths, ``..`` and symlinks that leave ``root``."""
    relative = Path(path)
    if relative.is_absolute() or ".." in relative.parts or not relative.parts:
        raise UntrustedFileError(f"{what} {str(path)!r}: must be a relative path inside {root}")
    base = Path(root).resolve()
    full = (base / relative).resolve()
    if full != base and base not in full.parents:
        raise UntrustedFileError(f"{what} {str(path)!r}: resolves to {full}, outside {base}")
    return full


__all__ += ["path_confined"]
