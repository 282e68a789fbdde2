"""omg_core names no built-in modality in code (issue 17): only docstrings, comments and a short allowlist.

The scan walks the AST of every module of ``omg_core`` and reports, outside
docstrings and comments, (a) string constants equal to a built-in modality name
(``"text"``, ``"audio"``, ``"human_ref"``, ``"pico"``, ``"vision"``,
``"waypoint"``) and (b) identifiers with one of the non-English-word names as a
part (``audio``, ``human_ref``/``humanref``, ``pico``, ``vision``,
``waypoint``; ``text`` is also an ordinary word: ``read_text``). What remains
is listed below per module with its reason and a ceiling; a module may only go
down. Everything else reaches the modalities through the plugin contract:
recorded signals (``SignalSpec``), eval tasks (``omg_register_eval_tasks``),
``from_cli`` / ``cli_options``.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

CORE = Path(__file__).resolve().parents[1] / "omg_core"
NAMES = frozenset({"text", "audio", "human_ref", "pico", "vision", "waypoint"})
IDENTIFIER = re.compile(r"(?:^|_)(audio|human_ref|humanref|pico|vision|waypoint)(?:_|$)")

OFFICIAL = "the official release's realtime protocol and condition-sequence syntax (text / audio / humanref chunks)"
CAPTIONS = "the dataset's captions: stored in every dataset, batched under 'text', segment mode 'text'/'audio' cuts"
SIDECAR = "the sidecar schema's first fields: audio reference + phrase cuts, audio.features / human_ref signal aliases"
ALLOWED: dict[str, tuple[int, str]] = {
    "cli/serve.py": (16, OFFICIAL),
    "runtime/condition_sequence.py": (90, OFFICIAL),
    "runtime/streaming.py": (6, OFFICIAL),
    "serve/planner.py": (6, OFFICIAL),
    "serve/service.py": (30, OFFICIAL),
    "serve/viewer.py": (5, OFFICIAL),
    "cli/data.py": (1, CAPTIONS),
    "data/store.py": (2, CAPTIONS),
    "data/windows.py": (1, CAPTIONS),
    "data/options.py": (2, CAPTIONS),
    "data/segment.py": (6, CAPTIONS),
    "eval/runner.py": (4, CAPTIONS),
    "plugins/signals.py": (1, "'text' is a reserved batch key (the captions)"),
    "data/ingest.py": (3, CAPTIONS + "; " + SIDECAR),
    "data/records.py": (1, SIDECAR),
    "data/sidecars.py": (25, SIDECAR),
    "data/sources.py": (7, SIDECAR),
}


def _docstrings(tree: ast.AST) -> set[int]:
    found: set[int] = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if not isinstance(body, list):
            continue
        first = body[0] if body else None
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and (
            isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant)
        ):
            found.add(id(first.value))
        for before, after in zip(body, body[1:]):  # attribute docstrings
            if isinstance(before, (ast.Assign, ast.AnnAssign)) and isinstance(after, ast.Expr):
                if isinstance(after.value, ast.Constant):
                    found.add(id(after.value))
    return found


def _identifiers(node: ast.AST) -> list[str]:
    if isinstance(node, ast.Name):
        return [node.id]
    if isinstance(node, ast.Attribute):
        return [node.attr]
    if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
        return [node.name]
    if isinstance(node, ast.arg):
        return [node.arg]
    if isinstance(node, (ast.Import, ast.ImportFrom)):
        return [alias.asname or alias.name for alias in node.names]
    return []


def modality_names_in_code(path: Path) -> list[tuple[int, str]]:
    """``(line, what)`` of every built-in modality name in ``path``'s code (not its docstrings)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    docstrings = _docstrings(tree)
    hits = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
            if node.value in NAMES:
                hits.append((node.lineno, repr(node.value)))
        for name in _identifiers(node):
            if IDENTIFIER.search(name.lower()):
                hits.append((getattr(node, "lineno", 0), name))
    return sorted(hits)


def test_the_scan_finds_what_it_looks_for(tmp_path):
    sample = tmp_path / "sample.py"
    sample.write_text(
        '"""Docstrings may say "audio" and text."""\n'
        "def f(audio_path):  # comments may too: pico\n"
        '    """Nor does this "vision" count."""\n'
        '    return {"text": audio_path, "read_text": 1}\n'
    )
    hits = {what for _, what in modality_names_in_code(sample)}
    assert hits == {"audio_path", "'text'"}


def test_omg_core_names_no_builtin_modality_outside_the_allowlist():
    problems = []
    seen = set()
    for path in sorted(CORE.rglob("*.py")):
        relative = path.relative_to(CORE).as_posix()
        hits = modality_names_in_code(path)
        if not hits:
            continue
        seen.add(relative)
        ceiling = ALLOWED.get(relative, (0, ""))[0]
        if len(hits) > ceiling:
            shown = ", ".join(f"line {line}: {what}" for line, what in hits[:8])
            problems.append(f"{relative}: {len(hits)} built-in modality names in code (allowed {ceiling}): {shown}")
    assert not problems, "\n".join(problems)
    stale = sorted(set(ALLOWED) - seen)
    assert not stale, f"allowlist entries with nothing left to allow (remove them): {stale}"
