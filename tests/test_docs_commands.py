"""Every `omg ...` command shown in the user-facing docs parses against the real CLI.

The ```bash blocks of the pages below are split into commands (line continuations
joined, `&&`, `;` and `|` separated); each one starting with `omg` is resolved to
its sub-command and parsed by click exactly as a shell call would be (unknown
options, missing required options, bad values and unknown sub-commands fail),
without running the command.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from omg_core.cli import reference

DOCS = Path(__file__).resolve().parents[1] / "docs"
PAGES = ["user-guide.md", "index.md", "benchmarks.md", "formats.md", "reliability.md", "limits.md", "official.md", "serve.md", "perceptive_locomotion.md"]


def _split_outside_quotes(line: str) -> list[str]:
    """``line`` split at ``&&``, ``;``, ``|`` and ``||`` that are not inside quotes (a quoted ``|`` is an argument)."""
    parts, current, quote, index = [], [], None, 0
    while index < len(line):
        char = line[index]
        if quote is not None:
            quote = None if char == quote else quote
        elif char in "'\"":
            quote = char
        elif line.startswith("&&", index) or line.startswith("||", index) or char in ";|":
            parts.append("".join(current).strip())
            current = []
            index += 2 if line.startswith(("&&", "||"), index) else 1
            continue
        current.append(char)
        index += 1
    parts.append("".join(current).strip())
    return [part for part in parts if part]


def bash_commands(markdown: str) -> list[str]:
    """The `omg ...` commands of a page's ```bash blocks."""
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", markdown, flags=re.DOTALL):
        text = re.sub(r"\s*\\\n\s*", " ", block)
        for line in text.splitlines():
            line = line.split(" #", 1)[0].strip()
            if not line or line.startswith("#"):
                continue
            for part in _split_outside_quotes(line):
                part = re.sub(r"^(?:[A-Z_][A-Z0-9_]*=\S*\s+)+", "", part)  # leading VAR=value assignments
                if part.startswith("omg ") or part == "omg":
                    commands.append(part)
    return commands


def parse_command(command: str) -> None:
    """Parse ``command`` with the CLI's click objects; raises click's UsageError subclasses on misuse."""
    args = shlex.split(command)[1:]
    root = reference.click_app()
    ctx = root.context_class(root, info_name="omg", resilient_parsing=False)
    cmd = root
    name = "omg"
    while hasattr(cmd, "list_commands") and args:
        if args[0].startswith("-"):  # a group's own flag before its sub-command (omg --allow-download generate)
            flags = {o for p in cmd.params if getattr(p, "is_flag", False) and not p.is_eager for o in p.opts}
            if args[0] not in flags:
                break
            args = args[1:]
            continue
        sub = cmd.get_command(ctx, args[0])
        if sub is None:
            raise AssertionError(f"{command!r}: {ctx.command_path} has no sub-command {args[0]!r}")
        name, args = args[0], args[1:]
        ctx = sub.context_class(sub, info_name=name, parent=ctx)
        cmd = sub
    # make_context parses and validates every parameter (types, ranges, required) without invoking.
    try:
        parsed = cmd.make_context(name, list(args), parent=ctx.parent)
    except Exception as exc:
        if type(exc).__name__ == "Exit" and getattr(exc, "exit_code", 1) == 0:
            return  # an eager option such as --version finished the parse successfully
        raise
    with parsed:
        leftover = [*getattr(parsed, "protected_args", getattr(parsed, "_protected_args", [])), *parsed.args]
        if hasattr(cmd, "list_commands") and leftover:
            raise AssertionError(f"{command!r}: {parsed.command_path} got unexpected arguments {leftover}")


def _documented() -> list[tuple[str, str]]:
    found = []
    for page in PAGES:
        path = DOCS / page
        if path.exists():
            found.extend((page, command) for command in bash_commands(path.read_text(encoding="utf-8")))
    return found


DOCUMENTED = _documented()


def test_pages_show_commands() -> None:
    pages = {page for page, _ in DOCUMENTED}
    assert "user-guide.md" in pages
    assert sum(1 for page, _ in DOCUMENTED if page == "user-guide.md") >= 20


@pytest.mark.parametrize(("page", "command"), DOCUMENTED, ids=[f"{p}:{c[:60]}" for p, c in DOCUMENTED])
def test_documented_command_parses(page: str, command: str) -> None:
    parse_command(command)


@pytest.mark.parametrize(
    "command",
    [
        "omg generate --text hi",  # --out is required
        "omg generate --out a.npz --no-such-option 1",
        "omg generate --out a.npz --steps 0",  # below the range
        "omg data nope DATASET",
        "omg export onnx --model runs/x",  # --out missing
    ],
)
def test_invalid_commands_are_rejected(command: str) -> None:
    with pytest.raises(Exception) as excinfo:
        parse_command(command)
    error = excinfo.value
    assert isinstance(error, AssertionError) or isinstance(getattr(error, "exit_code", None), int)


def test_block_splitting() -> None:
    text = (
        "```bash\npip install -e . && omg --version\nomg train --data d \\\n    --out r  # comment\n"
        "OMP_NUM_THREADS=1 MUJOCO_GL=egl omg bench --preset S\n```\n"
    )
    assert bash_commands(text) == ["omg --version", "omg train --data d --out r", "omg bench --preset S"]
