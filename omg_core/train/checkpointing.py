"""Training-state checkpoints: everything needed to continue a run bit-for-bit, with no pickle.

One checkpoint is a directory ``RUN/checkpoints/step-NNNNNNNN/``::

    model/                   a complete checkpoint directory (save_pretrained): load_pretrained() loads it
    optimizer.safetensors    every tensor of the optimizer state (keys "state.<param index>.<name>")
    ema.safetensors          the EMA shadow weights (when EMA is on)
    state.json               step, data position, LR schedule, optimizer hyper-parameters and scalar
                             state, EMA counter, metric window, every rank's RNG states, the TrainConfig,
                             the fingerprint of the data and modalities the run trains on
    SHA256SUMS               the content hash of every file above (written last)

It is written into a hidden temporary sibling and renamed into place in one
``os.replace``, so a run killed at any moment (SIGKILL included) leaves either
the complete checkpoint or none; :func:`prune_checkpoints` then keeps the
last K. Loading checks every hash: a checkpoint that was damaged later (a
flipped bit in the EMA weights, a truncated copy) is a
:class:`~omg_core.errors.CheckpointCorruptError`, and
:func:`load_latest_good_checkpoint` falls back to the newest one that is intact. RNG states are stored as JSON (Python's and NumPy's Mersenne Twister
words, torch generator states as hex), the optimizer's non-tensor state as
tagged JSON (tuples stay tuples).
"""

from __future__ import annotations

import os
import random
import re
import shutil
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file
from torch import Tensor

from omg_core._version import __version__
from omg_core.errors import CheckpointError
from omg_core.fileio import save_safetensors, staged_directory, write_json_atomic
from omg_core.integrity import verify_checksums, write_checksums

__all__ = [
    "CHECKPOINT_DIR",
    "STATE_NAME",
    "TrainingCheckpoint",
    "capture_rng_state",
    "checkpoint_name",
    "latest_checkpoint",
    "list_checkpoints",
    "load_latest_good_checkpoint",
    "load_training_checkpoint",
    "optimizer_state_from_flat",
    "optimizer_state_to_flat",
    "prune_checkpoints",
    "remove_stale_partials",
    "restore_rng_state",
    "save_training_checkpoint",
]

CHECKPOINT_DIR = "checkpoints"
STATE_NAME = "state.json"
MODEL_DIR = "model"
OPTIMIZER_NAME = "optimizer.safetensors"
EMA_NAME = "ema.safetensors"
STATE_FORMAT = "omg-training-state"
STATE_FORMAT_VERSION = 1
_STEP_PATTERN = re.compile(r"step-(\d+)")
_PARTIAL_SUFFIX = ".partial"


def checkpoint_name(step: int) -> str:
    return f"step-{step:08d}"


# --------------------------------------------------------------------------- JSON with tuples


def _to_json(value: Any) -> Any:
    if isinstance(value, tuple):
        return {"__tuple__": [_to_json(item) for item in value]}
    if isinstance(value, list):
        return [_to_json(item) for item in value]
    if isinstance(value, dict):
        return {str(key): _to_json(item) for key, item in value.items()}
    if isinstance(value, (bool, int, float, str)) or value is None:
        return value
    raise CheckpointError(f"cannot store {type(value).__name__} {value!r} in a training checkpoint")


