"""Hugging Face hub access: offline unless the user asks for downloads.

A hub id in a model config (a text encoder) or given as ``--model`` is looked
up in the local Hugging Face cache only. Downloads happen only with
``omg --allow-download ...`` (or ``OMG_ALLOW_DOWNLOAD=1``), and never when
``HF_HUB_OFFLINE=1`` / ``TRANSFORMERS_OFFLINE=1``. Weights are only ever read
from safetensors files (:data:`SAFE_WEIGHTS`): ``pytorch_model.bin`` and other
pickles are refused, since unpickling a file can run arbitrary code.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

__all__ = [
    "ALLOW_DOWNLOAD_ENV",
    "downloads_allowed",
    "hub_kwargs",
    "load_frozen_text_model",
    "offline_hint",
    "refuse_pickled_weights",
]

ALLOW_DOWNLOAD_ENV = "OMG_ALLOW_DOWNLOAD"
_TRUE = {"1", "true", "yes", "on"}
_PICKLED = ("pytorch_model.bin", "pytorch_model.bin.index.json", "tf_model.h5", "model.ckpt.index", "flax_model.msgpack")


def _flag(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in _TRUE


def downloads_allowed() -> bool:
    """True only when the user allowed downloads and did not force offline mode (read at call time)."""
    if _flag("HF_HUB_OFFLINE") or _flag("TRANSFORMERS_OFFLINE"):
        return False
    return _flag(ALLOW_DOWNLOAD_ENV)


def hub_kwargs(*, weights: bool = False) -> dict[str, Any]:
    """Keyword arguments for ``from_pretrained`` / ``snapshot_download``: local files only unless allowed.

    ``weights=True`` adds ``use_safetensors=True`` (for model classes, not tokenizers or configs).
    """
    kwargs: dict[str, Any] = {} if downloads_allowed() else {"local_files_only": True}
    if weights:
        kwargs["use_safetensors"] = True
    return kwargs


def offline_hint() -> str:
    if downloads_allowed():
        return "from the Hugging Face hub; check the id, your network and your token"
    forced = [name for name in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE") if _flag(name)]
    if forced:
        return (
            f"offline ({forced[0]}=1): it is neither a local directory nor in the local Hugging Face cache; "
            "unset it and pass --allow-download to fetch it, or point to a local directory"
        )
    return (
        "offline: it is neither a local directory nor in the local Hugging Face cache. Pass --allow-download "
        f"(or set {ALLOW_DOWNLOAD_ENV}=1) to fetch it, or point to a local directory"
    )


def refuse_pickled_weights(directory: str | os.PathLike, what: str) -> None:
    """Raise :class:`~omg_core.errors.UntrustedFileError` when ``directory`` holds pickled weights and no safetensors."""
    from omg_core.errors import UntrustedFileError

    folder = Path(directory)
    if not folder.is_dir():
        return
    names = {entry.name for entry in folder.iterdir()}
    if any(name.endswith(".safetensors") or name == "model.safetensors.index.json" for name in names):
        return
    pickled = sorted(name for name in names if name in _PICKLED or name.endswith((".bin", ".pt", ".pth", ".ckpt")))
    if pickled:
        raise UntrustedFileError(
            f"{what} {folder}: only pickled weights ({', '.join(pickled)}); omg loads safetensors only, since "
            "unpickling can run code. Convert them once where you trust the file: "
            "AutoModel.from_pretrained(dir).save_pretrained(dir, safe_serialization=True)"
        )


def load_frozen_text_model(source: str, device: Any = "cpu") -> Any:
    """The Hugging Face text encoder at ``source`` (a directory or hub id), frozen, float32, in eval mode.

    The one loader of frozen text encoders (the text modality's and the text-motion
    evaluator's): T5-style checkpoints load as encoder-only classes (no decoder
    weights in memory), other encoder-decoders keep their encoder, BERT-style
    models load as they are. Safetensors weights only, offline unless downloads are
    allowed. The caller checks ``source`` for pickled weights first
    (:func:`refuse_pickled_weights`) and turns the loader's exceptions (transformers
    raises OSError, ValueError and hub errors) into its own message.
    """
    import torch
    from transformers import AutoConfig, AutoModel, AutoModelForTextEncoding
    from transformers.models.auto.modeling_auto import MODEL_FOR_TEXT_ENCODING_MAPPING_NAMES

    hf_config = AutoConfig.from_pretrained(source, **hub_kwargs())
    if hf_config.model_type in MODEL_FOR_TEXT_ENCODING_MAPPING_NAMES:
        model = AutoModelForTextEncoding.from_pretrained(source, config=hf_config, **hub_kwargs(weights=True))
    else:
        model = AutoModel.from_pretrained(source, config=hf_config, **hub_kwargs(weights=True))
        if getattr(model.config, "is_encoder_decoder", False):
            model = model.get_encoder()
    model.requires_grad_(False)
    return model.to(device=torch.device(device), dtype=torch.float32).eval()
