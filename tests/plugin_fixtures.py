"""Access to the fixture plugin packages under tests/fixtures/plugins for in-process use."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

FIXTURES = Path(__file__).parent / "fixtures" / "plugins"


def constant_plugin_module():
    """The ``omg_plugin_constant`` module (modalities ``constant`` (frame) and ``tag`` (context))."""
    path = str(FIXTURES / "omg-constant")
    if path not in sys.path:
        sys.path.insert(0, path)
    return importlib.import_module("omg_plugin_constant")