def _from_json(value: Any) -> Any:
    if isinstance(value, dict):
        if set(value) == {"__tuple__"}:
            return tuple(_from_json(item) for item in value["__tuple__"])
        return {key: _from_json(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_from_json(item) for item in value]
    return value


# --------------------------------------------------------------------------- optimizer


def optimizer_state_to_flat(state_dict: dict[str, Any]) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """``optimizer.state_dict()`` -> (tensors for safetensors, JSON-able rest)."""
    tensors: dict[str, Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for index, entry in state_dict["state"].items():
        for name, value in entry.items():
            if isinstance(value, Tensor):
                tensors[f"state.{index}.{name}"] = value.detach().cpu().contiguous().clone()
            else:
                scalars.setdefault(str(index), {})[name] = _to_json(value)
    meta = {"param_groups": _to_json(state_dict["param_groups"]), "scalars": scalars}
    return tensors, meta


def optimizer_state_from_flat(tensors: dict[str, Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    """The inverse of :func:`optimizer_state_to_flat`; :class:`CheckpointError` for keys it did not write."""
    state: dict[int, dict[str, Any]] = {}
    try:
        for key, value in tensors.items():
            prefix, index, name = key.split(".", 2)
            if prefix != "state":
                raise ValueError(f"tensor {key!r} is not 'state.<index>.<name>'")
            state.setdefault(int(index), {})[name] = value
        for index, entry in meta.get("scalars", {}).items():
            state.setdefault(int(index), {}).update(_from_json(entry))
        return {"state": state, "param_groups": _from_json(meta["param_groups"])}
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise CheckpointError(f"malformed optimizer state in the checkpoint ({type(exc).__name__}: {exc})") from None


# --------------------------------------------------------------------------- RNG


def capture_rng_state() -> dict[str, Any]:
    """This process's global RNG states (Python, NumPy legacy, torch CPU and CUDA) as JSON-able data."""
    version, words, gauss = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state: dict[str, Any] = {
        "python": {"version": version, "state": list(words), "gauss_next": gauss},
        "numpy": {
            "kind": kind,
            "keys": np.asarray(keys, dtype=np.uint32).tolist(),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "torch": torch.get_rng_state().numpy().tobytes().hex(),
        "cuda": [],
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = [item.numpy().tobytes().hex() for item in torch.cuda.get_rng_state_all()]
    return state


def restore_rng_state(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state`."""
    try:
        python = state["python"]
        random.setstate((python["version"], tuple(python["state"]), python["gauss_next"]))
        numpy_state = state["numpy"]
        np.random.set_state(
            (
                numpy_state["kind"],
                np.asarray(numpy_state["keys"], dtype=np.uint32),
                numpy_state["pos"],
                numpy_state["has_gauss"],
                numpy_state["cached_gaussian"],
            )
        )
        torch.set_rng_state(torch.frombuffer(bytearray.fromhex(state["torch"]), dtype=torch.uint8).clone())
        cuda = state.get("cuda") or []
        if cuda and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(
                [torch.frombuffer(bytearray.fromhex(item), dtype=torch.uint8).clone() for item in cuda]
            )
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"RNG state in the checkpoint is malformed ({type(exc).__name__}: {exc})") from exc


# --------------------------------------------------------------------------- directories


def list_checkpoints(run_dir: str | os.PathLike) -> list[tuple[int, Path]]:
    """Complete checkpoints of a run, ``(step, path)`` in increasing step order."""
    root = Path(run_dir) / CHECKPOINT_DIR
    if not root.is_dir():
        return []
    found = []
    for entry in root.iterdir():
        match = _STEP_PATTERN.fullmatch(entry.name)
        if match and entry.is_dir() and (entry / STATE_NAME).is_file():
            found.append((int(match.group(1)), entry))
    return sorted(found)


def latest_checkpoint(run_dir: str | os.PathLike) -> Path | None:
    found = list_checkpoints(run_dir)
    return found[-1][1] if found else None


def prune_checkpoints(run_dir: str | os.PathLike, keep_last: int) -> list[Path]:
    """Delete all but the ``keep_last`` newest checkpoints; returns what was removed."""
    found = list_checkpoints(run_dir)
    removed = []
    for _, path in found[: max(0, len(found) - keep_last)]:
        shutil.rmtree(path, ignore_errors=True)
        removed.append(path)
    return removed


def remove_stale_partials(run_dir: str | os.PathLike) -> list[Path]:
    """Remove temporary directories a killed save left behind."""
    root = Path(run_dir) / CHECKPOINT_DIR
    if not root.is_dir():
        return []
    stale = [
        entry
        for entry in root.iterdir()
        if entry.name.startswith(".") and (entry.name.endswith(_PARTIAL_SUFFIX) or ".old-" in entry.name)
    ]
    for entry in stale:
        shutil.rmtree(entry, ignore_errors=True)
    return stale


@dataclass
class TrainingCheckpoint:
    """A loaded checkpoint: its directory, ``state.json`` and tensors."""

    path: Path
    state: dict[str, Any]
    optimizer_tensors: dict[str, Tensor]
    ema_tensors: dict[str, Tensor] | None

    @property
    def step(self) -> int:
        return int(self.state["step"])

    @property
    def model_dir(self) -> Path:
        return self.path / MODEL_DIR

    def optimizer_state_dict(self) -> dict[str, Any]:
        return optimizer_state_from_flat(self.optimizer_tensors, self.state["optimizer"])


def save_training_checkpoint(
    run_dir: str | os.PathLike,
    step: int,
    *,
    model: Any,
    optimizer_state: dict[str, Any],
    state: dict[str, Any],
    normalizer: Any = None,
    ema_tensors: dict[str, Tensor] | None = None,
    fps: float = 30.0,
    metadata: dict[str, Any] | None = None,
) -> Path:
    """Write checkpoint ``step`` of ``run_dir`` atomically and return its path.

    ``model`` is the unwrapped :class:`~omg_core.model.denoiser.OMGDenoiser`; ``state``
    the trainer's JSON-able state (data position, schedule, RNG, ...).
    """
    from omg_core.model.pretrained import save_pretrained

    root = Path(run_dir) / CHECKPOINT_DIR
    root.mkdir(parents=True, exist_ok=True)
    target = root / checkpoint_name(step)
    # the same step saved again (e.g. the final save of a resumed run) swaps the old one out
    with staged_directory(target, is_ours=lambda path: (path / STATE_NAME).is_file(), suffix=_PARTIAL_SUFFIX) as staging:
        save_pretrained(model, staging / MODEL_DIR, normalizer=normalizer, fps=fps, metadata=metadata)
        tensors, optimizer_meta = optimizer_state_to_flat(optimizer_state)
        save_safetensors(tensors, staging / OPTIMIZER_NAME, {"omg_version": __version__})
        if ema_tensors is not None:
            save_safetensors(ema_tensors, staging / EMA_NAME, {"omg_version": __version__})
        document = {
            "format": STATE_FORMAT,
            "format_version": STATE_FORMAT_VERSION,
            "omg_version": __version__,
            **_to_json(state),
            "step": int(step),
            "optimizer": optimizer_meta,
            "has_ema": ema_tensors is not None,
        }
        write_json_atomic(staging / STATE_NAME, document)
        write_checksums(staging)
    return target


def _load_safetensors(path: Path) -> dict[str, Tensor]:
    try:
        return load_file(path)
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: unreadable or truncated safetensors file ({exc})") from exc


def load_training_checkpoint(path: str | os.PathLike) -> TrainingCheckpoint:
    """Read a checkpoint directory written by :func:`save_training_checkpoint` (hashes checked, validated)."""
    from omg_core.errors import OMGError
    from omg_core.limits import read_json

    path = Path(path)
    state_path = path / STATE_NAME
    if not state_path.is_file():
        raise CheckpointError(f"{path}: not a training checkpoint (no {STATE_NAME})")
    verify_checksums(path, what="training checkpoint")
    try:
        state = read_json(state_path, "a training state")
    except OMGError as exc:
        raise CheckpointError(str(exc)) from None
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise CheckpointError(f"{state_path}: field 'format' must be {STATE_FORMAT!r}")
    version = state.get("format_version", 0)
    if not isinstance(version, int) or isinstance(version, bool):
        raise CheckpointError(f"{state_path}: field 'format_version' must be an integer, got {version!r}")
    if version > STATE_FORMAT_VERSION:
        raise CheckpointError(
            f"{state_path}: format_version {state['format_version']} is newer than this omg supports "
            f"({STATE_FORMAT_VERSION}); upgrade omg"
        )
    for key in ("step", "optimizer", "data", "rng"):
        if key not in state:
            raise CheckpointError(f"{state_path}: missing field {key!r}")
    if not isinstance(state["step"], int) or isinstance(state["step"], bool) or state["step"] < 0:
        raise CheckpointError(f"{state_path}: field 'step' must be a non-negative integer, got {state['step']!r}")
    if not isinstance(state["optimizer"], dict) or not isinstance(state["data"], dict):
        raise CheckpointError(f"{state_path}: fields 'optimizer' and 'data' must be objects")
    if not (path / MODEL_DIR).is_dir():
        raise CheckpointError(f"{path}: missing the {MODEL_DIR}/ weights directory")
    optimizer_path = path / OPTIMIZER_NAME
    if not optimizer_path.is_file():
        raise CheckpointError(f"{path}: missing {OPTIMIZER_NAME}")
    ema = None
    if state.get("has_ema"):
        ema_path = path / EMA_NAME
        if not ema_path.is_file():
            raise CheckpointError(f"{path}: state.json says has_ema but {EMA_NAME} is missing")
        ema = _load_safetensors(ema_path)
    checkpoint = TrainingCheckpoint(
        path=path,
        state=_from_json(state),
        optimizer_tensors=_load_safetensors(optimizer_path),
        ema_tensors=ema,
    )
    try:
        checkpoint.optimizer_state_dict()  # malformed optimizer state is damage too: found here, before resuming
    except CheckpointError as exc:
        raise CheckpointError(f"{optimizer_path}: {exc}") from None
    return checkpoint


def load_latest_good_checkpoint(
    run_dir: str | os.PathLike, *, notice: Callable[[str], None] | None = None
) -> TrainingCheckpoint | None:
    """The newest checkpoint of ``run_dir`` that loads and matches its hashes; None when there is none.

    A damaged newer checkpoint is moved aside to ``step-N.damaged-XXXX`` (kept,
    never deleted: it is the user's data) and ``notice`` says which one is used
    instead. Raises :class:`CheckpointError` when every checkpoint is damaged.
    """
    found = list_checkpoints(run_dir)
    errors: list[str] = []
    for step, path in reversed(found):
        try:
            checkpoint = load_training_checkpoint(path)
            from omg_core.model.pretrained import load_pretrained

            load_pretrained(checkpoint.model_dir)  # the weights too: hashes, names, shapes, finite values
        except CheckpointError as exc:
            errors.append(f"{path.name}: {exc}")
            aside = path.with_name(f"{path.name}.damaged-{uuid.uuid4().hex[:6]}")
            os.replace(path, aside)
            if notice is not None:
                notice(f"checkpoint {path.name} is damaged ({exc}); moved it to {aside.name}, trying the previous one")
            continue
        if errors and notice is not None:
            notice(f"resuming from {path.name}, the newest intact checkpoint")
        return checkpoint
    if errors:
        raise CheckpointError(
            f"{run_dir}: every checkpoint is damaged (moved aside as *.damaged-*): " + "; ".join(errors[:3])
        )
    return None
