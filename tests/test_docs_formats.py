"""docs/formats.md must describe what the code writes: channel layout, joint order, file names and keys."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open

from omg_core.model import pretrained
from omg_core.motion import features
from omg_core.motion.g1 import BODY_NAMES, JOINT_NAMES, QPOS_DIM
from omg_core.motion.io import Motion, read_g1_csv, save_motion
from omg_core.motion.normalizer import OFFICIAL_FEATURE_LAYOUT, Normalizer
from omg_core.plugins import resolve_modalities

DOC = Path(__file__).resolve().parents[1] / "docs" / "formats.md"
G1_MOVES = Path(os.environ.get("OMG_SHARED", Path(__file__).resolve().parents[2] / "shared")) / "data" / "g1-moves"


@pytest.fixture(scope="module")
def doc() -> str:
    return DOC.read_text(encoding="utf-8")


def _section(doc: str, title: str) -> str:
    start = doc.index(f"## {title}")
    end = doc.find("\n## ", start + 3)
    return doc[start : end if end != -1 else len(doc)]


def _table_rows(section: str) -> list[list[str]]:
    rows = []
    for line in section.splitlines():
        if line.startswith("|") and not re.match(r"^\|[-| ]+\|$", line):
            rows.append([cell.strip() for cell in line.strip().strip("|").split("|")])
    return rows[1:]  # drop the header


def _first_code(cell: str) -> str:
    match = re.search(r"`([^`]+)`", cell)
    assert match, f"no code span in {cell!r}"
    return match.group(1)


def test_feature_channel_slices_match_the_code(doc: str) -> None:
    section = _section(doc, "The 125-D motion features")
    found = dict(re.findall(r"`([A-Z_0-9]+)` = `(\d+:\d+)`", section))
    assert set(found) == {"ROOT_POS", "ROOT_ROT6D", "JOINT_POS", "BODY_POS"}
    for name, text in found.items():
        start, stop = (int(v) for v in text.split(":"))
        assert getattr(features, name) == slice(start, stop), name
        row = next(r for r in _table_rows(section) if f"`{name}`" in r[1])
        assert row[0] == f"{start}–{stop - 1}", f"{name}: channel range column {row[0]!r}"
    assert f"`FEATURE_DIM` = {features.FEATURE_DIM}" in section
    assert f"`{features.FEATURE_LAYOUT}`" in section
    assert features.FEATURE_LAYOUT == OFFICIAL_FEATURE_LAYOUT
    # The 6D order the doc states: matrix row 0 (R00, R01, R02), then row 1 (the official codec's).
    rot6d = [n.split(".")[1] for n in features.CHANNEL_NAMES[features.ROOT_ROT6D]]
    assert "row 0 (R00, R01, R02) then row 1 (R10, R11, R12)" in section
    assert rot6d == ["R00", "R01", "R02", "R10", "R11", "R12"]


def test_joint_and_link_table_matches_the_code(doc: str) -> None:
    section = _section(doc, "qpos36: the robot state")
    rows = [r for r in _table_rows(section) if r[0].isdigit()]
    assert [_first_code(r[3]) for r in rows] == list(JOINT_NAMES)
    assert [_first_code(r[5]) for r in rows] == list(features.LINK_NAMES) == list(BODY_NAMES[1:])
    for index, row in enumerate(rows):
        assert int(row[1]) == 7 + index  # qpos column
        assert int(row[2]) == features.JOINT_POS.start + index  # feature channel
        link = features.BODY_POS.start + 3 * index
        assert row[4] == f"{link}–{link + 2}"
        assert features.CHANNEL_NAMES[link] == f"body_link_pos_local.{features.LINK_NAMES[index]}.x"
        assert features.CHANNEL_NAMES[int(row[2])] == f"joint_dof.{JOINT_NAMES[index]}"
    assert QPOS_DIM == 7 + len(rows)


def test_checkpoint_layout_matches_what_save_pretrained_writes(doc: str, tmp_path: Path) -> None:
    from omg_core.model.config import MotionDiTConfig
    from omg_core.model.denoiser import OMGDenoiser
    from omg_core.plugins import get_modality

    section = _section(doc, "Checkpoint directory")
    names = {
        pretrained.CONFIG_NAME,
        pretrained.MODEL_WEIGHTS_NAME,
        pretrained.NORMALIZER_NAME,
        f"{pretrained.MODALITY_DIR}/<name>.safetensors",
        "SHA256SUMS",
    }
    layout = section[section.index("CHECKPOINT/") : section.index("```", section.index("CHECKPOINT/"))]
    documented = {line.split()[0] for line in layout.splitlines()[1:] if line.strip()}
    assert documented == names

    audio = get_modality("audio")
    model = OMGDenoiser(MotionDiTConfig.from_preset("tiny"), resolve_modalities([audio.default_config()]))
    normalizer = Normalizer(torch.zeros(125), torch.ones(125))
    out = pretrained.save_pretrained(model, tmp_path / "ckpt", normalizer=normalizer)
    written = {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()}
    assert written == {n.replace("<name>", "audio") for n in names}

    # Every CheckpointConfig field is in the config.json table, and nothing else is.
    fields = {_first_code(r[0]) for r in _table_rows(section) if r and r[0].startswith("`")}
    assert fields == set(pretrained.CheckpointConfig.model_fields)
    config = json.loads((out / pretrained.CONFIG_NAME).read_text())
    assert set(config) == fields
    backbone_row = next(r for r in _table_rows(section) if r[0] == "`backbone`")
    assert set(re.findall(r"`(\w+)`", backbone_row[2])) - {"MotionDiTConfig", "none", "last_history"} == set(
        config["backbone"]
    )
    # The example config.json in the doc validates as a CheckpointConfig.
    example = section[section.index("```json") + len("```json") : section.index("```", section.index("```json") + 7)]
    pretrained.CheckpointConfig.model_validate(json.loads(example))


def test_normalizer_tensors_and_metadata(doc: str, tmp_path: Path) -> None:
    section = _section(doc, "normalizer.safetensors")
    rows = [r for r in _table_rows(section) if r[0].startswith("`")]  # both tables, headers dropped
    tensors = {_first_code(r[0]) for r in rows if "(125,)" in r[1]}
    metadata = {_first_code(r[0]) for r in rows if "(125,)" not in r[1]}
    plain = Normalizer(torch.zeros(125), torch.full((125,), 0.5))
    ranged = plain.with_range(torch.full((125,), -1.0), torch.ones(125))
    optional = {_first_code(r[0]) for r in rows if "optional" in r[1]}
    assert optional == {"low", "high"}
    for normalizer, keys in ((plain, tensors - optional), (ranged, tensors)):
        path = normalizer.save(tmp_path / "normalizer.safetensors")
        with safe_open(str(path), "pt") as handle:
            assert set(handle.keys()) == keys
            written = set(handle.metadata())
        assert written <= metadata and metadata - written <= {"count"}


def test_motion_npz_keys(doc: str, tmp_path: Path) -> None:
    section = _section(doc, "MOTION.npz")
    keys = {_first_code(r[0]) for r in _table_rows(section)}
    qpos = read_g1_csv(G1_MOVES / "B_HandsUp.csv").qpos[:20]
    path = save_motion(tmp_path / "m.npz", Motion(qpos=qpos, fps=30.0, body_pos=np.zeros((20, 30, 3)), meta={"a": 1}))
    with np.load(path, allow_pickle=False) as data:
        assert set(data.files) == keys
        assert data["qpos"].dtype == np.float32 and data["qpos"].shape == (20, 36)
        assert data["fps"].dtype == np.float64 and data["fps"].shape == ()
        assert json.loads(str(data["meta"]))["omg_version"]


def test_g1_csv_quaternion_order(doc: str) -> None:
    """The doc says the CSV stores x, y, z, w; the reader turns it into qpos36's w, x, y, z."""
    assert "root quaternion\n**x, y, z, w**" in _section(doc, "g1-moves CSV (`g1-csv`)")
    path = G1_MOVES / "B_HandsUp.csv"
    raw = np.loadtxt(path, delimiter=",", max_rows=5)
    motion = read_g1_csv(path, fps=None)  # no resampling: the file's own 60 FPS rows
    assert motion.fps == 60.0
    np.testing.assert_allclose(motion.qpos[:5, 3:7], raw[:, [6, 3, 4, 5]], atol=1e-6)
    np.testing.assert_allclose(motion.qpos[:5, 7:], raw[:, 7:], atol=1e-6)
