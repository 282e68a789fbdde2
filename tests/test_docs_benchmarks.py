"""benchmarks/plot_results.py draws every stored result; docs/benchmarks.md embeds the plots and cites the numbers."""

from __future__ import annotations

import importlib.util
import json
import re
import sys
from pathlib import Path

import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
RESULTS = sorted((ROOT / "benchmarks" / "results").glob("*.json"))
DOC = ROOT / "docs" / "benchmarks.md"


def _load_script():
    spec = importlib.util.spec_from_file_location("plot_results", ROOT / "benchmarks" / "plot_results.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["plot_results"] = module
    spec.loader.exec_module(module)
    return module


plot_results = _load_script()


def test_results_exist_and_record_provenance() -> None:
    assert len(RESULTS) >= 8
    for path in RESULTS:
        result = plot_results.load_result(path)
        assert result["command"].strip() and re.match(r"\d{4}-\d{2}-\d{2}$", result["date"])
        assert result["machine"].get("cpu") and result["machine"].get("cores")


def test_script_draws_every_result(tmp_path: Path) -> None:
    assert plot_results.main(["--out", str(tmp_path)]) == 0
    for path in RESULTS:
        png = tmp_path / f"bench_{path.stem}.png"
        with Image.open(png) as image:
            assert image.format == "PNG" and image.width > 300 and image.height > 150
            assert len(image.convert("RGB").getcolors(maxcolors=1 << 24) or ()) > 3  # something was drawn


def test_both_backends_draw(tmp_path: Path) -> None:
    result = plot_results.load_result(RESULTS[0])
    png = plot_results.render_pillow(result)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    try:
        import matplotlib.pyplot as plt
    except ImportError:
        return
    assert plot_results.render_matplotlib(result, plt)[:8] == b"\x89PNG\r\n\x1a\n"


def test_malformed_result_is_named(tmp_path: Path) -> None:
    bad = json.loads(RESULTS[0].read_text())
    bad["rows"][0] = bad["rows"][0][:-1]
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(bad))
    with pytest.raises(plot_results.ResultError, match=r"bad.json: rows\[0\] has"):
        plot_results.load_result(path)
    assert plot_results.main(["--out", str(tmp_path), str(path)]) == 2


def test_page_embeds_every_plot_and_its_numbers() -> None:
    page = DOC.read_text(encoding="utf-8")
    for path in RESULTS:
        name = f"assets/bench_{path.stem}.png"
        assert f"]({name})" in page, f"docs/benchmarks.md does not embed {name}"
        assert (ROOT / "docs" / name).is_file(), f"run python benchmarks/plot_results.py ({name} missing)"
        assert f"results/{path.name}" in page
        result = json.loads(path.read_text())
        assert result["command"] in page, f"{path.name}: the page must show the command"
