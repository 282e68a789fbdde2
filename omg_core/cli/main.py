"""The ``omg`` command line: one typer app, one module per command group.

Command-group modules are imported lazily by name so a broken optional
dependency in one group cannot take the whole CLI down; known user errors
(:class:`omg_core.errors.OMGError`) become one-line messages.
"""

from __future__ import annotations

import importlib
import sys

import typer

from omg_core._version import __version__
from omg_core.errors import OMGError

app = typer.Typer(
    name="omg",
    help="OMG: omni-modal humanoid motion generation for the Unitree G1.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# (module, attribute, group name or None for top-level commands registered by the module)
COMMAND_MODULES: list[str] = [
    "omg_core.cli.motion",
    "omg_core.cli.plugins",
    "omg_core.cli.track",
    "omg_core.cli.render",
    "omg_core.cli.data",
    "omg_core.cli.train",
    "omg_core.cli.generate",
    "omg_core.cli.bench",
    "omg_core.cli.export",
    "omg_core.cli.eval",
    "omg_core.cli.serve",
]


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"omg {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version_callback, is_eager=True, help="Print the omg version and exit."
    ),
) -> None:
    """OMG: omni-modal humanoid motion generation for the Unitree G1."""


def _register_commands() -> None:
    for module_name in COMMAND_MODULES:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name == module_name:
                continue  # group not present in this build
            raise
        module.register(app)


_register_commands()


def main(argv: list[str] | None = None) -> int:
    try:
        # standalone_mode=False: click returns typer.Exit's code instead of calling sys.exit.
        result = app(args=argv, standalone_mode=False)
    except OMGError as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        return 2
    except typer.Exit as exc:
        return exc.exit_code
    except typer.Abort:
        typer.secho("aborted", err=True)
        return 1
    except Exception as exc:
        # Usage errors (typer bundles its own click in recent versions, so match by shape).
        if callable(getattr(exc, "show", None)) and isinstance(getattr(exc, "exit_code", None), int):
            exc.show()
            return exc.exit_code
        raise
    return result if isinstance(result, int) else 0


if __name__ == "__main__":
    sys.exit(main())
