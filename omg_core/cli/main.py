"""The ``omg`` command line: one typer app, one module per command group.

Command-group modules are imported lazily by name so a broken optional
dependency in one group cannot take the whole CLI down.

Exit status: 0 success; 2 a user error (:class:`omg_core.errors.OMGError`,
a usage error, a full disk), shown as one line ``error: ...`` with no
traceback; 130 interrupted (Ctrl-C, SIGINT, or a KeyboardInterrupt raised
anywhere, plugins included); 1 an internal error (a bug), also one line.
``OMG_DEBUG=1`` adds the traceback to any of them.
"""

from __future__ import annotations

import importlib
import os
import sys
import traceback

import typer
import typer.core

from omg_core._version import __version__
from omg_core.errors import OMGError, disk_full

class _Interrupted(Exception):
    """A KeyboardInterrupt raised inside a command (Ctrl-C, or a plugin's code), carried past typer.

    Typer turns a KeyboardInterrupt into a silent exit status 130; omg says what happened.
    """


class _OMGGroup(typer.core.TyperGroup):
    def invoke(self, ctx):  # noqa: ANN001, ANN201 - click's signature
        try:
            return super().invoke(ctx)
        except KeyboardInterrupt as exc:
            raise _Interrupted() from exc


app = typer.Typer(
    name="omg",
    cls=_OMGGroup,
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
    "omg_core.cli.official",
    "omg_core.cli.eval",
    "omg_core.cli.serve",
    "omg_core.cli.doctor",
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
    allow_download: bool = typer.Option(
        False,
        "--allow-download",
        help="Let hub ids (a --model, a text encoder named in a config) be fetched from the Hugging Face hub; "
        "without it only local directories and the local HF cache are used (same as OMG_ALLOW_DOWNLOAD=1).",
    ),
) -> None:
    """OMG: omni-modal humanoid motion generation for the Unitree G1."""
    if allow_download:
        from omg_core.hub import ALLOW_DOWNLOAD_ENV

        os.environ[ALLOW_DOWNLOAD_ENV] = "1"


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


DEBUG_ENV = "OMG_DEBUG"
EXIT_USER_ERROR, EXIT_INTERNAL_ERROR, EXIT_INTERRUPTED = 2, 1, 130


def _debug() -> bool:
    return os.environ.get(DEBUG_ENV, "").strip().lower() in {"1", "true", "yes", "on"}


def _one_line(text: str) -> str:
    return " ".join(str(text).split()) or "(no message)"


def _report(message: str, exc: BaseException) -> None:
    if _debug():
        traceback.print_exception(type(exc), exc, exc.__traceback__, file=sys.stderr)
    typer.secho(message, fg=typer.colors.RED, err=True)


def main(argv: list[str] | None = None) -> int:
    try:
        # standalone_mode=False: click returns typer.Exit's code instead of calling sys.exit.
        result = app(args=argv, standalone_mode=False)
    except OMGError as exc:
        _report(f"error: {_one_line(exc)}", exc)
        return EXIT_USER_ERROR
    except typer.Exit as exc:
        return exc.exit_code
    except typer.Abort:  # click turns Ctrl-C during a prompt into Abort
        typer.secho("aborted", err=True)
        return EXIT_INTERRUPTED
    except (KeyboardInterrupt, _Interrupted) as exc:
        _report(
            "interrupted: stopped before finishing; files omg writes are replaced atomically, so nothing is "
            "half-written (rerun the command to finish; train and data build resume)",
            exc,
        )
        return EXIT_INTERRUPTED
    except Exception as exc:
        # Usage errors (typer bundles its own click in recent versions, so match by shape).
        if callable(getattr(exc, "show", None)) and isinstance(getattr(exc, "exit_code", None), int):
            exc.show()
            return exc.exit_code
        full = disk_full(exc, getattr(exc, "filename", None) or "a file")
        if full is not None:
            _report(f"error: {_one_line(full)}", exc)
            return EXIT_USER_ERROR
        if _debug():
            raise
        _report(
            f"error: internal error ({type(exc).__name__}: {_one_line(exc)}); this is a bug in omg or in a plugin. "
            f"Rerun with {DEBUG_ENV}=1 for the traceback and report it",
            exc,
        )
        return EXIT_INTERNAL_ERROR
    return result if isinstance(result, int) else 0


if __name__ == "__main__":
    sys.exit(main())
