"""Shared typer option aliases (one definition per recurring option)."""

from __future__ import annotations

from typing import Annotated

import typer

JsonOption = Annotated[bool, typer.Option("--json", help="Print the result as JSON on stdout instead of a table.")]
RobotOption = Annotated[
    str | None,
    typer.Option(
        "--robot",
        help="MJCF file of the G1 to use (default: $OMG_G1_MJCF, else the G1 description shipped with omg).",
    ),
]
