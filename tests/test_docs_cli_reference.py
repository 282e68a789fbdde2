"""docs/cli.md is generated from the typer app: it must be current, and every option must have help text."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Annotated

import typer

from omg_core.cli import reference

ROOT = Path(__file__).resolve().parents[1]
CLI_DOC = ROOT / "docs" / "cli.md"


def _generate(env_overrides: dict[str, str]) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, **env_overrides}
    return subprocess.run(
        [sys.executable, "-m", "omg_core.cli.reference", "--stdout"],
        check=False,
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_cli_reference_is_current() -> None:
    result = _generate({})
    assert result.returncode == 0, result.stderr
    assert result.stdout == CLI_DOC.read_text(encoding="utf-8"), (
        "docs/cli.md is stale: run `python -m omg_core.cli.reference`"
    )


def test_cli_reference_ignores_terminal_and_plugin_selection() -> None:
    """Terminal width, colour and the user's plugin allow/deny lists do not change the page."""
    result = _generate({"COLUMNS": "37", "TERM": "xterm-256color", "OMG_PLUGINS": "", "OMG_DISABLE_PLUGINS": "text"})
    assert result.returncode == 0, result.stderr
    assert result.stdout == CLI_DOC.read_text(encoding="utf-8")


def test_every_command_of_the_app_is_documented() -> None:
    docs = reference.collect()
    assert reference.missing_help(docs) == []
    page = CLI_DOC.read_text(encoding="utf-8")
    paths = {doc.path for doc in docs}
    for expected in ("omg data build", "omg data info", "omg data filter", "omg eval train-evaluator",
                     "omg export onnx", "omg plugins list", "omg motion info", "omg generate", "omg bench"):
        assert expected in paths
    for doc in docs:
        assert f"`{doc.path}`" in page
        for param in doc.params:
            assert f"`{param.names}`" in page, f"{doc.path}: {param.names}"


def test_missing_help_is_caught() -> None:
    """The check fails for an option or a command without help (so the test above can fail)."""
    app = typer.Typer()

    @app.command("helped")
    def helped(value: Annotated[int, typer.Option("--value", help="A value.")] = 1) -> None:
        """Has help."""

    @app.command("bare")
    def bare(value: Annotated[int, typer.Option("--value")] = 1) -> None:
        pass

    problems = reference.missing_help(reference.collect(typer.main.get_command(app)))
    assert "omg bare: the command has no help text" in problems
    assert "omg bare: --value" in problems
    assert not any(problem.startswith("omg helped") for problem in problems)


def test_rendering_shows_type_default_and_constraints() -> None:
    app = typer.Typer()

    @app.command("cmd")
    def cmd(
        src: Annotated[list[Path], typer.Argument(help="Sources.")],
        steps: Annotated[int, typer.Option("--steps", min=1, max=9, help="Steps.")] = 5,
        out: Annotated[Path, typer.Option("--out", "-o", help="Out.")] = ...,  # type: ignore[assignment]
        flag: Annotated[bool, typer.Option("--flag", help="A flag.")] = False,
    ) -> None:
        """A command."""

    @app.command("other")
    def other() -> None:
        """Another."""

    docs = reference.collect(typer.main.get_command(app))
    command = next(doc for doc in docs if doc.path == "omg cmd")
    by_name = {param.names: param for param in command.params}
    assert command.usage == "omg cmd [OPTIONS] SRC..."
    assert by_name["SRC..."].type == "path" and by_name["SRC..."].default == "required"
    assert by_name["--steps"].type == "int, 1<=x<=9" and by_name["--steps"].default == "5"
    assert by_name["--out, -o"].default == "required"
    assert by_name["--flag"].type == "flag"
    page = reference.render_markdown(docs)
    assert "| `--steps` | int, 1<=x<=9 | `5` | Steps. |" in page
