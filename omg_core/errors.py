"""Exceptions users see. The CLI prints these as one-line messages (no traceback)."""

from __future__ import annotations


class OMGError(Exception):
    """Base class for errors caused by user input (files, configs, arguments)."""


class MotionFormatError(OMGError, ValueError):
    """A motion file has the wrong layout or values; the message names file, frame and column."""


class CheckpointError(OMGError, ValueError):
    """A checkpoint directory is missing, truncated, or does not match its config."""


class PluginError(OMGError):
    """A plugin failed to load or registered an invalid modality."""


class ConfigError(OMGError, ValueError):
    """A configuration file or option is invalid."""
