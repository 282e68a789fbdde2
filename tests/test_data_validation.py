"""Corrupt sources are purged with a reason, never silently: one build over broken copies of a real clip."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from omg_core.data import BuildOptions, DatasetStore, ValidationOptions, build_dataset
from omg_core.data.validate import BuildReport
from omg_core.motion.g1 import G1, JOINT_NAMES
from omg_core.motion.io import load_motion

CLIP = "B_HandsUp"  # 442 rows at 60 FPS = 221 frames at 30 FPS
KNEE_COLUMN = 7 + JOINT_NAMES.index("left_knee_joint")  # CSV: xyz, quat xyzw, joints


def _rows(g1_moves_dir: Path) -> list[str]:
    return (g1_moves_dir / f"{CLIP}.csv").read_text().splitlines()


def _write(path: Path, lines: list[str]) -> None:
    path.write_text("\n".join(lines) + "\n")


def _edit(lines: list[str], rows: range, column: int, value) -> list[str]:
    out = list(lines)
    for row in rows:
        fields = out[row].split(",")
        fields[column] = value(float(fields[column])) if callable(value) else value
        out[row] = ",".join(str(f) for f in fields)
    return out


@pytest.fixture(scope="module")
def corrupt_folder(tmp_path_factory: pytest.TempPathFactory, g1_moves_dir: Path) -> Path:
    folder = tmp_path_factory.mktemp("corrupt") / "broken-moves"
    folder.mkdir()
    lines = _rows(g1_moves_dir)
    (folder / "good.csv").symlink_to(g1_moves_dir / f"{CLIP}.csv")
    text = (g1_moves_dir / f"{CLIP}.csv").read_text()
    cut = text.index("\n", len(text) // 2) + 25  # mid-line: the last row is cut short
    (folder / "truncated.csv").write_text(text[:cut])
    _write(folder / "nan_rows.csv", _edit(lines, range(100, 104), 2, "nan"))
    _write(folder / "wrong_columns.csv", [",".join(line.split(",")[:35]) for line in lines])
    _write(folder / "bad_quaternion.csv", _edit(lines, range(50, 51), 6, lambda w: 2.0 * w))
    bump = {row: 3.0 * np.sin(np.pi * (row - 150) / 100) for row in range(150, 251)}  # smooth, up to +3 rad
    knee = list(lines)
    for row, extra in bump.items():
        fields = knee[row].split(",")
        fields[KNEE_COLUMN] = str(float(fields[KNEE_COLUMN]) + extra)
        knee[row] = ",".join(fields)
    _write(folder / "joint_limits.csv", knee)
    (folder / "empty.csv").write_text("")
    _write(folder / "teleport.csv", _edit(lines, range(300, len(lines)), 0, lambda x: x + 2.0))
    _write(folder / "too_short.csv", lines[:100])
    _write(folder / "not_a_number.csv", _edit(lines, range(10, 11), 4, "abc"))
    (folder / "broken_link.csv").symlink_to(g1_moves_dir / f"{CLIP}.csv")
    (folder / "broken_link.sidecar.json").write_text(json.dumps({"human_ref": {"path": "missing.npy"}}))
    (folder / "bad_sidecar.csv").symlink_to(g1_moves_dir / f"{CLIP}.csv")
    (folder / "bad_sidecar.sidecar.json").write_text(json.dumps({"text": [{"start": 2.0, "end": 1.0, "caption": "x"}]}))
    return folder


EXPECTED = {
    "truncated": ("column_count", ["truncated.csv", "fields, expected 36"]),
    "nan_rows": ("non_finite", ["nan_rows.csv", "line 101", "root_pos_z", "4 non-finite values"]),
    "wrong_columns": ("column_count", ["wrong_columns.csv", "line 1", "35 fields"]),
    "bad_quaternion": ("non_unit_quaternion", ["bad_quaternion.csv", "line 51", "norm"]),
    "joint_limits": ("joint_limit", ["left_knee_joint", "frames", "limits"]),
    "empty": ("empty_file", ["empty.csv", "empty file"]),
    "teleport": ("discontinuity", ["root moves", "m/s", "missing frames"]),
    "too_short": ("too_few_frames", ["50 frames", "at least 70"]),
    "not_a_number": ("not_a_number", ["line 11", "column 5", "'abc' is not a number"]),
    "broken_link": ("broken_link", ["human_ref.path", "missing.npy", "not found"]),
    "bad_sidecar": ("sidecar", ["bad_sidecar.sidecar.json", "text.0", "must be after start"]),
}


@pytest.fixture(scope="module")
def built(corrupt_folder: Path, tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("built") / "dataset"
    return build_dataset([corrupt_folder], out, BuildOptions(format="g1-csv", val_fraction=0.0))


def test_every_corrupt_clip_is_rejected_with_its_reason(built, corrupt_folder: Path) -> None:
    by_clip = {r.clip.split("/", 1)[1]: r for r in built.report.rejected}
    assert set(by_clip) == set(EXPECTED)
    for name, (kind, fragments) in EXPECTED.items():
        rejection = by_clip[name]
        assert rejection.kind == kind, (name, rejection)
        for fragment in fragments:
            assert fragment in rejection.message, (name, fragment, rejection.message)
        assert rejection.path.endswith(f"{name}.csv")
    last_line = len((corrupt_folder / "truncated.csv").read_text().splitlines())
    assert by_clip["truncated"].line == last_line and f"line {last_line}:" in by_clip["truncated"].message
    assert by_clip["nan_rows"].frame == 100 and by_clip["nan_rows"].column == "root_pos_z"
    assert by_clip["joint_limits"].column == "left_knee_joint"
    assert by_clip["joint_limits"].frame in range(75, 126)  # rows 150..250 at 60 FPS -> frames 75..125
    assert by_clip["teleport"].frame == 150  # row 300 at 60 FPS


def test_only_the_good_clip_is_stored_and_the_report_is_saved(built) -> None:
    store = DatasetStore.open(built.path)
    assert store.clip_ids == ["broken-moves/good"]
    saved = store.report()
    assert [r.to_dict() for r in saved.rejected] == [r.to_dict() for r in built.report.rejected]
    summary = store.summary()
    assert summary["rejected"] == len(EXPECTED)
    assert summary["rejection_counts"]["column_count"] == 2
    on_disk = json.loads((built.path / "report.json").read_text())
    assert on_disk["num_rejected"] == len(EXPECTED)


def test_rejection_table_names_clip_kind_and_reason(built) -> None:
    console = Console(record=True, width=200)
    console.print(built.report.rejection_table())
    text = console.export_text()
    for name, (kind, _) in EXPECTED.items():
        assert f"broken-moves/{name}" in text and kind in text
    assert "line 101" in text


@pytest.mark.parametrize("policy", ["clamp", "keep"])
def test_joint_limit_policies_keep_the_clip_and_report_it(
    policy: str, corrupt_folder: Path, tmp_path: Path, g1_moves_dir: Path
) -> None:
    options = BuildOptions(format="g1-csv", val_fraction=0.0, validation=ValidationOptions(joint_limits=policy))
    result = build_dataset([corrupt_folder / "joint_limits.csv"], tmp_path / "d", options)
    assert result.report.rejected == []
    kinds = [issue["kind"] for issue in result.report.issues]
    assert "joint_limit" in kinds
    assert ("joint_clamped" in kinds) == (policy == "clamp")
    store = DatasetStore.open(result.path)
    knee = store.clip_array("qpos", 0)[:, 7 + JOINT_NAMES.index("left_knee_joint")]
    upper = G1.load().joint_limits[JOINT_NAMES.index("left_knee_joint"), 1]
    if policy == "clamp":
        assert knee.max() == pytest.approx(upper, abs=1e-6)
    else:
        assert knee.max() > upper + 0.1
    untouched = load_motion(g1_moves_dir / f"{CLIP}.csv").qpos
    np.testing.assert_array_equal(store.clip_array("qpos", 0)[:75], untouched[:75])


def test_report_round_trips_through_json(built) -> None:
    again = BuildReport.from_dict(json.loads(json.dumps(built.report.to_dict())))
    assert again.to_dict() == built.report.to_dict()
