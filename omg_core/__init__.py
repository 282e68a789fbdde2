"""OMG core: the modality-agnostic motion generation framework."""

from omg_core._version import __version__

__all__ = ["__version__"]
