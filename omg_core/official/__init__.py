"""Interoperability with the official OMG release (Tsinghua-MARS-Lab/OMG, MIT): its checkpoints, both ways.

The release's denoiser is one configuration of our :class:`~omg_core.model.dit.MotionDiT` (the
``official-*`` presets) plus the text, audio and human-reference plugins in their ``official``
variants; :func:`import_official` turns a Lightning ``.ckpt`` into our checkpoint directory, and
:func:`export_official` writes one back. See ``docs/official.md``.
"""

from omg_core.official.checkpoint import (
    ARCHITECTURE_KEY,
    LEGACY_ATTENTION_CONTRACTS,
    OfficialImport,
    architecture_contract,
    export_official,
    find_official_stats,
    import_official,
    official_import_options,
    read_official_checkpoint,
)
from omg_core.official.experiments import OFFICIAL_EXPERIMENTS, OfficialExperiment, official_experiment

__all__ = [
    "ARCHITECTURE_KEY",
    "LEGACY_ATTENTION_CONTRACTS",
    "OFFICIAL_EXPERIMENTS",
    "OfficialExperiment",
    "OfficialImport",
    "architecture_contract",
    "export_official",
    "find_official_stats",
    "import_official",
    "official_experiment",
    "official_import_options",
    "read_official_checkpoint",
]
