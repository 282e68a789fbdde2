"""``omg data build`` and ``omg data info`` through the real CLI entry point."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from omg_core.cli.main import main

CLIPS = ("M_ShortMove14", "B_HandsUp", "M_ShortMove16")


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory, g1_moves_dir: Path) -> Path:
    folder = tmp_path_factory.mktemp("src") / "g1-moves"
    folder.mkdir()
    for clip in CLIPS:
        (folder / f"{clip}.csv").symlink_to(g1_moves_dir / f"{clip}.csv")
    (folder / "broken.csv").write_text("1,2,3\n")
    return folder


@pytest.fixture(scope="module")
def build_args(folder: Path, tmp_path_factory: pytest.TempPathFactory, g1_moves_dir: Path) -> tuple[Path, list[str]]:
    out = tmp_path_factory.mktemp("out") / "d"
    args = ["data", "build", str(folder), "--format", "g1-csv", "--captions", str(g1_moves_dir / "captions.json")]
    args += ["--out", str(out), "--val-fraction", "0", "--json"]
    return out, args


def _run(capsys: pytest.CaptureFixture[str], args: list[str]) -> tuple[int, str, str]:
    code = main(args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_build_and_info_json(build_args: tuple[Path, list[str]], capsys: pytest.CaptureFixture[str]) -> None:
    out, args = build_args
    code, stdout, stderr = _run(capsys, args)
    assert code == 0, stderr
    result = json.loads(stdout)
    summary = result["summary"]
    assert summary["clips"] == 3 and summary["rejected"] == 1
    assert summary["rejection_counts"] == {"column_count": 1}
    assert result["report"]["rejected"][0]["clip"] == "g1-moves/broken"
    assert result["processed"] == 4 and result["cached"] == 0

    code, stdout, stderr = _run(capsys, ["data", "info", str(out), "--json"])
    assert code == 0, stderr
    info = json.loads(stdout)
    for key in ("clips", "hours", "windows", "segments", "frames"):
        assert info[key] == summary[key]
    assert info["splits"]["train"]["windows"] == info["windows"]
    assert info["modalities"]["text"]["clips"] == 3
    assert info["report"]["rejected"][0]["kind"] == "column_count"

    code, stdout, _ = _run(capsys, ["data", "info", str(out), "--verify"])
    assert code == 0
    for text in ("clips", "windows", "Splits", "Sources", "Modalities", "g1-moves/broken", "column_count"):
        assert text in stdout

    code, _, stderr = _run(capsys, args)
    assert code == 2 and "already exists" in stderr and "--overwrite" in stderr


def test_usage_errors_are_one_line(tmp_path: Path, folder: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, stderr = _run(capsys, ["data", "info", str(tmp_path / "nope")])
    assert code == 2 and "no such dataset directory" in stderr and "Traceback" not in stderr
    code, _, stderr = _run(capsys, ["data", "build", str(folder), "--out", str(tmp_path / "x"), "--segment", "words"])
    assert code == 2 and "invalid option segment.mode" in stderr
    code, _, stderr = _run(capsys, ["data", "build", str(tmp_path / "nothing"), "--out", str(tmp_path / "y")])
    assert code == 2 and "does not exist" in stderr


def test_help_lists_the_commands(capsys: pytest.CaptureFixture[str]) -> None:
    code, stdout, _ = _run(capsys, ["data", "--help"])
    assert code == 0 and "build" in stdout and "info" in stdout
    code, stdout, _ = _run(capsys, ["data", "build", "--help"])
    assert code == 0 and "--val-fraction" in stdout and "--captions" in stdout


@pytest.mark.slow
def test_acceptance_all_52_g1_moves_clips(
    tmp_path: Path, g1_moves_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "d"
    code, _, stderr = _run(
        capsys,
        [
            "data",
            "build",
            str(g1_moves_dir),
            "--format",
            "g1-csv",
            "--captions",
            str(g1_moves_dir / "captions.json"),
            "--out",
            str(out),
        ],
    )
    assert code == 0, stderr
    code, stdout, _ = _run(capsys, ["data", "info", str(out), "--json"])
    info = json.loads(stdout)
    assert info["clips"] == 52 and info["rejected"] == 0
    assert info["frames"] == 46583 and info["hours"] == pytest.approx(46583 / 30 / 3600)
    assert info["windows"] == 46583 - 52 * 59  # one window per future start (history clamped)
    assert info["splits"]["train"]["clips"] + info["splits"]["val"]["clips"] == 52
    assert info["modalities"]["text"]["clips"] == 52
