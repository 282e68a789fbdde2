"""``python -m omg_core ...``: the ``omg`` command line without the console script (same commands and options)."""

from __future__ import annotations

import sys

from omg_core.cli.main import main

if __name__ == "__main__":
    sys.exit(main())
