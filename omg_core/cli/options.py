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
SamplerOption = Annotated[
    str | None,
    typer.Option(
        "--sampler",
        help="NAME[-STEPS][:SPACING][@LOW-HIGH]: ddim or dpmpp_2m, e.g. ddim-10:official, dpmpp_2m-10@0-700 "
        "(CFG only at timesteps 0..700); default: the sampling profile's.",
    ),
]
