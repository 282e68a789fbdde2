"""``OMG.from_pretrained("…/sstep=090000.ckpt")``: an official checkpoint converted once into the user cache.

The converted directory lives under ``$OMG_CACHE_DIR/official/`` (default ``~/.cache/omg/official``),
named by the checkpoint's sha256 and the import options, and is written atomically; later loads of the
same file reuse it. The experiment defaults to the checkpoint's folder name (the release stores
``checkpoints/<size>/sstep=*.ckpt``), the statistics to :func:`~omg_core.official.find_official_stats`.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

from omg_core.errors import CheckpointError
from omg_core.model.pretrained import CONFIG_NAME, save_pretrained
from omg_core.official.checkpoint import _sha256, find_official_stats, import_official
from omg_core.official.experiments import OFFICIAL_EXPERIMENTS

__all__ = ["cache_root", "imported_checkpoint_dir"]


def cache_root() -> Path:
    """Where converted official checkpoints are kept."""
    base = os.environ.get("OMG_CACHE_DIR")
    root = Path(base) if base else Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "omg"
    return root / "official"


def imported_checkpoint_dir(
    path: str | os.PathLike,
    *,
    exp: str | None = None,
    stats: str | os.PathLike | None = None,
    num_heads: int | None = None,
    legacy_attention: str | None = None,
    **options: str,
) -> Path:
    """Our checkpoint directory for the official ``path`` (converted on first use)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such official checkpoint file")
    if exp is None and path.parent.name in OFFICIAL_EXPERIMENTS:
        exp = path.parent.name
    stats = Path(stats) if stats is not None else find_official_stats(path)
    if stats is None:
        raise CheckpointError(
            f"{path}: the official feature statistics (g1_125d_stats.json, in the official repository's assets/stats/) "
            "were not found next to the checkpoint; pass import_options={'stats': PATH} or set OMG_OFFICIAL_STATS"
        )
    key: dict[str, Any] = {
        "sha256": _sha256(path),
        "stats": _sha256(stats),
        "exp": exp,
        "num_heads": num_heads,
        "legacy_attention": legacy_attention,
        "options": dict(sorted(options.items())),
    }
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:24]
    target = cache_root() / f"{path.stem}-{digest}"
    if (target / CONFIG_NAME).is_file():
        return target
    result = import_official(
        path, stats=stats, exp=exp, num_heads=num_heads, options=options, legacy_attention=legacy_attention
    )
    save_pretrained(
        result.model,
        target,
        normalizer=result.normalizer,
        fps=result.config.fps,
        metadata=result.config.metadata,
        sampling_profile=result.config.sampling_profile,
        preset=result.config.preset,
    )
    return target
